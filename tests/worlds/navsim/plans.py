"""The plans the NAVSIM round trip is scored with, shared by the round-trip test and
benchmarks/bench_navsim_round_trip.py."""

from __future__ import annotations

import torch

from idol_rl.data.keys import CURRENT_INDEX


def round_trip_plans(scenes) -> torch.Tensor:
    """Five plans per scene [B, 5, 8, 3]: the expert, constant velocity, a left drift, a stop,
    the expert stretched by 20 %."""
    exp = scenes["expert", "trajectory"]
    v = scenes["world", "ego", "velocity"][:, CURRENT_INDEX, 0]
    t = torch.arange(1, 9) * 0.5
    cv = torch.zeros_like(exp)
    cv[..., 0] = v[:, None] * t
    left = cv.clone()
    left[..., 1] = 0.15 * t**2
    left[..., 2] = 0.3 * t / 4
    return torch.stack([exp, cv, left, torch.zeros_like(exp), exp * torch.tensor([1.2, 1.0, 1.0])], 1)
