"""Comfort (v1), history comfort (v2 HC) and extended comfort (v2 EC).

SCORER.md section 2. Filters are Savitzky-Golay operators (:mod:`idol_rl.sim.savgol`) of the
exact series lengths used (41 simulated states; 55 with the logged past; 36 overlapping
samples for EC), cached per (length, window, order, derivative, device, dtype).
"""

from __future__ import annotations

import functools

import torch

from idol_rl.data.keys import EGO_REAR_AXLE_TO_CENTER
from idol_rl.sim.savgol import phase_unwrap, round_decimals, savgol_apply, savgol_matrix
from idol_rl.sim.tracker import SIM_DT, StateIndex

MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95

EC_ACCELERATION = 0.7
EC_JERK = 0.5
EC_YAW_RATE = 0.1
EC_YAW_ACCEL = 0.1


@functools.lru_cache(maxsize=64)
def _op(n: int, window: int, order: int, deriv: int, device: str, dtype: torch.dtype) -> torch.Tensor:
    return savgol_matrix(n, window, order, deriv, SIM_DT, dtype=dtype, device=device)


def _sg(x: torch.Tensor, window: int, order: int, deriv: int = 0) -> torch.Tensor:
    return round_decimals(savgol_apply(x, _op(x.shape[-1], window, order, deriv, str(x.device), x.dtype)))


def _within(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    return ((x > lo) & (x < hi)).all(-1)



def _within_bounds(lon, lat, jerk, lon_jerk, yaw_acc, yaw_rate) -> torch.Tensor:
    """All six comfort features inside NAVSIM's bounds at every sample -> bool [...]."""
    return (
        _within(lon, MIN_LON_ACCEL, MAX_LON_ACCEL)
        & _within(lat, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL)
        & _within(jerk, -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK)
        & _within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK)
        & _within(yaw_acc, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL)
        & _within(yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE)
    )

def comfort_v1(states: torch.Tensor) -> torch.Tensor:
    """NAVSIM v1 comfort of simulated states [..., 41, 11] -> bool [...]."""
    n = states.shape[-2]
    ax, ay = states[..., StateIndex.ACCELERATION_X], states[..., StateIndex.ACCELERATION_Y]
    heading = phase_unwrap(states[..., StateIndex.HEADING])
    lon = _sg(ax, n, 2)
    lat = _sg(ay, n, 2)
    jerk = _sg(_sg(torch.hypot(ax, ay), 8, 2), n, 2, 1)
    lon_jerk = _sg(_sg(ax, 8, 2), n, 2, 1)
    yaw_acc = _sg(heading, 5, 3, 2)
    yaw_rate = _sg(heading, 5, 2, 1)
    return _within_bounds(lon, lat, jerk, lon_jerk, yaw_acc, yaw_rate)


def history_comfort(states: torch.Tensor, past: torch.Tensor | None = None) -> torch.Tensor:
    """NAVSIM v2 HC of the logged past + simulated states [..., 55, 11] -> bool [...].

    ``past`` (optional, [..., S, 11], broadcast over the leading dimensions of ``states``) is
    prepended to ``states``: HC then reads the 55 samples of the past [..., 14, 11] followed
    by the 41 simulated states. Only the five fields HC reads are joined (a join of all 11
    fields of every proposal would copy twice as much; the series are the same).

    Longitudinal acceleration is shifted to the box centre as nuPlan does
    (``a_x + d (w^2 + alpha)``, d = rear axle -> centre); the jerk magnitude uses the
    rear-axle accelerations.
    """

    def series(i: int) -> torch.Tensor:
        if past is None:
            return states[..., i]
        return torch.cat([past[..., i].expand(*states.shape[:-2], -1), states[..., i]], -1)

    ax, ay = series(StateIndex.ACCELERATION_X), series(StateIndex.ACCELERATION_Y)
    w, alpha = series(StateIndex.YAW_RATE), series(StateIndex.YAW_ACCELERATION)
    ax_c = ax + EGO_REAR_AXLE_TO_CENTER * (w * w + alpha)
    heading = phase_unwrap(series(StateIndex.HEADING))
    lon = _sg(ax_c, 8, 2)
    lat = _sg(ay, 8, 2)
    jerk = _sg(_sg(torch.hypot(ax, ay), 8, 2), 15, 2, 1)
    lon_jerk = _sg(_sg(ax_c, 8, 2), 15, 2, 1)
    yaw_acc = _sg(heading, 5, 3, 2)
    yaw_rate = _sg(heading, 5, 2, 1)
    return _within_bounds(lon, lat, jerk, lon_jerk, yaw_acc, yaw_rate)


def _ec_features(states: torch.Tensor) -> tuple[torch.Tensor, ...]:
    ax, ay = states[..., StateIndex.ACCELERATION_X], states[..., StateIndex.ACCELERATION_Y]
    heading = phase_unwrap(states[..., StateIndex.HEADING])
    acc = _sg(torch.hypot(ax, ay), 8, 2)
    jerk = _sg(acc, 15, 2, 1)
    return acc, jerk, _sg(heading, 5, 2, 1), _sg(heading, 5, 2, 2)


def extended_comfort(current: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
    """NAVSIM v2 EC between two overlapping state series [..., T, 11] (same times)."""
    thresholds = (EC_ACCELERATION, EC_JERK, EC_YAW_RATE, EC_YAW_ACCEL)
    ok = torch.ones(current.shape[:-2], dtype=torch.bool, device=current.device)
    for f1, f2, thr in zip(_ec_features(current), _ec_features(previous), thresholds, strict=True):
        rms = torch.sqrt(((f1 - f2) ** 2).mean(-1))
        ok &= rms <= thr
    return ok
