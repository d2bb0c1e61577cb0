"""The batched PDM scorer: NAVSIM's PDMS (v1) and EPDMS (v2) on scene TensorDicts.

Usage::

    scorer = PDMScorer("v2")
    out = scorer(scenes, trajectories)          # scenes [B], trajectories [B, K, 8, 3]
    out["epdms"], out["nc"], out["pdm_closed_trajectory"]   # [B, K], [B, K], [B, K, 8, 3]

Each candidate is scored as NAVSIM scores one agent trajectory together with PDM-Closed
(SCORER.md section 2b): it is simulated and measured on its own, and its EP is normalised by
the larger of its own and PDM-Closed's progress x multiplier. Nothing of one candidate
influences another, so B x K batching equals K separate two-proposal runs. PDM-Closed enters
as NAVSIM caches it: its 41 states at 0.1 s, tracked as they are (pdm_score.py), while a
candidate's 8 poses are interpolated to 0.1 s first.

Traffic (``traffic=``): "log" (default) replays the logged objects, as NAVSIM v1 and NAVSIM
v2's one-stage default (``traffic_agents: non_reactive``, common/default_common.yaml:22);
"reactive" (v2 only) scores every candidate against NAVSIM v2's reactive IDM traffic rolled
out for that candidate (:func:`idol_rl.sim.traffic.reactive_traffic`), what NAVSIM's
two-stage run_pdm_score.py always uses (:77-78, :132-133) and run_pdm_score_one_stage.py uses
with ``traffic_agents=reactive`` (:60-67). As pdm_score.py:146-169 does for its one agent
proposal, PDM-Closed (the EP normaliser) is scored against the candidate's traffic, so each
candidate has its own normaliser, and the human (human filter) against the traffic rolled out
for the human (:178-182). PDM-Closed's own trajectory is planned on the log, as NAVSIM's metric
cache plans it (metric_cache_processor.py:319-322, before and without any traffic policy).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX, PLAN_STEPS, PLAN_STRIDE, SCENE_KEYS
from idol_rl.data.validate import validate
from idol_rl.sim.aggregate import AGGREGATE_KEY, aggregate, ego_progress, human_filter, multiplier
from idol_rl.sim.map_index import MapIndex
from idol_rl.sim.metrics import PROGRESS_THRESHOLD, measure, query_region
from idol_rl.sim.pdm_closed import IDMConfig, pdm_closed_observation, pdm_closed_proposals, plan_poses
from idol_rl.sim.tracker import NUM_STATES, TrackerConfig, initial_state_from_log, interpolate_plan, track
from idol_rl.sim.traffic import ReactiveTrafficConfig, reactive_traffic

VERSIONS = ("v1", "v2")
#: The background traffic a scorer measures NC and TTC against: the logged objects, or
#: NAVSIM v2's reactive IDM agents (:func:`idol_rl.sim.traffic.reactive_traffic`).
TRAFFIC = ("log", "reactive")
#: The revision of the rules the scorer follows. Bump it with every change that moves a score
#: (a rule read anew from NAVSIM's code, a tracker or IDM default): metric caches record it and
#: one written under other rules is refused (:func:`idol_rl.collectors.metric_cache.load_metric_cache`).
#: 2 (2026-12-17): TTC's own ignore list, TTC cone 30 deg, stopped track 5e-2 m/s, tracker and
#: HC start states with steering and yaw rate 0, NAVSIM's speed-fit matrix, the human filter.
#: 3: PDM-Closed's 41 states at 0.1 s are the EP normaliser's reference (not 8 poses of them),
#: and its IDM follows NAVSIM's PDMGenerator (lead refreshed every second step, the path's end
#: a stopped lead, its driving corridor; ``IDMConfig.navsim_lead_quirks``).
#: 4: HC's past is NAVSIM's: the 2 Hz log frames at t = -1.5 .. 0 s interpolated to the 14
#: samples t = -1.5 .. -0.2 s (:func:`idol_rl.sim.metrics.past_states`), not the 10 Hz log.
#: 5: PDM-Closed (the EP normaliser) sees what NAVSIM's does: the objects of t = 0 forecast at
#: constant velocity and the lights of t = 0, for its IDM leads and for ranking its proposals
#: (:func:`idol_rl.sim.pdm_closed.pdm_closed_observation`), not the logged future
#: (``IDMConfig.leads_from_logged_future``).
#: 6: PDM-Closed observes at most the 50 vehicles, 25 pedestrians, 10 bicycles and 50 static
#: objects nearest to the ego's centre (pdm_object_manager.py ``MAX_DYNAMIC_OBJECTS``,
#: ``MAX_STATIC_OBJECTS``) and ignores the objects whose box touches the ego's at t = 0
#: (pdm_observation.py ``collided_track_ids``), as leads and for ranking its proposals
#: (:func:`idol_rl.sim.pdm_closed._observed_objects`); ``IDMConfig(max_vehicles=None,
#: max_pedestrians=None, max_bicycles=None, max_static_objects=None,
#: ignore_initial_overlaps=False)`` follows rules 5.
#: 7: PDM-Closed's geometry is NAVSIM's on curves too (pdm_generator.py, pdm_path.py): each
#: offset path a polyline of its own (``parallel_discrete_path``) with its own arc length, onto
#: which the ego is projected and along which its (x, y, heading) states are interpolated; the
#: lead gap is the distance between the ego's box and the lead's, the lead's speed is projected
#: on the ego's heading, the driving corridor is the buffered polyline
#: (:func:`idol_rl.sim.pdm_closed.pdm_closed_proposals`). Rules 6's path-coordinate geometry
#: (along the centreline, exact on straight roads only) is not kept.
#: 8: PDM-Closed's red lights are NAVSIM's obstacles (pdm_observation.py, pdm_generator.py): the
#: connector's polygon leads when it meets the driving corridor and its centroid projects ahead
#: of the ego, at the ego box's distance to it (0 once they overlap), and is ignored when it
#: holds the ego's box at t = 0; rules 7's light led only while its entry along the path was
#: ahead of the ego's front, at the front's distance to that entry.
SCORER_RULES = 8
METRIC_KEYS = {
    "v1": ("nc", "dac", "ep", "ttc", "comfort"),
    "v2": ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec"),
}
_NEEDED = tuple(s for s in SCENE_KEYS if s.key[0] in ("world", "expert"))


def _check_trajectories(name: str, x, batch: int, ndim_plan: int = 4, *, states: bool = False) -> torch.Tensor:
    """``x`` as a [B, K, 8, 3] (``ndim_plan`` 4) or [B, 8, 3] plan; with ``states``, a
    [B, 41, 3] 0.1 s state sequence is accepted too."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"'{name}' must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"'{name}' must be floating point, got {x.dtype}")
    want = "[B, K, 8, 3]" if ndim_plan == 4 else ("[B, 41, 3] (0.1 s states) or [B, 8, 3]" if states else "[B, 8, 3]")
    steps = (PLAN_STEPS, NUM_STATES) if states else (PLAN_STEPS,)
    if x.ndim != ndim_plan or x.shape[0] != batch or x.shape[-1] != 3 or x.shape[-2] not in steps:
        raise ValueError(f"'{name}': expected shape {want} with B={batch}, got {list(x.shape)}")
    bad = ~torch.isfinite(x)
    if bad.any():
        where = bad.nonzero()[0].tolist()
        raise ValueError(f"'{name}': {int(bad.sum())} non-finite values (NaN / inf), first at index {where}")
    return x


