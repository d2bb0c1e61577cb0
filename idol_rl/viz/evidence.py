"""Everything the scene pictures show, gathered once per scene: the planner's outputs, the
true scores of its K candidates, the chosen and the oracle candidate, the human and
PDM-Closed plans, and each plan's sub-metrics, simulated states and per-step events.

:func:`explain_scenes` runs the planner (with its per-iteration picture keys on,
:meth:`idol_rl.modules.IDOLPlanner.record_iterations`) and the scorer on a batch and returns
one :class:`SceneEvidence` per scene; :func:`idol_rl.viz.scene_bev` and
:func:`idol_rl.viz.inputs_panel` draw it. A report can keep the evidence and draw what it
needs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from idol_rl.collectors.candidate import nearest_candidate
from idol_rl.evaluation.agents import chosen_candidate
from idol_rl.sim import PDMScorer, plan_poses
from idol_rl.viz.events import step_events

#: the plans every scene picture knows, in drawing order (extra plans come after them)
PLAN_NAMES = ("chosen", "oracle", "human", "pdm_closed")
#: the ranges (m) a scene's rasters cover when no planner says otherwise (the paper's sensors)
DEFAULT_GEOMETRY = {"lidar_range_m": 32.0, "lidar_center_x_m": 0.0, "bev_x_range_m": (0.0, 32.0), "bev_y_range_m": (-32.0, 32.0)}


@dataclass
class PlanEvidence:
    """One plan of a scene, scored: ``trajectory`` [8, 3] (rear-axle poses at t = 0.5 .. 4 s),
    ``metrics`` (sub-metric and aggregate -> value in [0, 1]), ``states`` [41, 11] (the
    tracker's simulated states, :class:`idol_rl.sim.tracker.StateIndex`), ``off_road`` and
    ``collision`` [41] bool and ``off_road_corners`` [41, 4] bool
    (:func:`idol_rl.viz.events.step_events`)."""

    trajectory: torch.Tensor
    metrics: dict[str, float]
    states: torch.Tensor
    off_road: torch.Tensor
    collision: torch.Tensor
    off_road_corners: torch.Tensor


@dataclass
class SceneEvidence:
    """What the pictures of one scene show (module docstring).

    ``index``: the scene's position in its split. ``scene``: its TensorDict (``world``,
    ``expert``, and ``obs`` / ``target`` where features were joined). ``plans``: name ->
    :class:`PlanEvidence` (:data:`PLAN_NAMES`, chosen and oracle only with a planner, then
    any extra plans). ``output``: the planner's ``plan`` outputs for this scene (None without
    a planner); ``candidates``: metric -> [K] true score of every candidate; ``chosen`` /
    ``oracle``: candidate indices. ``geometry``: the raster ranges of the planner
    (``lidar_range_m``, ``lidar_center_x_m``, ``bev_x_range_m``, ``bev_y_range_m``); ``future_times_s``: the
    times of the world model's imagined states.
    """

    index: int
    scene: TensorDictBase
    metric_keys: tuple[str, ...]
    aggregate: str
    plans: dict[str, PlanEvidence]
    output: TensorDictBase | None = None
    candidates: dict[str, torch.Tensor] | None = None
    chosen: int | None = None
    oracle: int | None = None
    geometry: dict = field(default_factory=lambda: dict(DEFAULT_GEOMETRY))
    future_times_s: list[float] = field(default_factory=list)


def explain_scenes(batch: TensorDictBase, scorer: PDMScorer, planner=None, *, indices: list[int] | None = None,
                   extra_plans: Mapping[str, torch.Tensor] | None = None) -> list[SceneEvidence]:
    """The :class:`SceneEvidence` of every scene of ``batch`` [B] (scenes joined with their
    features when a planner is given).

    Args:
        scorer: scores the candidates and plans; its PDM-Closed is the EP reference.
        planner: an :class:`idol_rl.modules.IDOLPlanner` (eval mode, no gradients); its
            imagined futures are decoded for the anchor nearest the expert, as in training,
            so ("plan", "bev_future_logits") compares with ("target", "bev_semantic_future").
        indices: the scenes' positions in their split (default 0 .. B-1).
        extra_plans: name -> [B, 8, 3] more plans to score and draw (a baseline, a test's
            off-road plan).
    """
    b = int(batch.shape[0])
    indices = list(range(b)) if indices is None else list(indices)
    if len(indices) != b:
        raise ValueError(f"explain_scenes: {len(indices)} indices for {b} scenes")
    pdm = scorer.pdm_closed_states(batch)  # [B, 41, 3]: the EP normaliser
    plans = {"human": batch["expert", "trajectory"].float(), "pdm_closed": plan_poses(pdm)}
    output = candidates = chosen = oracle = None
    geometry, times = dict(DEFAULT_GEOMETRY), []
    if planner is not None:
        output = _plan(planner, batch)
        scored = scorer(batch, output["plan", "trajectory"].float(), pdm_closed=pdm)  # [B, K]
        candidates = {m: scored[m] for m in (*scorer.metric_keys, scorer.aggregate_key)}
        chosen, oracle = chosen_candidate(output), candidates[scorer.aggregate_key].argmax(-1)  # [B], [B]
        rows = torch.arange(b)
        traj = output["plan", "trajectory"].float()
        plans = {"chosen": traj[rows, chosen], "oracle": traj[rows, oracle], **plans}
        g = planner.config.geometry
        geometry = {"lidar_range_m": g.lidar_range_m, "lidar_center_x_m": g.lidar_center_x_m, "bev_x_range_m": tuple(g.bev_x_range_m), "bev_y_range_m": tuple(g.bev_y_range_m)}
        times = list(planner.future_times_s)
    for name, traj in (extra_plans or {}).items():
        if name in plans:
            raise ValueError(f"explain_scenes: extra plan '{name}' clashes with a built-in plan name {PLAN_NAMES}")
        plans[name] = traj.float()
    names = list(plans)
    stacked = torch.stack([plans[n] for n in names], 1)  # [B, P, 8, 3]
    result = scorer(batch, stacked, pdm_closed=pdm, return_states=True)  # [B, P]
    events = step_events(batch, result["states"])
    keys = (*scorer.metric_keys, scorer.aggregate_key)
    out = []
    for i in range(b):
        evidence = {n: PlanEvidence(stacked[i, j], {m: float(result[m][i, j]) for m in keys}, result["states"][i, j],
                                    events["off_road"][i, j], events["collision"][i, j], events["off_road_corners"][i, j])
                    for j, n in enumerate(names)}
        out.append(SceneEvidence(
            index=indices[i], scene=batch[i], metric_keys=tuple(scorer.metric_keys), aggregate=scorer.aggregate_key, plans=evidence,
            output=None if output is None else output[i].select("plan"),
            candidates=None if candidates is None else {m: v[i] for m, v in candidates.items()},
            chosen=None if chosen is None else int(chosen[i]), oracle=None if oracle is None else int(oracle[i]),
            geometry=geometry, future_times_s=times))
    return out


def _plan(planner, batch: TensorDictBase) -> TensorDictBase:
    """The planner's outputs on ``batch`` in eval mode, with the per-iteration picture keys,
    the imagined futures decoded for the anchor nearest the expert."""
    was_training, was_recording = planner.training, planner.recording_iterations
    planner.eval()
    planner.record_iterations(True)
    try:
        inputs = batch.select(*planner.in_keys).clone()
        inputs.set(("plan", "future_index"), nearest_candidate(batch["expert", "trajectory"].float(), planner.anchors))
        with torch.no_grad():
            return planner(inputs)
    finally:
        planner.record_iterations(was_recording)
        planner.train(was_training)
