"""Reference tracker: plan -> 41 simulated ego states (SCORER.md section 0), one plan at a time.

Written straight from the spec for tests only; it shares no code with ``idol_rl.sim``.
Everything is float64 numpy; states are in the current rear-axle frame of the scene.

State fields (columns of the returned array), SCORER.md section 0 order:
``x, y, heading, vx, vy, ax, ay, steering_angle, steering_rate, yaw_rate, yaw_acceleration``
(metres, radians, seconds; velocities and accelerations in the body frame at the rear axle).
"""

from __future__ import annotations

import numpy as np

from idol_rl.data import keys

X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)
NUM_STATE_FIELDS = 11

SIM_DT = 0.1  # [s] tracker / bicycle step
SIM_STEPS = 40  # 4 s horizon
NUM_STATES = SIM_STEPS + 1  # t = 0 .. 4.0 s

# LQR tracker parameters (SCORER.md section 0).
Q_LONG = 10.0
R_LONG = 1.0
Q_LAT = np.diag([1.0, 10.0, 0.0])
R_LAT = 1.0
HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10  # keeps the curvature fit well posed when the speed is zero
STOP_GAIN = 0.5
STOP_SPEED = 0.2  # [m/s]

# Kinematic bicycle parameters.
MAX_STEER = np.pi / 3
ACCEL_TAU = 0.2  # [s]
STEER_TAU = 0.05  # [s]
WHEELBASE = keys.EGO_WHEELBASE