class PDMScorer:
    """NAVSIM's PDM score, batched over scenes and candidates (pure torch, CPU or GPU).

    Args:
        version: "v1" (PDMS: nc, dac, ep, ttc, comfort) or "v2" (EPDMS: nc, dac, ddc, tlc,
            ep, ttc, lk, hc, ec).
        human_filter: v2 only; lift every sub-metric that is 0 for the logged human
            trajectory (scored alone, without its logged past: its HC is always 1) to 1
            before aggregation (SCORER.md section 3). None (default): NAVSIM's default, on
            for v2 (pdm_scorer.yaml human_penalty_filter: True) and off for v1.
        dtype: computation dtype (float64 matches NAVSIM's numpy code; outputs are float32).
        cell: map-index grid cell (m); a speed knob, results do not depend on it.
        tracker: LQR / bicycle parameters; idm: PDM-Closed parameters.
        traffic: "log" (default: the logged objects, NAVSIM v1 and NAVSIM v2's one-stage
            default) or "reactive" (v2 only: NAVSIM v2's reactive IDM traffic, rolled out per
            candidate; see the module docstring).
        traffic_config: :class:`ReactiveTrafficConfig` of ``traffic="reactive"`` (default:
            NAVSIM's navsim_IDM_traffic_agents.yaml values).

    Call with ``scenes`` (TensorDict [B], scene contract of :mod:`idol_rl.data.keys`) and
    ``trajectories`` [B, K, 8, 3] (rear-axle x, y, heading at t = 0.5 .. 4.0 s, current
    rear-axle frame). Returns a TensorDict [B, K] with the version's sub-metrics, the
    aggregate (``pdms`` or ``epdms``), ``progress`` (raw EP progress, m),
    ``pdm_closed_trajectory`` [B, K, 8, 3] (PDM-Closed's poses at 0.5 .. 4.0 s, the same for
    every K), ``pdm_closed_reference`` [B, K, 41, 3] (the 0.1 s poses its EP normaliser
    tracked) and, with ``return_states``, ``states`` [B, K, 41, 11] (see
    ``tracker.StateIndex``).
    """

    def __init__(
        self,
        version: str = "v1",
        *,
        human_filter: bool | None = None,
        dtype: torch.dtype = torch.float64,
        cell: float = 1.0,
        tracker: TrackerConfig | None = None,
        idm: IDMConfig | None = None,
        traffic: str = "log",
        traffic_config: ReactiveTrafficConfig | None = None,
    ):
        if version not in VERSIONS:
            raise ValueError(f"PDMScorer version must be one of {VERSIONS}, got {version!r}")
        if traffic not in TRAFFIC:
            raise ValueError(f"PDMScorer traffic must be one of {TRAFFIC}, got {traffic!r}")
        if traffic == "reactive" and version != "v2":
            raise ValueError(
                "PDMScorer('v1', traffic='reactive'): reactive traffic is a NAVSIM v2 feature (NAVSIM v1 replays the log, "
                "and v1's TTC reads objects up to t = 4.9 s while the reactive rollout covers t = 0 .. 4.0 s); "
                "use version='v2' or traffic='log'"
            )
        if traffic_config is not None and traffic != "reactive":
            raise ValueError("traffic_config configures traffic='reactive'; this scorer replays the log (traffic='log')")
        if human_filter is None:
            human_filter = version == "v2"
        if human_filter and version != "v2":
            raise ValueError("the human filter is part of EPDMS (version='v2')")
        self.version = version
        self.human_filter = bool(human_filter)
        self.dtype = dtype
        self.cell = cell
        self.tracker = tracker or TrackerConfig()
        self.idm = idm or IDMConfig()
        self.traffic = traffic
        self.traffic_config = (traffic_config or ReactiveTrafficConfig()) if traffic == "reactive" else None
        self.metric_keys = METRIC_KEYS[version]
        self.aggregate_key = AGGREGATE_KEY[version]

    # ------------------------------------------------------------------------------
    def _prepare(self, scenes: TensorDictBase) -> TensorDictBase:
        if not isinstance(scenes, TensorDictBase):
            raise TypeError(f"scenes must be a TensorDict, got {type(scenes).__name__}")
        if scenes.batch_dims != 1:
            raise ValueError(f"scenes must have batch size [B], got {list(scenes.batch_size)}")
        validate(scenes, _NEEDED, required=_NEEDED)
        return scenes

    def _initial_state(self, scenes: TensorDictBase, log_index: int) -> torch.Tensor:
        ego = scenes["world", "ego"]
        d = self.dtype
        return initial_state_from_log(ego["pose"].to(d), ego["velocity"].to(d), ego["acceleration"].to(d), log_index)  # [B, 11]

    def reference(self, scenes: TensorDictBase, trajectories: torch.Tensor, *, log_index: int = CURRENT_INDEX) -> torch.Tensor:
        """The 0.1 s poses [B, K, 41, 3] the tracker follows for plans [B, K, 8, 3] (the logged
        rear-axle pose at ``log_index`` prepended, interpolated linearly); a [B, K, 41, 3]
        state sequence (PDM-Closed's) is its own reference."""
        b, k, p = trajectories.shape[:3]
        if p == NUM_STATES:
            return trajectories.to(self.dtype)
        pose = self._initial_state(scenes, log_index)[:, None, :3].expand(b, k, 3).reshape(b * k, 3)
        return interpolate_plan(pose, trajectories.to(self.dtype).reshape(b * k, p, 3)).reshape(b, k, NUM_STATES, 3)

    def simulate(self, scenes: TensorDictBase, trajectories: torch.Tensor, *, log_index: int = CURRENT_INDEX) -> torch.Tensor:
        """Simulated states [B, K, 41, 11] of plans [B, K, 8, 3] (or 0.1 s references
        [B, K, 41, 3], see :meth:`reference`) tracked from the logged ego state at
        ``log_index`` (the plan's start time)."""
        references = self.reference(scenes, trajectories, log_index=log_index)
        b, k = references.shape[:2]
        init = self._initial_state(scenes, log_index)[:, None].expand(b, k, -1).reshape(b * k, -1)
        states = track(init, references.reshape(b * k, NUM_STATES, 3), self.tracker)
        return states.reshape(b, k, *states.shape[1:])

    def _simulate_with_previous(self, scenes, proposals, previous=None):
        """States of the proposals and (EC) of the plans made 0.5 s earlier, or None."""
        states = self.simulate(scenes, proposals)
        if previous is None:
            return states, None
        return states, self.simulate(scenes, previous, log_index=CURRENT_INDEX - PLAN_STRIDE)

    def _raw(self, scenes, proposals, previous=None):
        """Raw metrics of proposals against the logged objects (and their states)."""
        states, prev_states = self._simulate_with_previous(scenes, proposals, previous)
        return self._measure(scenes, states, prev_states), states

    def _measure(self, scenes, states, prev_states=None, objects=None):
        # The map index covers only where these states' boxes go (module map_index).
        index = MapIndex(scenes, cell=self.cell, region=query_region(states))
        return measure(self.version, scenes, index, states, previous_states=prev_states, objects=objects)

    def _raw_reactive(self, scenes, proposals, previous, k: int):
        """Raw metrics [B, 2K (+1)] of proposals [B, K + 1 (+1)] (candidates, PDM-Closed, the
        human) in reactive traffic: the K candidates, PDM-Closed once against each candidate's
        traffic (pdm_score.py:146-169), then the human against its own (:178-192)."""
        states, prev_states = self._simulate_with_previous(scenes, proposals, previous)  # [B, K + 1 (+1), 41, 11]
        human = list(range(k + 1, proposals.shape[1]))
        # The rollout runs in float32, reactive_traffic's default: NC and TTC read object boxes
        # in float32 anyway (EgoGeometry), and float64 costs 1.7x the time for < 0.1 mm of
        # position (8 highway scenes x 256 plans).
        traffic = reactive_traffic(scenes, states[:, list(range(k)) + human], self.traffic_config)  # [B, K (+1)]
        traffic = traffic.select("pose", "velocity", "valid", "size", "class", "is_agent")
        rows = torch.tensor(list(range(k)) + [k] * k + human, device=states.device)  # state rows
        tracks = torch.tensor(list(range(k)) * 2 + list(range(k, k + len(human))), device=states.device)  # their traffic
        objects = traffic[:, tracks]
        states = states.index_select(1, rows)
        if prev_states is not None:
            prev_states = prev_states.index_select(1, rows)
        return self._measure(scenes, states, prev_states, objects), states

    def _finish(self, raw: dict, ref_progress: torch.Tensor, ref_product: torch.Tensor) -> dict:
        out = dict(raw)
        out["ep"] = ego_progress(self.version, raw["progress"], multiplier(raw, self.version), ref_progress, ref_product, PROGRESS_THRESHOLD)
        if self.version == "v2" and "ec" not in out:
            out["ec"] = torch.ones_like(out["nc"])
        return out

    def pdm_closed_states(self, scenes: TensorDictBase) -> torch.Tensor:
        """PDM-Closed's trajectory as NAVSIM's metric cache holds it, [B, 41, 3] rear-axle
        poses at t = 0, 0.1, .., 4.0 s: the best of its 15 proposals under this scorer (each
        tracked as it is, EP normalised across the proposals, as PDM-Closed does), scored in
        what PDM-Closed observes (:func:`~idol_rl.sim.pdm_closed.pdm_closed_observation`). This is
        what ``pdm_closed=`` takes for NAVSIM's EP normaliser; pose 0 is the ego's projection
        on the chosen path."""
        scenes = self._prepare(scenes)
        proposals = pdm_closed_proposals(scenes, self.idm, self.dtype)  # [B, 15, 41, 3]
        # Ranked in what PDM-Closed observes (NAVSIM's: the objects of t = 0 forecast at
        # constant velocity, the lights of t = 0), not in the log the candidates are scored in.
        raw, _ = self._raw(pdm_closed_observation(scenes, self.idm), proposals)
        group = (raw["progress"] * multiplier(raw, self.version)).amax(1, keepdim=True)
        metrics = self._finish(raw, group, torch.ones_like(group))
        score = aggregate(metrics, self.version, with_ec=False)  # [B, 15]
        best = score.argmax(1)  # first best, proposals in NAVSIM's order
        return proposals[torch.arange(proposals.shape[0], device=best.device), best].float()

    def pdm_closed(self, scenes: TensorDictBase) -> torch.Tensor:
        """PDM-Closed's plan [B, 8, 3]: the poses at 0.5 .. 4.0 s of
        :meth:`pdm_closed_states` (what a planner outputs). Passed as ``pdm_closed=`` it is
        re-interpolated like a candidate, which is not NAVSIM's normaliser: pass the states."""
        return plan_poses(self.pdm_closed_states(scenes))

    # ------------------------------------------------------------------------------
    def __call__(
        self,
        scenes: TensorDictBase,
        trajectories: torch.Tensor,
        *,
        pdm_closed: torch.Tensor | None = None,
        previous_trajectory: torch.Tensor | None = None,
        synthetic: torch.Tensor | None = None,
        return_states: bool = False,
    ) -> TensorDict:
        """Score candidates; see the class docstring.

        Args:
            scenes: TensorDict [B].
            trajectories: [B, K, 8, 3] candidates (K may be 0: empty result).
            pdm_closed: optional precomputed PDM-Closed: its states [B, 41, 3] at
                t = 0 .. 4.0 s (:meth:`pdm_closed_states`, tracked as they are: NAVSIM's EP
                normaliser) or a plan [B, 8, 3] (interpolated like a candidate, as rules 2
                did). Default: the states, computed.
            previous_trajectory: v2 EC; the plan made at t = -0.5 s, [B, K, 8, 3] or
                [B, 8, 3]: its poses for t = 0.0 .. 3.5 s in the current rear-axle frame,
                simulated from the logged ego state at t = -0.5 s. Without it EC = 1 and its
                weight drops out (divisor 14).
            synthetic: optional [B] bool, the scenes that are synthetic (two-stage stage-2)
                ones: NAVSIM applies the human filter to original scenes only. Default: all
                scenes original.
            return_states: also return the simulated ``states`` [B, K, 41, 11].
        """
        scenes = self._prepare(scenes)
        b = scenes.batch_size[0]
        trajectories = _check_trajectories("trajectories", trajectories, b)
        k = trajectories.shape[1]
        device = trajectories.device
        if previous_trajectory is not None:
            if self.version != "v2":
                raise ValueError("previous_trajectory (EC) is a v2 metric; this scorer is v1")
            nd = 3 if previous_trajectory.ndim == 3 else 4
            previous_trajectory = _check_trajectories("previous_trajectory", previous_trajectory, b, nd)
            if nd == 3:
                previous_trajectory = previous_trajectory[:, None].expand(b, k, PLAN_STEPS, 3)
            elif previous_trajectory.shape[1] != k:
                raise ValueError(f"'previous_trajectory': expected shape [B, K, 8, 3] with K={k}, got {list(previous_trajectory.shape)}")
        if synthetic is not None:
            synthetic = torch.as_tensor(synthetic, device=device)
            if synthetic.dtype != torch.bool or tuple(synthetic.shape) != (b,):
                raise ValueError(f"'synthetic': expected a bool tensor of shape [{b}], got {synthetic.dtype} {list(synthetic.shape)}")
        if pdm_closed is None:
            pdm_closed = self.pdm_closed_states(scenes)
        else:
            pdm_closed = _check_trajectories("pdm_closed", pdm_closed, b, 3, states=True)
        pdm_closed = pdm_closed.to(device)
        keys = list(self.metric_keys) + [self.aggregate_key, "progress"]
        if k == 0:
            empty = {key: torch.zeros(b, 0, device=device) for key in keys}
            empty["pdm_closed_trajectory"] = torch.zeros(b, 0, PLAN_STEPS, 3, device=device)
            empty["pdm_closed_reference"] = torch.zeros(b, 0, NUM_STATES, 3, device=device)
            if return_states:
                empty["states"] = torch.zeros(b, 0, NUM_STATES, 11, device=device)
            return TensorDict(empty, batch_size=[b, 0])

        # All proposals as 0.1 s references: the candidates' (and the human's) 8 poses
        # interpolated, PDM-Closed's states as they are (or its plan interpolated).
        refs = [self.reference(scenes, trajectories), self.reference(scenes, pdm_closed[:, None])]
        if self.human_filter:
            refs.append(self.reference(scenes, scenes["expert", "trajectory"][:, None]))
        proposals = torch.cat(refs, 1)  # [B, K + 1 (+1), 41, 3]
        previous = None
        if previous_trajectory is not None:
            # EC of PDM-Closed and the human is never read: their rows only keep the shapes.
            prev = self.reference(scenes, previous_trajectory, log_index=CURRENT_INDEX - PLAN_STRIDE)
            previous = torch.cat([prev, proposals[:, k:]], 1)
        if self.traffic == "log":
            raw, states = self._raw(scenes, proposals, previous)
            n_ref = 1  # PDM-Closed's row, one for every candidate
        else:
            raw, states = self._raw_reactive(scenes, proposals, previous, k)
            n_ref = k  # PDM-Closed's rows, one in each candidate's traffic
        prod = multiplier(raw, self.version)
        ref_p, ref_m = raw["progress"][:, k : k + n_ref], prod[:, k : k + n_ref]  # [B, 1 or K]
        metrics = self._finish({n: v[:, :k] for n, v in raw.items()}, ref_p, ref_m)
        if self.human_filter:
            h = k + n_ref
            human_raw = {n: v[:, h : h + 1] for n, v in raw.items()}
            # NAVSIM scores the human alone and without its logged past, so its HC is 1
            # (_calculate_history_comfort without a past trajectory): HC is never lifted.
            human_raw["hc"] = torch.ones_like(human_raw["hc"])
            human = self._finish(human_raw, human_raw["progress"], multiplier(human_raw, self.version))
            if synthetic is not None:  # no filter on synthetic scenes: nothing counts as failed
                human = {n: torch.where(synthetic[:, None], torch.ones_like(v), v) for n, v in human.items()}
            metrics = human_filter(metrics, human)
        score = aggregate(metrics, self.version, with_ec=previous_trajectory is not None)
        out = {key: metrics[key].float() for key in self.metric_keys}
        out[self.aggregate_key] = score.float()
        out["progress"] = metrics["progress"].float()
        pdm_plan = plan_poses(pdm_closed) if pdm_closed.shape[1] == NUM_STATES else pdm_closed
        out["pdm_closed_trajectory"] = pdm_plan.float()[:, None].expand(b, k, PLAN_STEPS, 3)
        out["pdm_closed_reference"] = proposals[:, k].float()[:, None].expand(b, k, NUM_STATES, 3)
        if return_states:
            out["states"] = states[:, :k].float()
        return TensorDict(out, batch_size=[b, k])


class PDMClosedPlanner:
    """PDM-Closed as a privileged baseline planner: ``planner(scenes)`` -> [B, 8, 3].

    Args:
        version: scorer version that ranks its 15 proposals.
        scorer: an existing :class:`PDMScorer` (overrides ``version``).
    """

    def __init__(self, version: str = "v1", *, scorer: PDMScorer | None = None):
        self.scorer = scorer or PDMScorer(version)

    def __call__(self, scenes: TensorDictBase) -> torch.Tensor:
        return self.scorer.pdm_closed(scenes)
