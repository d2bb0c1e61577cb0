"""The intelligent driver model's acceleration (nuPlan's ``IDMPolicy``, idm_policy.py), shared by
PDM-Closed (:mod:`idol_rl.sim.pdm_closed`) and the reactive traffic agents
(:mod:`idol_rl.sim.traffic`), which differ in their parameters and in how they find the lead."""

from __future__ import annotations

import math

import torch


def idm_acceleration(v: torch.Tensor, target_v: torch.Tensor | float, gap: torch.Tensor, lead_v: torch.Tensor, *,
                     min_gap: float, headway: float, accel_max: float, decel_max: float, exponent: float) -> torch.Tensor:
    """IDM acceleration (m/s^2), clipped to [-decel_max, accel_max].

    ``gap``: the distance to the lead's rear (m), clamped here at ``min_gap``; ``lead_v``: the
    lead's speed along the path (m/s); ``target_v``: the free-road speed (m/s), > 0. All tensors
    broadcast."""
    root_ab = 2 * math.sqrt(accel_max * decel_max)
    s_star = min_gap + v * headway + v * (v - lead_v) / root_ab
    acc = accel_max * (1 - (v / target_v) ** exponent - (s_star / gap.clamp_min(min_gap)) ** 2)
    return acc.clamp(-decel_max, accel_max)
