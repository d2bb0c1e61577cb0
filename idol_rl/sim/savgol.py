"""Savitzky-Golay filters as precomputed linear operators.

``scipy.signal.savgol_filter(x, window, order, deriv, delta, mode="interp")`` is linear in
``x``: every output sample is a fixed weighted sum of input samples. For a series of fixed
length ``n`` the filter is therefore one ``[n, n]`` matrix, built once here and applied with
a matrix product over any batch (SCORER.md section 2, comfort). The construction mirrors
scipy's definition (least-squares polynomial fit per window, the edge windows re-fitted in
"interp" mode) without calling scipy, and tests/sim/test_savgol.py checks it against scipy.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch


def _fit_row(window: int, order: int, deriv: int, delta: float, s: float) -> np.ndarray:
    """Weights mapping ``window`` samples to the ``deriv``-th derivative of their
    least-squares polynomial of ``order``, evaluated at window position ``s``."""
    t = np.arange(window, dtype=np.float64)
    vander = np.vander(t, order + 1, increasing=True)  # [W, order + 1]
    pinv = np.linalg.pinv(vander)  # [order + 1, W]
    basis = np.zeros(order + 1)
    for k in range(deriv, order + 1):
        basis[k] = math.perm(k, deriv) * s ** (k - deriv)
    return basis @ pinv / delta**deriv


@functools.lru_cache(maxsize=64)
def _savgol_matrix_np(n: int, window: int, order: int, deriv: int, delta: float) -> np.ndarray:
    window = min(window, n)
    if order >= window:
        raise ValueError(f"Savitzky-Golay order {order} must be below the window {window}")
    matrix = np.zeros((n, n))  # [n_out, n_in]
    half = window // 2
    centre = (window - 1) / 2.0  # scipy evaluates between two samples for even windows
    for i in range(n):
        if i < half:  # left edge: one fit over the first window, evaluated at i
            matrix[i, :window] = _fit_row(window, order, deriv, delta, float(i))
        elif i >= n - half:  # right edge: one fit over the last window
            matrix[i, n - window :] = _fit_row(window, order, deriv, delta, float(i - (n - window)))
        else:
            start = i - (window - 1) // 2
            matrix[i, start : start + window] = _fit_row(window, order, deriv, delta, centre)
    return matrix


def savgol_matrix(
    n: int,
    window: int,
    order: int,
    deriv: int = 0,
    delta: float = 1.0,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The ``[n, n]`` matrix ``M`` with ``savgol_filter(x)[..., i] == (x @ M.T)[..., i]``.

    Args:
        n: series length (samples).
        window: window length (clipped to ``n``, as NAVSIM's ``min(window, n_time)``).
        order: polynomial order, below the window.
        deriv: derivative order.
        delta: sample spacing (s) for derivatives.
    """
    return torch.as_tensor(_savgol_matrix_np(n, window, order, deriv, float(delta)), dtype=dtype, device=device)


def savgol_apply(x: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """Filter ``x`` [..., n] along its last dimension with a :func:`savgol_matrix`."""
    return x @ matrix.transpose(0, 1).to(x.dtype)


def round_decimals(x: torch.Tensor, decimals: int = 8) -> torch.Tensor:
    """``np.round(x, decimals)`` (round half to even on the scaled value, as numpy does)."""
    scale = 10.0**decimals
    return torch.round(x * scale) / scale


def phase_unwrap(headings: torch.Tensor) -> torch.Tensor:
    """Headings [..., T] shifted by multiples of 2 pi so that successive steps are within pi
    (NAVSIM's ``_phase_unwrap``: the adjustment is ``round(diff / 2 pi)``)."""
    two_pi = 2.0 * math.pi
    steps = torch.round(torch.diff(headings, dim=-1) / two_pi)
    adjust = torch.cat([torch.zeros_like(headings[..., :1]), torch.cumsum(steps, dim=-1)], dim=-1)
    return headings - two_pi * adjust
