"""From plans to simulated ego states: interpolation, LQR tracker, kinematic bicycle.

SCORER.md section 0. A plan is 8 rear-axle poses at 0.5 s steps; with the true initial state
prepended it is interpolated linearly to 41 poses at 0.1 s and tracked for 40 steps by an
LQR controller (NAVSIM's batched LQR: one-step LQR over a 10-step horizon) driving a
kinematic bicycle (Euler, first-order lags on acceleration and steering). Everything is
batched over the leading dimension ``N`` (scenes x candidates flattened) and runs in the
dtype of the inputs (float64 by default in the scorer, as NAVSIM's numpy code).
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

import torch

from idol_rl.data.keys import EGO_REAR_AXLE_TO_CENTER, EGO_WHEELBASE

NUM_STATES = 41  # t = 0 .. 4.0 s at 0.1 s
SIM_DT = 0.1


class StateIndex(enum.IntEnum):
    """Fields of a simulated ego state (rear axle, body frame for velocity/acceleration)."""

    X = 0
    Y = 1
    HEADING = 2
    VELOCITY_X = 3
    VELOCITY_Y = 4
    ACCELERATION_X = 5
    ACCELERATION_Y = 6
    STEERING_ANGLE = 7
    STEERING_RATE = 8
    YAW_RATE = 9
    YAW_ACCELERATION = 10


NUM_STATE_FIELDS = len(StateIndex)


@dataclass(frozen=True)
class TrackerConfig:
    """LQR and bicycle parameters (SCORER.md section 0; nuPlan / NAVSIM defaults)."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    horizon: int = 10
    jerk_penalty: float = 1e-4
    #: False (default): the speed fit's regulariser is NAVSIM's matrix as its code computes it
    #: (:func:`navsim_banded_difference`: -I with one +1, i.e. it penalises the accelerations
    #: themselves but for the last difference). True: a first-difference matrix (the jerk, as
    #: NAVSIM's docstring intends; scores then differ from NAVSIM's).
    true_jerk_difference: bool = False
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_gain: float = 0.5
    stopping_velocity: float = 0.2
    wheelbase: float = EGO_WHEELBASE
    max_steering: float = math.pi / 3
    accel_time_constant: float = 0.2
    steering_time_constant: float = 0.05
    dt: float = SIM_DT


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def interpolate_plan(initial_pose: torch.Tensor, plan: torch.Tensor, substeps: int = 5) -> torch.Tensor:
    """Linear interpolation of ``[initial_pose, plan]`` to 0.1 s.

    Args:
        initial_pose: [N, 3] rear-axle (x, y, heading) at the plan's start time.
        plan: [N, P, 3] poses at 0.5 s steps after it.

    Returns:
        [N, P * substeps + 1, 3] poses; headings unwrapped along time (never wrapped back).
    """
    poses = torch.cat([initial_pose[:, None], plan], dim=1)  # [N, P + 1, 3]
    dh = wrap_angle(torch.diff(poses[..., 2], dim=1))
    heading = torch.cat([poses[:, :1, 2], poses[:, :1, 2] + torch.cumsum(dh, dim=1)], dim=1)
    poses = torch.cat([poses[..., :2], heading[..., None]], dim=-1)
    frac = torch.arange(substeps, dtype=poses.dtype, device=poses.device) / substeps  # [S]
    start, end = poses[:, :-1], poses[:, 1:]  # [N, P, 3]
    inner = start[:, :, None] + frac[None, None, :, None] * (end - start)[:, :, None]  # [N, P, S, 3]
    return torch.cat([inner.flatten(1, 2), poses[:, -1:]], dim=1)


