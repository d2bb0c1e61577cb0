"""The Savitzky-Golay operators equal scipy.signal.savgol_filter (mode "interp")."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.signal import savgol_filter

from idol_rl.sim.savgol import phase_unwrap, round_decimals, savgol_apply, savgol_matrix

# Every (length, window, order, derivative) the scorer uses, plus a few odd ones.
CASES = [
    (41, 41, 2, 0), (41, 8, 2, 0), (41, 41, 2, 1), (41, 5, 2, 1), (41, 5, 3, 2),
    (55, 8, 2, 0), (55, 15, 2, 1), (55, 5, 2, 1), (55, 5, 3, 2),
    (36, 8, 2, 0), (36, 15, 2, 1), (36, 5, 2, 2), (12, 7, 3, 1), (9, 4, 2, 0),
]


@pytest.mark.parametrize(("n", "window", "order", "deriv"), CASES)
def test_matrix_equals_scipy(n, window, order, deriv):
    rng = np.random.default_rng(n * 100 + window)
    x = rng.normal(size=(6, n)) * rng.uniform(0.1, 10.0)
    want = savgol_filter(x, window, order, deriv=deriv, delta=0.1, axis=-1, mode="interp")
    got = savgol_apply(torch.as_tensor(x), savgol_matrix(n, window, order, deriv, 0.1)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)


def test_window_longer_than_series_is_clipped():
    x = np.linspace(0, 1, 6) ** 2
    got = savgol_apply(torch.as_tensor(x), savgol_matrix(6, 41, 2)).numpy()
    np.testing.assert_allclose(got, savgol_filter(x, 6, 2), atol=1e-9)


def test_order_not_below_window_is_rejected():
    with pytest.raises(ValueError, match="order"):
        savgol_matrix(10, 3, 3)


def test_rounding_and_unwrap_match_numpy():
    x = np.array([1.234567894, -2.5e-9, 3.000000005, 0.1 + 0.2])
    np.testing.assert_array_equal(round_decimals(torch.as_tensor(x)).numpy(), np.round(x, 8))
    h = np.array([3.0, -3.1, 3.05, -3.0, 0.0, 6.3])
    adj = np.concatenate([[0], np.cumsum(np.round(np.diff(h) / (2 * np.pi)))])
    np.testing.assert_allclose(phase_unwrap(torch.as_tensor(h)).numpy(), h - 2 * np.pi * adj)
