"""Tracker: interpolation, least-squares profiles and LQR against plain per-step loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from idol_rl.data.keys import NUM_LOG
from idol_rl.sim import PDMScorer
from idol_rl.sim.tracker import (
    StateIndex,
    TrackerConfig,
    _lateral_lqr,
    fit_velocity_and_curvature,
    interpolate_plan,
    navsim_banded_difference,
    simulate,
    true_banded_difference,
)
from tests.sim.builders import constant_plan, stack_scenes, straight_road
from tests.sim.reference import simulate_reference

CFG = TrackerConfig()


def _navsim_banded_difference(number_rows: int, true_difference: bool = False) -> np.ndarray:
    """NAVSIM's _make_banded_difference_matrix (batch_lqr_utils.py, v1.1 and v2.2) verbatim,
    or the first-difference matrix its docstring describes."""
    if true_difference:
        return -np.eye(number_rows, number_rows + 1) + np.eye(number_rows, number_rows + 1, k=1)
    banded_matrix = np.zeros((number_rows, number_rows + 1), dtype=np.float64)
    eye = np.eye(number_rows, dtype=np.float64)
    banded_matrix[:, 1:] = eye
    banded_matrix[:, :-1] = -eye
    return banded_matrix


def _navsim_profiles(poses: np.ndarray, cfg: TrackerConfig, true_difference: bool = False):
    """NAVSIM's get_velocity_curvature_profiles_with_derivatives_from_poses (batch_lqr_utils.py)
    line by line for a batch of one: design matrices, pinv, profiles by integration."""
    dt = cfg.dt
    poses = poses[None]
    differences = np.diff(poses, axis=1)
    xy_displacements = differences[..., :2]
    heading_displacements = np.arctan2(np.sin(differences[..., 2]), np.cos(differences[..., 2]))
    # _fit_initial_velocity_and_acceleration_profile
    num_displacements = xy_displacements.shape[1]
    y = xy_displacements.reshape(1, -1)
    a_column = np.zeros(y.shape)
    a_column[:, 0::2] = np.cos(poses[:, :-1, 2])
    a_column[:, 1::2] = np.sin(poses[:, :-1, 2])
    a = np.repeat(a_column[..., None] * dt**2, num_displacements, axis=2)
    a[..., 0] = a_column * dt
    mask = np.repeat(np.triu(np.ones((num_displacements, num_displacements), dtype=bool), k=1), 2, axis=0)
    a[:, mask] = 0.0
    banded = _navsim_banded_difference(num_displacements - 2, true_difference)
    r = np.block([np.zeros((len(banded), 1)), banded])[None]
    a_t, r_t = a.transpose(0, 2, 1), r.transpose(0, 2, 1)
    x = np.einsum("bij,bj->bi", np.linalg.pinv(a_t @ a + cfg.jerk_penalty * r_t @ r) @ a_t, y)
    v = x[:, :1] + np.pad(np.cumsum(x[:, 1:] * dt, axis=-1), [(0, 0), (1, 0)])
    # _fit_initial_curvature_and_curvature_rate_profile
    dim = heading_displacements.shape[1]
    a = np.tri(dim)[None].copy()
    a[:, :, 0] = v * dt
    a[:, 1:, 1:] *= (v * dt**2)[:, None, 1:].transpose(0, 2, 1)
    q = cfg.curvature_rate_penalty * np.eye(dim)
    q[0, 0] = cfg.initial_curvature_penalty
    a_t = a.transpose(0, 2, 1)
    xk = np.einsum("bij,bj->bi", np.linalg.pinv(a_t @ a + q) @ a_t, heading_displacements)
    k = xk[:, :1] + np.pad(np.cumsum(xk[:, 1:] * dt, axis=-1), [(0, 0), (1, 0)])
    return v[0], k[0]


def _naive_lateral(state, v_prof, k_prof, cfg: TrackerConfig) -> float:
    """nuPlan's lateral LQR: the horizon matrices multiplied out step by step."""
    dt, wb = cfg.dt, cfg.wheelbase
    a_tot, b_tot, g_tot = np.eye(3), np.zeros((3, 1)), np.zeros(3)
    for v, k in zip(v_prof, k_prof, strict=True):
        a = np.eye(3)
        a[0, 1] = v * dt
        a[1, 2] = v * dt / wb
        b = np.zeros((3, 1))
        b[2, 0] = dt
        g = np.zeros(3)
        g[1] = -v * k * dt
        a_tot, b_tot, g_tot = a @ a_tot, a @ b_tot + b, a @ g_tot + g
    err = a_tot @ state + g_tot
    err[1:] = (err[1:] + np.pi) % (2 * np.pi) - np.pi
    q = np.diag(cfg.q_lateral)
    return float((-np.linalg.pinv(b_tot.T @ q @ b_tot + cfg.r_lateral) @ b_tot.T @ q @ err)[0])


