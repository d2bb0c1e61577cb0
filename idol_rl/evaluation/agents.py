"""Agents scored on a test split, and the PDMS table.

An *agent* maps a batch TensorDict [B] (scenes joined with their features) to one
trajectory [B, 8, 3] (rear-axle x, y, heading at t = 0.5 .. 4.0 s, current rear-axle
frame). Privileged agents (PDM-Closed, the human log) read ``world`` / ``expert``; the
learned ones read ``obs`` only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from idol_rl.data.dataset import atomic_write_text
from idol_rl.data.keys import PLAN_DT, PLAN_STEPS
from idol_rl.device import module_device, to_device
from idol_rl.sim import PDMScorer, plan_poses

Agent = Callable[[TensorDictBase], torch.Tensor]
PLAN_TIMES = PLAN_DT * torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32)  # [8] s


def constant_velocity(batch: TensorDictBase) -> torch.Tensor:
    """NAVSIM's constant-velocity agent: the current speed held straight ahead, [B, 8, 3]."""
    v = batch.get(("obs", "ego_status"))[:, 4:6].norm(dim=-1)  # [B] m/s
    out = torch.zeros(v.shape[0], PLAN_STEPS, 3, device=v.device)
    out[..., 0] = v[:, None] * PLAN_TIMES.to(v.device)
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
    model = EgoStatusMLP(hidden)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    batch = TensorDict({"obs": {"ego_status": ego_status.float()}}, batch_size=[ego_status.shape[0]])
    for _ in range(steps):
        loss = (model(batch) - expert.float()).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


class PlannerAgent:
    """A planner as an agent: calling it gives the selected trajectory ("plan", "selected")
    [B, 8, 3] in eval mode; :meth:`plan` gives the planner's whole output (its K candidates
    ("plan", "trajectory") [B, K, 8, 3], ("plan", "score") [B, K], the head logits), which
    :func:`score_scenes` scores candidate by candidate. The batch is moved to the planner's
    device; :meth:`plan`'s output stays there, the selected trajectory comes back on the
    batch's device."""

    def __init__(self, planner: nn.Module):
        self.planner = planner

    @property
    def device(self) -> torch.device:
        return module_device(self.planner)

    def plan(self, batch: TensorDictBase) -> TensorDictBase:
        self.planner.eval()
        with torch.no_grad():
            return self.planner(to_device(batch.select(*self.planner.in_keys).clone(), self.device))

    def __call__(self, batch: TensorDictBase) -> torch.Tensor:
        selected = self.plan(batch).get(("plan", "selected")).float()
        return selected if batch.device is None else selected.to(batch.device)


def planner_agent(planner: nn.Module) -> PlannerAgent:
    """The planner's selected trajectory ("plan", "selected") in eval mode, [B, 8, 3]."""
    return PlannerAgent(planner)


def scene_batches(scenes: TensorDictBase, features: TensorDictBase | None, batch_size: int,
                  keys: Sequence | None = None) -> Iterator[TensorDict]:
    """Yield batch TensorDicts [B] (the last one shorter) over the scenes in order: the scenes
    joined with their features, in memory. ``keys``: only these entries (of the scenes or of
    their features), chosen before anything is read (e.g. a planner's ``in_keys``: not the
    world and the BEV targets it never reads)."""
    if keys is not None:
        scenes = scenes.select(*keys, strict=False)
        features = None if features is None else features.select(*keys, strict=False)
    n = int(scenes.shape[0])
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(start + batch_size, n), device="cpu")  # rows of the (CPU, memory-mapped) split
        batch = scenes[idx].to_tensordict()
        if features is not None:
            batch.update(features[idx].to_tensordict())
        yield batch


#: planner outputs :func:`score_scenes` keeps per candidate, beside the candidates' true scores
PLAN_OUTPUT_KEYS = (("plan", "score"), ("plan", "imitation_logit"))


