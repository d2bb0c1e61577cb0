"""Agents scored on a test split, and the PDMS table.

An *agent* maps a batch TensorDict [B] (scenes joined with their features) to one
trajectory [B, 8, 3] (rear-axle x, y, heading at t = 0.5 .. 4.0 s, current rear-axle
frame). Privileged agents (PDM-Closed, the human log) read ``world`` / ``expert``; the
learned ones read ``obs`` only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn

from idol_rl.data.dataset import atomic_write_text
from idol_rl.data.keys import PLAN_DT, PLAN_STEPS
from idol_rl.sim import PDMScorer

Agent = Callable[[TensorDictBase], torch.Tensor]
PLAN_TIMES = PLAN_DT * torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32)  # [8] s


def constant_velocity(batch: TensorDictBase) -> torch.Tensor:
    """NAVSIM's constant-velocity agent: the current speed held straight ahead, [B, 8, 3]."""
    v = batch.get(("obs", "ego_status"))[:, 4:6].norm(dim=-1)  # [B] m/s
    out = torch.zeros(v.shape[0], PLAN_STEPS, 3)
    out[..., 0] = v[:, None] * PLAN_TIMES
    return out


def human_log(batch: TensorDictBase) -> torch.Tensor:
    """The logged expert trajectory (privileged), [B, 8, 3]."""
    return batch.get(("expert", "trajectory")).float()


class EgoStatusMLP(nn.Module):
    """NAVSIM's ego-status MLP baseline: ego status [B, 8] -> trajectory [B, 8, 3]."""

    def __init__(self, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(8, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, PLAN_STEPS * 3))

    def forward(self, batch: TensorDictBase) -> torch.Tensor:
        return self.net(batch.get(("obs", "ego_status")).float()).view(-1, PLAN_STEPS, 3)


def train_ego_mlp(ego_status: torch.Tensor, expert: torch.Tensor, *, steps: int = 500, lr: float = 1e-3, seed: int = 0,
                  hidden: int = 256) -> EgoStatusMLP:
    """Fit :class:`EgoStatusMLP` with L1 on (ego status [N, 8], expert [N, 8, 3]), full batch."""
    torch.manual_seed(seed)
    from tensordict import TensorDict

    model = EgoStatusMLP(hidden)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    batch = TensorDict({"obs": {"ego_status": ego_status.float()}}, batch_size=[ego_status.shape[0]])
    for _ in range(steps):
        loss = (model(batch) - expert.float()).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def planner_agent(planner: nn.Module) -> Agent:
    """The planner's selected trajectory ("plan", "selected") in eval mode, [B, 8, 3]."""

    def act(batch: TensorDictBase) -> torch.Tensor:
        planner.eval()
        with torch.no_grad():
            out = planner(batch.select(*planner.in_keys).clone())
        return out.get(("plan", "selected")).float()

    return act


def evaluate_agents(scenes: TensorDictBase, features: TensorDictBase | None, agents: Mapping[str, Agent], scorer: PDMScorer,
                    *, batch_size: int = 16) -> dict[str, dict[str, float]]:
    """Mean sub-metrics and aggregate of each agent over the scenes: agent -> metric -> value.

    The scorer's PDM-Closed reference (for EP) is computed once per batch and shared by
    every agent; an agent called ``pdm_closed`` gets that very trajectory.
    """
    sums: dict[str, dict[str, float]] = {name: {} for name in agents}
    n = int(scenes.shape[0])
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(start + batch_size, n))
        batch = scenes[idx].to_tensordict()
        if features is not None:
            batch.update(features[idx].to_tensordict())
        pdm = scorer.pdm_closed(batch)  # [B, 8, 3]
        for name, agent in agents.items():
            traj = pdm if agent is PDM_CLOSED else agent(batch)
            result = scorer(batch, traj[:, None], pdm_closed=pdm)  # [B, 1]
            for m in (*scorer.metric_keys, scorer.aggregate_key):
                sums[name][m] = sums[name].get(m, 0.0) + float(result[m].sum())
    return {name: {m: v / n for m, v in row.items()} for name, row in sums.items()}


def PDM_CLOSED(batch: TensorDictBase) -> torch.Tensor:  # noqa: N802 - a marker agent, see evaluate_agents
    """Marker agent: PDM-Closed's trajectory (evaluate_agents reuses the scorer's)."""
    raise RuntimeError("PDM_CLOSED is evaluated by evaluate_agents")


def format_table(report: Mapping[str, Mapping[str, float]], title: str = "") -> str:
    """A markdown table: one row per agent, one column per metric (aggregate last)."""
    metrics = list(next(iter(report.values())).keys())
    lines = [f"### {title}", ""] if title else []
    lines.append("| agent | " + " | ".join(metrics) + " |")
    lines.append("|---|" + "---:|" * len(metrics))
    for name, row in report.items():
        lines.append(f"| {name} | " + " | ".join(f"{100 * row[m]:.1f}" for m in metrics) + " |")
    return "\n".join(lines)


def write_report(run_dir: str | os.PathLike, report: Mapping[str, Mapping[str, float]], title: str) -> tuple[Path, Path]:
    """report.md (the table, values x 100) and report.json (agent -> metric -> value in [0, 1])."""
    run_dir = Path(run_dir)
    md, js = run_dir / "report.md", run_dir / "report.json"
    atomic_write_text(md, format_table(report, title) + "\n")
    atomic_write_text(js, json.dumps(report, indent=2, sort_keys=True) + "\n")
    return md, js