def _random_reference(rng) -> np.ndarray:
    t = np.arange(41) * 0.1
    v0, acc, yaw = rng.uniform(0, 15), rng.uniform(-2, 2), rng.uniform(-0.3, 0.3)
    s = v0 * t + 0.5 * acc * t**2
    h = yaw * t + rng.normal(0, 0.01, size=41)
    return np.stack([np.cumsum(np.gradient(s) * np.cos(h)), np.cumsum(np.gradient(s) * np.sin(h)), h], -1)


def test_navsim_banded_difference_is_minus_identity_with_one_plus_one():
    want = np.zeros((4, 5))
    want[np.arange(4), np.arange(4)] = -1.0
    want[3, 4] = 1.0
    assert np.array_equal(navsim_banded_difference(4).numpy(), want)
    assert np.array_equal(navsim_banded_difference(4).numpy(), _navsim_banded_difference(4))
    assert np.array_equal(true_banded_difference(4).numpy(), _navsim_banded_difference(4, true_difference=True))


@pytest.mark.parametrize("true_difference", [False, True])
def test_profiles_match_navsims_least_squares(true_difference):
    """The default fit is NAVSIM's (its quirky regulariser included) to < 1e-6; the opt-in
    true_jerk_difference is the same least squares with a first-difference matrix."""
    cfg = TrackerConfig(true_jerk_difference=true_difference)
    rng = np.random.default_rng(0)
    for _ in range(4):
        poses = _random_reference(rng)
        v, k = fit_velocity_and_curvature(torch.as_tensor(poses)[None], cfg)
        v_ref, k_ref = _navsim_profiles(poses, cfg, true_difference)
        np.testing.assert_allclose(v[0].numpy(), v_ref, atol=1e-7)
        np.testing.assert_allclose(k[0].numpy(), k_ref, atol=1e-7)


def test_navsim_regulariser_changes_the_speed_fit():
    """The two regularisers give speed profiles apart by more than 1e-3 m/s on a braking and
    turning reference: the choice is not a rounding matter (the old default, a true
    difference matrix, fails the test above by that much)."""
    rng = np.random.default_rng(0)
    poses = torch.as_tensor(_random_reference(rng))[None]
    v_navsim, _ = fit_velocity_and_curvature(poses, CFG)
    v_true, _ = fit_velocity_and_curvature(poses, TrackerConfig(true_jerk_difference=True))
    assert (v_navsim - v_true).abs().max() > 1e-3


