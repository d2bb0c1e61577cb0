"""Tracker: interpolation, least-squares profiles and LQR against plain per-step loops."""

from __future__ import annotations

import math

import numpy as np
import torch

from idol_rl.data.keys import NUM_LOG
from idol_rl.sim import PDMScorer
from idol_rl.sim.tracker import (
    StateIndex,
    TrackerConfig,
    _lateral_lqr,
    fit_velocity_and_curvature,
    interpolate_plan,
    simulate,
)
from tests.sim.builders import constant_plan, stack_scenes, straight_road
from tests.sim.reference import simulate_reference

CFG = TrackerConfig()


def _naive_profiles(poses: np.ndarray, cfg: TrackerConfig):
    """NAVSIM's regularised least squares written with explicit design matrices and pinv."""
    dt = cfg.dt
    disp = np.diff(poses[:, :2], axis=0)
    heading = poses[:-1, 2]
    dh = np.diff(poses[:, 2])
    dh = (dh + np.pi) % (2 * np.pi) - np.pi
    m = len(disp)
    a = np.zeros((2 * m, m))
    for i, h in enumerate(heading):
        a[2 * i : 2 * i + 2, 0] = np.array([np.cos(h), np.sin(h)]) * dt
        if i > 0:
            a[2 * i : 2 * i + 2, 1 : 1 + i] = np.array([[np.cos(h)], [np.sin(h)]]) * dt**2
    band = -np.eye(m - 1)[:-1] + np.eye(m - 1, k=1)[:-1]
    r = np.block([np.zeros((m - 2, 1)), band])
    x = np.linalg.pinv(a.T @ a + cfg.jerk_penalty * r.T @ r) @ a.T @ disp.flatten()
    v = np.concatenate([[x[0]], x[0] + dt * np.cumsum(x[1:])])
    ak = np.tri(m)
    ak[:, 0] = v * dt
    for i, vel in enumerate(v):
        if i:
            ak[i, 1:] *= vel * dt**2
    q = cfg.curvature_rate_penalty * np.eye(m)
    q[0, 0] = cfg.initial_curvature_penalty
    xk = np.linalg.pinv(ak.T @ ak + q) @ ak.T @ dh
    k = np.concatenate([[xk[0]], xk[0] + dt * np.cumsum(xk[1:])])
    return v, k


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


def test_profiles_match_the_explicit_least_squares():
    rng = np.random.default_rng(0)
    t = np.arange(41) * 0.1
    for _ in range(3):
        v0, acc, yaw = rng.uniform(0, 15), rng.uniform(-2, 2), rng.uniform(-0.3, 0.3)
        s = v0 * t + 0.5 * acc * t**2
        h = yaw * t + rng.normal(0, 0.01, size=41)
        poses = np.stack([np.cumsum(np.gradient(s) * np.cos(h)), np.cumsum(np.gradient(s) * np.sin(h)), h], -1)
        v, k = fit_velocity_and_curvature(torch.as_tensor(poses)[None], CFG)
        v_ref, k_ref = _naive_profiles(poses, CFG)
        np.testing.assert_allclose(v[0].numpy(), v_ref, atol=1e-7)
        np.testing.assert_allclose(k[0].numpy(), k_ref, atol=1e-7)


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
