"""Fixtures for the planner tests and benchmarks: plausible anchors and sensor inputs."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from idol_rl.data.keys import PLAN_DT, PLAN_STEPS
from idol_rl.modules import IDOLPlanner, ModelConfig


def arc_anchors(k: int) -> torch.Tensor:
    """K constant-speed, constant-curvature trajectories [K, 8, 3] (rear-axle frame).

    Speeds 0..15 m/s and yaw rates -0.3..0.3 rad/s on a grid, so the vocabulary holds
    standstill, straight driving and turns both ways, as a k-means vocabulary would.
    """
    n_speed = max(1, int(math.ceil(math.sqrt(k))))
    speeds = torch.linspace(0.0, 15.0, n_speed)
    n_rate = int(math.ceil(k / n_speed))
    rates = torch.linspace(-0.3, 0.3, n_rate) if n_rate > 1 else torch.zeros(1)
    v, w = torch.meshgrid(speeds, rates, indexing="ij")
    v, w = v.flatten()[:k, None], w.flatten()[:k, None]  # [K, 1]
    t = PLAN_DT * torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32)  # [8]
    heading = w * t * (v > 0)  # [K, 8]: a standing car does not turn
    safe_w = torch.where(w.abs() < 1e-6, torch.ones_like(w), w)
    x = torch.where(w.abs() < 1e-6, v * t, v / safe_w * torch.sin(heading))
    y = torch.where(w.abs() < 1e-6, torch.zeros_like(heading), v / safe_w * (1 - torch.cos(heading)))
    return torch.stack([x, y, heading], dim=-1)  # [K, 8, 3]


def make_obs(config: ModelConfig, batch: int, seed: int = 0) -> TensorDict:
    """Random ``obs`` inputs of the sizes ``config`` asks for."""
    gen = torch.Generator().manual_seed(seed)
    hc, wc = config.backbone.camera_size
    hl, wl = config.backbone.lidar_size
    command = torch.nn.functional.one_hot(torch.randint(0, 4, (batch,), generator=gen), 4).float()
    motion = torch.randn(batch, 4, generator=gen) * torch.tensor([5.0, 0.5, 1.0, 0.5])
    return TensorDict(
        {"obs": {
            "camera": torch.randint(0, 256, (batch, 3, hc, wc), generator=gen, dtype=torch.uint8),
            "lidar": (torch.randint(0, 6, (batch, 1, hl, wl), generator=gen).float() / 5.0),
            "ego_status": torch.cat([command, motion], dim=-1),
        }},
        batch_size=[batch],
    )


def build(source="idol_small", overrides=None, seed: int = 0) -> IDOLPlanner:
    """A planner built under ``seed`` with arc anchors of the configured K."""
    from idol_rl.modules import load_model_config

    cfg = load_model_config(source, overrides)
    torch.manual_seed(seed)
    return IDOLPlanner.from_config(cfg, anchors=arc_anchors(cfg.num_anchors))


#: The outputs the training losses read (L_off, L_off-im, L_im, L_sim, L_map).
def loss_outputs(planner: IDOLPlanner, out: TensorDict) -> list[torch.Tensor]:
    keys = [("plan", "offset"), ("plan", "offset_imitation_logit"), ("plan", "imitation_logit"),
            ("plan", "bev_logits"), ("plan", "bev_future_logits")]
    keys += [("plan", "metric_logit", m) for m in planner.metrics]
    return [out.get(k) for k in keys]