def navsim_banded_difference(rows: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    """[rows, rows + 1] NAVSIM's ``_make_banded_difference_matrix`` (batch_lqr_utils.py) as
    it computes: the +1 band is written first, then the -1 band's slice ``[:, :-1] = -I``
    overwrites every column but the last, so the matrix is -I with a single +1 at
    (rows - 1, rows) (NAVSIM issues 52 and 136)."""
    band = torch.zeros(rows, rows + 1, dtype=dtype, device=device)
    eye = torch.eye(rows, dtype=dtype, device=device)
    band[:, 1:] = eye
    band[:, :-1] = -eye
    return band


def true_banded_difference(rows: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    """[rows, rows + 1] first-difference matrix (row i: -1 at i, +1 at i + 1)."""
    eye = torch.eye(rows + 1, dtype=dtype, device=device)
    return eye[1:] - eye[:-1]


@functools.lru_cache(maxsize=8)
def _velocity_operator(m: int, dt: float, jerk_penalty: float, true_difference: bool, dtype: torch.dtype, device: str) -> torch.Tensor:
    """[M, M] map from projected displacements to [v0, accelerations] (regularised LSQ)."""
    idx = torch.arange(m, dtype=torch.float64, device="cpu")  # built once on the CPU in float64, moved to `device` at the end
    base = ((idx[None, :] >= 1) & (idx[None, :] <= idx[:, None])).double() * dt * dt  # [M, M]
    base[:, 0] = dt
    band = (true_banded_difference if true_difference else navsim_banded_difference)(m - 2)
    reg = torch.cat([torch.zeros(m - 2, 1, dtype=torch.float64, device="cpu"), band], dim=1)
    normal = base.T @ base + jerk_penalty * (reg.T @ reg)
    return torch.linalg.solve(normal, base.T).to(dtype=dtype, device=device)


def fit_velocity_and_curvature(poses: torch.Tensor, cfg: TrackerConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Regularised least-squares speed and curvature profiles of reference poses.

    Args:
        poses: [N, T, 3] reference poses at ``cfg.dt``.

    Returns:
        velocity [N, T - 1] (m/s) and curvature [N, T - 1] (1/m) profiles (NAVSIM's
        ``get_velocity_curvature_profiles_with_derivatives_from_poses``).
    """
    dt = cfg.dt
    n, t_len, _ = poses.shape
    m = t_len - 1
    dtype, device = poses.dtype, poses.device
    xy_disp = torch.diff(poses[..., :2], dim=1)  # [N, M, 2]
    heading = poses[:, :-1, 2]  # [N, M]
    heading_disp = wrap_angle(torch.diff(poses[..., 2], dim=1))  # [N, M]

    # Speed: unknowns [v0, a_0 .. a_{M-2}]; displacement_i = (v0 + dt sum_{j<i} a_j) dt (cos, sin).
    # Since cos^2 + sin^2 = 1 the normal matrix does not depend on the headings: the fit is
    # one constant linear map of the displacements projected on the reference headings. The
    # regulariser is NAVSIM's matrix (or, opted in, a true difference: TrackerConfig).
    proj = torch.cos(heading) * xy_disp[..., 0] + torch.sin(heading) * xy_disp[..., 1]  # [N, M]
    x = proj @ _velocity_operator(m, dt, cfg.jerk_penalty, cfg.true_jerk_difference, dtype, str(device)).T  # [N, M]
    velocity = torch.cat([x[:, :1], x[:, :1] + dt * torch.cumsum(x[:, 1:], dim=1)], dim=1)  # [N, M]

    # Curvature: unknowns [k0, kr_1 .. kr_{M-1}] with heading_disp_i = v_i dt kappa_i,
    # kappa_i = k0 + dt sum_{1 <= j <= i} kr_j, penalties p0 k0^2 + p sum kr_j^2. In the
    # profile kappa itself the same least squares reads
    #   sum_i (v_i dt kappa_i - heading_disp_i)^2 + p0 kappa_0^2 + p / dt^2 sum_j (kappa_j - kappa_{j-1})^2,
    # whose normal matrix is tridiagonal: an O(M) sweep per plan instead of an [M, M] solve.
    a = velocity * dt  # [N, M]
    smooth = cfg.curvature_rate_penalty / (dt * dt)
    links = torch.full((m,), 2.0 * smooth, dtype=dtype, device=device)
    links[0] = links[-1] = smooth
    if m == 1:
        links[0] = 0.0
    links[0] = links[0] + cfg.initial_curvature_penalty
    curvature = _solve_tridiagonal(a * a + links, -smooth, a * heading_disp)
    return velocity, curvature


def _solve_tridiagonal(diag: torch.Tensor, off: float, rhs: torch.Tensor) -> torch.Tensor:
    """Solve symmetric tridiagonal systems [N, M] (constant off-diagonal ``off``) by the
    Thomas algorithm; stable here as the matrices are diagonally dominant."""
    m = diag.shape[1]
    c = [None] * m  # modified super-diagonal
    d = [None] * m  # modified right-hand side
    denom = diag[:, 0]
    c[0], d[0] = off / denom, rhs[:, 0] / denom
    for i in range(1, m):
        denom = diag[:, i] - off * c[i - 1]
        c[i] = off / denom
        d[i] = (rhs[:, i] - off * d[i - 1]) / denom
    x = [None] * m
    x[-1] = d[-1]
    for i in range(m - 2, -1, -1):
        x[i] = d[i] - c[i] * x[i + 1]
    return torch.stack(x, dim=1)


def _lateral_lqr(
    lateral_error: torch.Tensor,
    heading_error: torch.Tensor,
    steering: torch.Tensor,
    velocity_profile: torch.Tensor,
    curvature_profile: torch.Tensor,
    cfg: TrackerConfig,
) -> torch.Tensor:
    """Steering-rate command of the one-step lateral LQR over the horizon.

    The horizon dynamics are products of unipotent 3x3 matrices, written in closed form
    with prefix / suffix sums (same numbers as NAVSIM's per-step matrix loop).
    """
    dt = cfg.dt
    alpha = velocity_profile * dt  # [N, H]   d lateral / d heading per step
    beta = velocity_profile * dt / cfg.wheelbase  # [N, H]   d heading / d steering per step
    c_alpha = torch.cumsum(alpha, dim=1)
    c_beta = torch.cumsum(beta, dim=1)
    s_alpha = c_alpha[:, -1:] - c_alpha  # sum over i > k
    s_beta = c_beta[:, -1:] - c_beta
    d = alpha * (c_beta - beta)
    c_d = torch.cumsum(d, dim=1)
    s_d = c_d[:, -1:] - c_d
    a01, a12, a02 = c_alpha[:, -1], c_beta[:, -1], c_d[:, -1]
    b0 = dt * (s_d - c_beta * s_alpha).sum(1)
    b1 = dt * s_beta.sum(1)
    b2 = torch.full_like(b0, dt * velocity_profile.shape[1])
    vk = velocity_profile * curvature_profile * dt
    g0 = -(vk * s_alpha).sum(1)
    g1 = -vk.sum(1)
    e0 = lateral_error + a01 * heading_error + a02 * steering + g0
    e1 = wrap_angle(heading_error + a12 * steering + g1)
    e2 = wrap_angle(steering)
    q0, q1, q2 = cfg.q_lateral
    num = b0 * q0 * e0 + b1 * q1 * e1 + b2 * q2 * e2
    den = b0 * q0 * b0 + b1 * q1 * b1 + b2 * q2 * b2 + cfg.r_lateral
    return -num / den


def initial_state_from_log(pose: torch.Tensor, velocity: torch.Tensor, acceleration: torch.Tensor, index: int) -> torch.Tensor:
    """The [N, 11] start state at log ``index`` from the logged ego tensors ([N, T, ...]).

    Pose, body velocity and body acceleration come from the log; steering angle, steering
    rate, yaw rate and yaw acceleration are 0, as NAVSIM builds the ego state
    (``EgoState.build_from_rear_axle(..., tire_steering_angle=0.0)`` with the default
    angular velocity and acceleration 0: navsim_scenario.py / navsim_scenario_utils.py).
    """
    state = torch.zeros(pose.shape[0], NUM_STATE_FIELDS, dtype=pose.dtype, device=pose.device)
    state[:, 0:3] = pose[:, index]
    state[:, 3:5] = velocity[:, index]
    state[:, 5:7] = acceleration[:, index]
    return state


def simulate(initial_state: torch.Tensor, plan: torch.Tensor, cfg: TrackerConfig | None = None) -> torch.Tensor:
    """Track ``plan`` from ``initial_state`` and return the simulated states.

    Args:
        initial_state: [N, 11] state (``StateIndex`` fields) at the plan's start time.
        plan: [N, 8, 3] rear-axle poses at 0.5 s steps, same frame as the state.
        cfg: tracker parameters.

    Returns:
        [N, 41, 11] states at 0.1 s, the first one ``initial_state``.
    """
    return track(initial_state, interpolate_plan(initial_state[:, :3], plan), cfg)


def track(initial_state: torch.Tensor, reference: torch.Tensor, cfg: TrackerConfig | None = None) -> torch.Tensor:
    """Track a reference already at 0.1 s from ``initial_state`` (NAVSIM's
    ``PDMSimulator.simulate_proposals`` on proposal states).

    Args:
        initial_state: [N, 11] state (``StateIndex`` fields) at the reference's start time.
        reference: [N, 41, 3] rear-axle poses at t = 0, 0.1, .., 4.0 s, same frame as the
            state. Its pose at t = 0 enters the speed / curvature fit and the first step's
            errors as given: it need not be the initial state's pose (PDM-Closed's is the
            ego's projection on its path).
        cfg: tracker parameters.

    Returns:
        [N, 41, 11] states at 0.1 s, the first one ``initial_state``.
    """
    cfg = cfg or TrackerConfig()
    dt = cfg.dt
    n_ref = reference.shape[1]
    velocity_profile, curvature_profile = fit_velocity_and_curvature(reference, cfg)  # [N, 40]
    last = velocity_profile.shape[1] - 1
    h = cfg.horizon
    steps = torch.arange(h, device=reference.device, dtype=reference.dtype)
    # Curvature over each step's horizon (held at the reference index), gathered once: [N, T, H].
    curv_idx = [[min(t + i, min(t + h, last)) for i in range(h)] for t in range(n_ref - 1)]
    curv_all = curvature_profile[:, torch.tensor(curv_idx, device=reference.device)]
    states = [initial_state]
    s = initial_state
    for t in range(n_ref - 1):
        ref = reference[:, t]
        dx, dy = s[:, 0] - ref[:, 0], s[:, 1] - ref[:, 1]
        sin_r, cos_r = torch.sin(ref[:, 2]), torch.cos(ref[:, 2])
        lateral_error = -dx * sin_r + dy * cos_r
        heading_error = wrap_angle(s[:, 2] - ref[:, 2])
        v0 = s[:, StateIndex.VELOCITY_X]
        ref_idx = min(t + h, last)
        ref_v = velocity_profile[:, ref_idx]
        curv = curv_all[:, t]  # [N, H]
        # Longitudinal one-step LQR: A = 1, B = horizon * dt.
        b_long = h * dt
        accel_lqr = -(b_long * cfg.q_longitudinal * (v0 - ref_v)) / (b_long * cfg.q_longitudinal * b_long + cfg.r_longitudinal)
        vel_prof = v0[:, None] + accel_lqr[:, None] * dt * steps  # [N, H]
        rate_lqr = _lateral_lqr(lateral_error, heading_error, s[:, StateIndex.STEERING_ANGLE], vel_prof, curv, cfg)
        stop = (ref_v <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
        accel_cmd = torch.where(stop, -cfg.stopping_gain * (v0 - ref_v), accel_lqr)
        rate_cmd = torch.where(stop, torch.zeros_like(rate_lqr), rate_lqr)
        s = _propagate(s, accel_cmd, rate_cmd, cfg)
        states.append(s)
    return torch.stack(states, dim=1)


def _propagate(s: torch.Tensor, accel_cmd: torch.Tensor, rate_cmd: torch.Tensor, cfg: TrackerConfig) -> torch.Tensor:
    """One Euler step of the kinematic bicycle with first-order actuator lags."""
    dt = cfg.dt
    accel = s[:, StateIndex.ACCELERATION_X]
    steer = s[:, StateIndex.STEERING_ANGLE]
    v = s[:, StateIndex.VELOCITY_X]
    heading = s[:, StateIndex.HEADING]
    new_accel = dt / (dt + cfg.accel_time_constant) * (accel_cmd - accel) + accel
    ideal_steer = dt * rate_cmd + steer
    lagged_steer = dt / (dt + cfg.steering_time_constant) * (ideal_steer - steer) + steer
    new_rate = (lagged_steer - steer) / dt
    # Heading integrates the old speed and steering; the new state's yaw rate is that of
    # its own speed and steering (NAVSIM's BatchKinematicBicycleModel).
    new_v = v + new_accel * dt
    new_steer = torch.clamp(steer + new_rate * dt, -cfg.max_steering, cfg.max_steering)
    yaw_rate = new_v * torch.tan(new_steer) / cfg.wheelbase
    zero = torch.zeros_like(v)  # lateral velocity and acceleration
    fields = {
        StateIndex.X: s[:, StateIndex.X] + v * torch.cos(heading) * dt,
        StateIndex.Y: s[:, StateIndex.Y] + v * torch.sin(heading) * dt,
        StateIndex.HEADING: wrap_angle(heading + v * torch.tan(steer) / cfg.wheelbase * dt),
        StateIndex.VELOCITY_X: new_v,
        StateIndex.VELOCITY_Y: zero,
        StateIndex.ACCELERATION_X: new_accel,
        StateIndex.ACCELERATION_Y: zero,
        StateIndex.STEERING_ANGLE: new_steer,
        StateIndex.STEERING_RATE: new_rate,
        StateIndex.YAW_RATE: yaw_rate,
        StateIndex.YAW_ACCELERATION: (yaw_rate - s[:, StateIndex.YAW_RATE]) / dt,
    }
    return torch.stack([fields[i] for i in StateIndex], dim=1)  # one copy, not one per field


def box_centre(states: torch.Tensor) -> torch.Tensor:
    """[..., 2] ego box centre of rear-axle states [..., >= 3]."""
    h = states[..., 2]
    return torch.stack(
        [states[..., 0] + EGO_REAR_AXLE_TO_CENTER * torch.cos(h), states[..., 1] + EGO_REAR_AXLE_TO_CENTER * torch.sin(h)], dim=-1
    )