def test_lateral_lqr_closed_form_matches_matrix_loop():
    rng = np.random.default_rng(1)
    n = 16
    state = rng.normal(0, [1.0, 0.3, 0.2], size=(n, 3))
    v = rng.uniform(0, 20, size=(n, 1)) + rng.uniform(-1, 1, size=(n, 1)) * np.arange(10) * 0.1
    k = rng.normal(0, 0.05, size=(n, 10))
    got = _lateral_lqr(*[torch.as_tensor(state[:, i]) for i in range(3)], torch.as_tensor(v), torch.as_tensor(k), CFG).numpy()
    want = np.array([_naive_lateral(state[i], v[i], k[i], CFG) for i in range(n)])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_interpolation_unwraps_heading():
    init = torch.tensor([[0.0, 0.0, math.pi - 0.05]], dtype=torch.float64)
    plan = torch.tensor([[[1.0, 0.0, -math.pi + 0.05]] * 8], dtype=torch.float64)
    ref = interpolate_plan(init, plan)
    assert ref.shape == (1, 41, 3)
    assert torch.all(torch.diff(ref[0, :6, 2]) > 0)  # through pi, not back across zero
    assert ref[0, 5, 2].item() == torch.tensor(math.pi + 0.05, dtype=torch.float64).item()


def _state(v: float) -> torch.Tensor:
    s = torch.zeros(1, len(StateIndex), dtype=torch.float64)
    s[0, StateIndex.VELOCITY_X] = v
    return s


def test_constant_speed_straight_plan_is_tracked_exactly():
    t = torch.arange(1, 9, dtype=torch.float64) * 0.5
    plan = torch.stack([10 * t, torch.zeros(8, dtype=torch.float64), torch.zeros(8, dtype=torch.float64)], -1)[None]
    states = simulate(_state(10.0), plan)
    assert states.shape == (1, 41, len(StateIndex))
    torch.testing.assert_close(states[0, :, 0], torch.arange(41, dtype=torch.float64), atol=1e-9, rtol=0)
    assert states[0, :, 1].abs().max() < 1e-9


def test_stop_plan_stops_and_offset_plan_converges():
    stop = simulate(_state(5.0), torch.zeros(1, 8, 3, dtype=torch.float64))
    assert stop[0, -1, StateIndex.VELOCITY_X].abs() < 0.3
    t = torch.arange(1, 9, dtype=torch.float64) * 0.5
    side = torch.stack([10 * t, torch.full((8,), 1.0, dtype=torch.float64), torch.zeros(8, dtype=torch.float64)], -1)[None]
    states = simulate(_state(10.0), side)
    assert abs(states[0, -1, 1].item() - 1.0) < 0.2  # settles (with overshoot) on the offset
    assert states[0, :, StateIndex.STEERING_ANGLE].abs().max() <= math.pi / 3 + 1e-12


def test_start_state_has_zero_steering_and_yaw_rate():
    """NAVSIM builds the start state from the log with steering angle, yaw rate and yaw
    acceleration 0 (navsim_scenario_utils.py): a logged 0.2 rad/s and 0.06 rad do not enter."""
    bd = straight_road(10.0, lanes=1)
    bd.set_ego_log(bd.ego_pose, bd.ego_vel, bd.ego_acc, yaw_rate=np.full(NUM_LOG, 0.2), steering=np.full(NUM_LOG, 0.06))
    scenes = stack_scenes([bd])
    plan = constant_plan(10.0)
    ours = PDMScorer("v1").simulate(scenes, plan[None, None])[0, 0].numpy()
    ref = simulate_reference(scenes[0], plan)
    for states in (ours, ref):
        zero = [StateIndex.STEERING_ANGLE, StateIndex.STEERING_RATE, StateIndex.YAW_RATE, StateIndex.YAW_ACCELERATION]
        assert np.all(states[0, zero] == 0.0)
        assert states[0, StateIndex.VELOCITY_X] == 10.0
        assert np.abs(states[:, StateIndex.Y]).max() < 1e-9  # the straight plan is tracked exactly
    np.testing.assert_allclose(ours, ref, atol=1e-9)


def test_true_jerk_difference_reaches_the_scorer():
    scenes = stack_scenes([straight_road(10.0, lanes=1)])
    plan = constant_plan(10.0, -2.0)[None, None]
    navsim = PDMScorer("v1").simulate(scenes, plan)
    true_difference = PDMScorer("v1", tracker=TrackerConfig(true_jerk_difference=True)).simulate(scenes, plan)
    assert (navsim - true_difference).abs().max() > 1e-3