def score_scenes(scenes: TensorDictBase, features: TensorDictBase | None, agents: Mapping[str, Agent], scorer: PDMScorer,
                 *, batch_size: int = 16, candidates: bool = False, device: torch.device | str | None = None) -> dict[str, TensorDict]:
    """Per-scene sub-metrics and aggregate of each agent's plan: agent -> TensorDict [N].

    The scorer runs on ``device`` (None: the device of the first :class:`PlannerAgent`'s
    planner, else the CPU): each batch is moved there, every other agent plans on the CPU batch
    and its trajectory is moved there; the TensorDicts returned are on the CPU.

    Each TensorDict [N] holds one float entry [N] per ``scorer.metric_keys`` and
    ``scorer.aggregate_key`` (values in [0, 1]). The scorer's PDM-Closed reference (for EP:
    its 0.1 s states) is computed once per batch and shared by every agent; an agent called
    ``pdm_closed`` (:func:`PDM_CLOSED`) gets that very trajectory's 8 poses as its plan.

    With ``candidates``, a :class:`PlannerAgent` has all its K candidates ("plan",
    "trajectory") scored against the same reference, and its TensorDict [N] also holds
    ("candidates", m) [N, K] for every metric and the aggregate, ``chosen`` [N] int64 (the
    candidate that is ("plan", "selected"), the argmax of ("plan", "score")), the outputs
    :data:`PLAN_OUTPUT_KEYS` and ("plan", "metric_logit", m) [N, K]; its per-scene metrics
    are those of its chosen candidate.
    """
    if int(scenes.shape[0]) == 0:
        raise ValueError("score_scenes: no scenes to score")
    keys = (*scorer.metric_keys, scorer.aggregate_key)
    if device is None:
        device = next((a.device for a in agents.values() if isinstance(a, PlannerAgent)), torch.device("cpu"))
    device = torch.device(device)
    parts: dict[str, list[TensorDict]] = {name: [] for name in agents}
    for batch in scene_batches(scenes, features, batch_size):
        on_device = to_device(batch, device)
        pdm = scorer.pdm_closed_states(on_device)  # [B, 41, 3]: NAVSIM's EP normaliser
        for name, agent in agents.items():
            if candidates and isinstance(agent, PlannerAgent):
                parts[name].append(_score_candidates(to_device(agent.plan(batch), device), on_device, scorer, pdm, keys))
                continue
            traj = plan_poses(pdm) if agent is PDM_CLOSED else agent(batch).to(device)
            result = scorer(on_device, traj[:, None], pdm_closed=pdm)  # [B, 1]
            parts[name].append(TensorDict({m: result[m][:, 0].float() for m in keys}, batch_size=[traj.shape[0]]))
    return {name: to_device(torch.cat(rows), torch.device("cpu")) for name, rows in parts.items()}


def _score_candidates(out: TensorDictBase, batch: TensorDictBase, scorer: PDMScorer, pdm: torch.Tensor, keys) -> TensorDict:
    """One batch of :func:`score_scenes` for a planner's output: every candidate scored."""
    traj = out.get(("plan", "trajectory")).float()  # [B, K, 8, 3]
    result = scorer(batch, traj, pdm_closed=pdm)  # [B, K]
    b = traj.shape[0]
    chosen = chosen_candidate(out)  # [B]
    rows = torch.arange(b, device=chosen.device)
    td = TensorDict({m: result[m][rows, chosen].float() for m in keys}, batch_size=[b])
    td.set("chosen", chosen)
    for m in keys:
        td.set(("candidates", m), result[m].float())
    logits = out.get(("plan", "metric_logit"))
    for key in (*PLAN_OUTPUT_KEYS, *(("plan", "metric_logit", m) for m in logits.keys())):
        td.set(key, out.get(key).float())
    return td


def chosen_candidate(out: TensorDictBase) -> torch.Tensor:
    """The index [B] int64 of the candidate a planner executes: ("plan", "selected") among its
    candidates ("plan", "trajectory") [B, K, 8, 3] (the best scored of those equal to it: the
    argmax of ("plan", "score"), as ScoreFusion.select picks)."""
    traj = out.get(("plan", "trajectory")).float()
    match = (traj == out.get(("plan", "selected")).float()[:, None]).flatten(2).all(-1)  # [B, K]
    if not bool(match.any(-1).all()):
        raise ValueError("score_scenes: ('plan', 'selected') is not one of the candidates ('plan', 'trajectory') in every scene")
    return torch.where(match, out.get(("plan", "score")), -torch.inf).argmax(-1)


def evaluate_agents(scenes: TensorDictBase, features: TensorDictBase | None, agents: Mapping[str, Agent], scorer: PDMScorer,
                    *, batch_size: int = 16) -> dict[str, dict[str, float]]:
    """Mean sub-metrics and aggregate of each agent over the scenes: agent -> metric -> value
    (the per-scene values of :func:`score_scenes`, averaged)."""
    return mean_scores(score_scenes(scenes, features, agents, scorer, batch_size=batch_size), scorer)


def mean_scores(scores: Mapping[str, TensorDictBase], scorer: PDMScorer) -> dict[str, dict[str, float]]:
    """agent -> metric -> mean over the scenes of :func:`score_scenes`' per-scene values
    (``scorer.metric_keys`` then ``scorer.aggregate_key``)."""
    keys = (*scorer.metric_keys, scorer.aggregate_key)
    return {name: {m: float(td[m].double().mean()) for m in keys} for name, td in scores.items()}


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


def write_report(run_dir: str | os.PathLike, report: Mapping[str, Mapping[str, float]], title: str, *,
                 extra_markdown: str = "") -> tuple[Path, Path]:
    """report.md (the table, values x 100, then ``extra_markdown``) and report.json (agent ->
    metric -> value in [0, 1])."""
    run_dir = Path(run_dir)
    md, js = run_dir / "report.md", run_dir / "report.json"
    atomic_write_text(md, format_table(report, title) + (f"\n\n{extra_markdown}" if extra_markdown else "") + "\n")
    atomic_write_text(js, json.dumps(report, indent=2, sort_keys=True) + "\n")
    return md, js
