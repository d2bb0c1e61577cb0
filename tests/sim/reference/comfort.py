"""Reference comfort metrics (v1 comfort, v2 history comfort HC, v2 extended comfort EC).

Savitzky-Golay derivatives with ``scipy.signal.savgol_filter`` (mode "interp", delta 0.1 s,
results rounded to 8 decimals, headings unwrapped), as SCORER.md section 2 says.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import interp1d
from scipy.signal import savgol_filter

from idol_rl.data import keys

from .tracker import AX, AY, HEADING, YAW_ACC, YAW_RATE

DELTA = 0.1  # [s]
DECIMALS = 8

# Bounds (strict): SCORER.md section 2, "Comfort".
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_LAT_ACCEL = 4.89
MAX_JERK = 8.37
MAX_LON_JERK = 4.13
MAX_YAW_ACCEL = 1.93
MAX_YAW_RATE = 0.95

# Extended comfort thresholds on the RMS of differences (<= passes).
EC_ACCEL, EC_JERK, EC_YAW_RATE, EC_YAW_ACCEL = 0.7, 0.5, 0.1, 0.1


def _smooth(series: np.ndarray, window: int, order: int = 2) -> np.ndarray:
    window = min(window, len(series))
    return np.round(savgol_filter(series, window, order, mode="interp"), DECIMALS)


def _derivative(series: np.ndarray, window: int, order: int, deriv: int) -> np.ndarray:
    window = min(window, len(series))
    return savgol_filter(series, window, order, deriv=deriv, delta=DELTA, mode="interp")


def comfort_features(
    ax: np.ndarray, ay: np.ndarray, heading: np.ndarray, accel_window: int, jerk_window: int
) -> dict[str, np.ndarray]:
    """The six comfort series of one trajectory (each [T])."""
    yaw = np.unwrap(heading)
    lon_for_jerk = _smooth(ax, 8)
    mag_for_jerk = _smooth(np.hypot(ax, ay), 8)
    return {
        "lon_accel": _smooth(ax, accel_window),
        "lat_accel": _smooth(ay, accel_window),
        "jerk": np.round(_derivative(mag_for_jerk, jerk_window, 2, 1), DECIMALS),
        "lon_jerk": np.round(_derivative(lon_for_jerk, jerk_window, 2, 1), DECIMALS),
        "yaw_rate": np.round(_derivative(yaw, 5, 2, 1), DECIMALS),
        "yaw_accel": np.round(_derivative(yaw, 5, 3, 2), DECIMALS),
    }


def within_bounds(f: dict[str, np.ndarray]) -> bool:
    return bool(
        np.all((MIN_LON_ACCEL < f["lon_accel"]) & (f["lon_accel"] < MAX_LON_ACCEL))
        and np.all(np.abs(f["lat_accel"]) < MAX_LAT_ACCEL)
        and np.all(np.abs(f["jerk"]) < MAX_JERK)
        and np.all(np.abs(f["lon_jerk"]) < MAX_LON_JERK)
        and np.all(np.abs(f["yaw_accel"]) < MAX_YAW_ACCEL)
        and np.all(np.abs(f["yaw_rate"]) < MAX_YAW_RATE)
    )


def comfort_v1(states: np.ndarray) -> float:
    """v1 comfort over the 41 simulated states: accelerations over the whole series, jerk 41."""
    n = len(states)
    f = comfort_features(states[:, AX], states[:, AY], states[:, HEADING], accel_window=n, jerk_window=n)
    return float(within_bounds(f))


def past_ego_series(ego: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The human's past as NAVSIM's HC reads it: heading, a_x, a_y, yaw rate, yaw acceleration
    at t = -1.5 .. -0.2 s (14 samples).

    NAVSIM keeps the 2 Hz log frames at t = -1.5, -1.0, -0.5, 0 s (get_ego_past_trajectory(0,
    1.5)), interpolates them as nuPlan's InterpolatedTrajectory (interp1d over time; heading
    np.unwrap-ped, then wrapped to [-pi, pi)) and samples np.arange(start, end, 0.1 s)[:-1].
    Yaw rate and yaw acceleration are 0: NAVSIM's ego states from the log carry none.
    """
    log_us = np.round((np.arange(keys.NUM_LOG) - keys.CURRENT_INDEX) * keys.DT * 1e6).astype(np.int64)
    frames = np.flatnonzero((log_us >= -1_500_000) & (log_us <= 0) & (log_us % 500_000 == 0))
    times = np.arange(log_us[frames[0]], log_us[frames[-1]], 100_000, dtype=np.int64)[:-1]
    linear = interp1d(log_us[frames], ego["acceleration"][frames, :2], axis=0)(times)
    heading = interp1d(log_us[frames], np.unwrap(ego["pose"][frames, 2]))(times)
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    return heading, linear[:, 0], linear[:, 1], np.zeros(len(times)), np.zeros(len(times))


def history_comfort(states: np.ndarray, ego: dict) -> float:
    """v2 HC: 14 logged past samples + 41 simulated states, accelerations at the box centre."""
    p_head, p_ax, p_ay, p_w, p_alpha = past_ego_series(ego)
    heading = np.concatenate([p_head, states[:, HEADING]])
    ax = np.concatenate([p_ax, states[:, AX]])
    ay = np.concatenate([p_ay, states[:, AY]])
    w = np.concatenate([p_w, states[:, YAW_RATE]])
    alpha = np.concatenate([p_alpha, states[:, YAW_ACC]])
    # nuPlan shifts the rear-axle acceleration to the box centre along x only.
    ax_centre = ax + keys.EGO_REAR_AXLE_TO_CENTER * (w**2 + alpha)
    f = comfort_features(ax_centre, ay, heading, accel_window=8, jerk_window=15)
    return float(within_bounds(f))


def _ec_features(states: np.ndarray) -> dict[str, np.ndarray]:
    acc = _smooth(np.hypot(states[:, AX], states[:, AY]), 8)
    yaw = np.unwrap(states[:, HEADING])
    return {
        "accel": acc,
        "jerk": np.round(_derivative(acc, 15, 2, 1), DECIMALS),
        "yaw_rate": np.round(_derivative(yaw, 5, 2, 1), DECIMALS),
        "yaw_accel": np.round(_derivative(yaw, 5, 2, 2), DECIMALS),
    }


def extended_comfort(current: np.ndarray, previous: np.ndarray) -> float:
    """v2 EC between this plan's states and the previous plan's (both [41, 11], 0.5 s apart)."""
    shift = keys.PLAN_STRIDE
    # the overlap first (t = 0 .. 3.5 s, 36 samples), then the filters, as NAVSIM's
    # scene aggregator does: filtering the whole 41 states first gives other edge values
    fc, fp = _ec_features(current[:-shift]), _ec_features(previous[shift:])
    limits = {"accel": EC_ACCEL, "jerk": EC_JERK, "yaw_rate": EC_YAW_RATE, "yaw_accel": EC_YAW_ACCEL}
    for name, limit in limits.items():
        diff = fc[name] - fp[name]
        if np.sqrt(np.mean(diff**2)) > limit:
            return 0.0
    return 1.0