def _wrap(angle):
    """Principal value in [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def interpolate_reference(start_pose: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """41 reference poses at 0.1 s from the start pose and the 8 plan poses (0.5 s apart).

    Linear in x, y and in the unwrapped heading. Returns [41, 3].
    """
    knots = np.concatenate([start_pose[None, :3], plan[:, :3]], axis=0)  # [9, 3]
    knots = knots.copy()
    knots[:, 2] = np.unwrap(knots[:, 2])
    t_knots = np.arange(len(knots)) * keys.PLAN_DT
    t = np.arange(NUM_STATES) * SIM_DT
    return np.stack([np.interp(t, t_knots, knots[:, i]) for i in range(3)], axis=-1)  # [41, 3]


def fit_speed_and_curvature(poses: np.ndarray, dt: float = SIM_DT) -> tuple[np.ndarray, np.ndarray]:
    """Regularised least-squares speed and curvature profiles of N poses (poses only).

    Speed: unknowns are the initial speed v_0 and N-2 accelerations; the speed before step i
    is v_i = v_0 + dt * sum_{j<i} a_j and the displacement between poses i and i+1 is
    predicted as dt * v_i * (cos h_i, sin h_i). The jerk penalty weighs the squared
    accelerations a_0 .. a_{M-4} and the squared difference a_{M-2} - a_{M-3} (NAVSIM's
    banded matrix after its overwrite), not every consecutive difference.

    Curvature: unknowns are the initial curvature k_0 and N-2 curvature rates; the heading
    change of step i is predicted as dt * v_i * k_i with k_i = k_0 + dt * sum_{j<i} r_j. The
    curvature-rate penalty weighs squared rates, and a tiny weight on k_0 keeps the problem
    well posed at zero speed.

    Returns speeds [N-1] and curvatures [N-1] (one per step, t = 0 .. (N-2) dt).
    """
    n_steps = len(poses) - 1  # M displacements
    d_xy = np.diff(poses[:, :2], axis=0)  # [M, 2]
    d_h = _wrap(np.diff(poses[:, 2]))  # [M]
    heads = poses[:-1, 2]

    # Speed: v_i = S @ [v_0, a_0 .. a_{M-2}], S lower-triangular integration matrix.
    integ = np.zeros((n_steps, n_steps))
    integ[:, 0] = 1.0
    for i in range(1, n_steps):
        integ[i, 1 : i + 1] = dt
    # Design matrix: rows (dx_i, dy_i) = dt * (cos h_i, sin h_i) * v_i.
    design = np.empty((2 * n_steps, n_steps))
    design[0::2] = (dt * np.cos(heads))[:, None] * integ
    design[1::2] = (dt * np.sin(heads))[:, None] * integ
    # NAVSIM's jerk regulariser as its code computes it (SCORER.md section 0): every
    # acceleration but the last two is penalised itself, and the last two by their difference.
    jerk = np.zeros((n_steps - 2, n_steps))
    for i in range(n_steps - 2):
        jerk[i, i + 1] = -1.0
    jerk[-1, -1] = 1.0
    normal = design.T @ design + JERK_PENALTY * jerk.T @ jerk
    sol = np.linalg.solve(normal, design.T @ d_xy.reshape(-1))
    speeds = integ @ sol  # [M]

    # Curvature: heading change i = dt * v_i * (C @ [k_0, r_0 .. r_{M-2}])_i.
    design_k = (dt * speeds)[:, None] * integ
    reg = CURVATURE_RATE_PENALTY * np.eye(n_steps)
    reg[0, 0] = INITIAL_CURVATURE_PENALTY
    sol_k = np.linalg.solve(design_k.T @ design_k + reg, design_k.T @ d_h)
    curvatures = integ @ sol_k  # [M]
    return speeds, curvatures


def _lqr_command(state: np.ndarray, ref_pose: np.ndarray, v_ref: float, kappa: np.ndarray) -> tuple[float, float]:
    """Acceleration and steering-rate command of one tracker step."""
    v0 = state[VX]
    if v_ref <= STOP_SPEED and v0 <= STOP_SPEED:
        return -STOP_GAIN * (v0 - v_ref), 0.0

    # Longitudinal: constant acceleration over the horizon, v_N = v_0 + N dt a.
    b = HORIZON * SIM_DT
    accel = -(b * Q_LONG * (v0 - v_ref)) / (b * Q_LONG * b + R_LONG)

    # Lateral error state in the frame of the reference pose at this step.
    dx, dy = state[X] - ref_pose[0], state[Y] - ref_pose[1]
    lat_err = -dx * np.sin(ref_pose[2]) + dy * np.cos(ref_pose[2])
    head_err = _wrap(state[HEADING] - ref_pose[2])
    x0 = np.array([lat_err, head_err, state[STEER]])

    # Roll the linear time-varying lateral dynamics over the horizon: x_N = A x_0 + B u + g.
    a_mat = np.eye(3)
    b_vec = np.zeros(3)
    g_vec = np.zeros(3)
    for k in range(HORIZON):
        v_k = v0 + k * accel * SIM_DT
        step = np.eye(3)
        step[0, 1] = v_k * SIM_DT
        step[1, 2] = v_k * SIM_DT / WHEELBASE
        a_mat = step @ a_mat
        b_vec = step @ b_vec + np.array([0.0, 0.0, SIM_DT])
        g_vec = step @ g_vec + np.array([0.0, -v_k * kappa[k] * SIM_DT, 0.0])
    err = a_mat @ x0 + g_vec
    err[1:] = _wrap(err[1:])
    bq = b_vec @ Q_LAT
    steer_rate = -(bq @ err) / (bq @ b_vec + R_LAT)
    return accel, float(steer_rate)


def _bicycle_step(state: np.ndarray, accel_cmd: float, steer_rate_cmd: float) -> np.ndarray:
    """One Euler step of the kinematic bicycle with first-order actuator lags."""
    dt = SIM_DT
    accel = state[AX] + dt / (dt + ACCEL_TAU) * (accel_cmd - state[AX])
    steer_target = state[STEER] + dt * steer_rate_cmd
    steer_lagged = state[STEER] + dt / (dt + STEER_TAU) * (steer_target - state[STEER])
    steer_rate = (steer_lagged - state[STEER]) / dt

    new = np.zeros(NUM_STATE_FIELDS)
    v = state[VX]
    new[X] = state[X] + v * np.cos(state[HEADING]) * dt
    new[Y] = state[Y] + v * np.sin(state[HEADING]) * dt
    new[HEADING] = _wrap(state[HEADING] + v * np.tan(state[STEER]) / WHEELBASE * dt)
    new[VX] = v + accel * dt
    new[VY] = 0.0
    new[AX] = accel
    new[AY] = 0.0
    new[STEER] = np.clip(state[STEER] + steer_rate * dt, -MAX_STEER, MAX_STEER)
    new[STEER_RATE] = steer_rate
    new[YAW_RATE] = new[VX] * np.tan(new[STEER]) / WHEELBASE
    new[YAW_ACC] = (new[YAW_RATE] - state[YAW_RATE]) / dt
    return new


def initial_state(ego: dict, index: int) -> np.ndarray:
    """Start state at log ``index``: logged pose, velocity and acceleration; steering angle,
    steering rate, yaw rate and yaw acceleration 0 (NAVSIM's ego state from the log)."""
    s = np.zeros(NUM_STATE_FIELDS)
    s[[X, Y, HEADING]] = ego["pose"][index]
    s[[VX, VY]] = ego["velocity"][index]
    s[[AX, AY]] = ego["acceleration"][index]
    return s


def track(start: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """Simulate ``plan`` from the start state [11]; returns the states [41, 11].

    ``plan``: [8, 3] poses 0.5 s apart after the start (interpolated to 0.1 s from the start
    pose), or [41, 3] poses at t = 0 .. 4.0 s tracked as they are, the first one included
    even where it is not the start pose (NAVSIM's cached PDM-Closed trajectory, pdm_score.py).
    """
    reference = plan if len(plan) == NUM_STATES else interpolate_reference(start[:3], plan)  # [41, 3]
    speeds, curvatures = fit_speed_and_curvature(reference)  # [40], [40]
    last = len(speeds) - 1  # 39
    states = np.zeros((NUM_STATES, NUM_STATE_FIELDS))
    states[0] = start
    for i in range(SIM_STEPS):
        ref_idx = min(i + HORIZON, last)
        kappa = np.full(HORIZON, curvatures[ref_idx])
        kappa[: ref_idx - i] = curvatures[i:ref_idx]
        accel, steer_rate = _lqr_command(states[i], reference[i], speeds[ref_idx], kappa)
        states[i + 1] = _bicycle_step(states[i], accel, steer_rate)
    return states
