"""Reference PDM scorer (NAVSIM v1 PDMS and v2 EPDMS), one proposal at a time, for tests only.

Written straight from /work/shared/spec/SCORER.md with shapely polygons for every geometric
test, scipy's Savitzky-Golay filter for the comfort derivatives and the reference tracker of
:mod:`tests.sim.reference.tracker`. It shares no code with ``idol_rl.sim``: the point is two
implementations of one spec that must agree.

Conventions: poses are rear-axle (x, y, heading) in the current rear-axle frame of the scene;
"step" t = 0 .. 40 is a 0.1 s simulation step, i.e. log index ``CURRENT_INDEX + t``.

Readings of the spec where it leaves a choice (a disagreement with the batched scorer on one
of these is a question for the spec, not a bug of either side):

* NC and TTC keep separate ignore lists, each empty at the start of the proposal: an object NC
  finds not at fault is skipped by NC after that check; an object TTC finds not at fault at
  (step t, offset k) is skipped by TTC at every later (step, offset), steps outer and offsets
  inner (NAVSIM's ``_calculate_ttc``).
* "Stopped" objects: speed at the first valid step in t = 0 .. 40; centroid = box centre at
  the step tested.
* Point tests (corners, centre, rear axle) are strict interior (``shapely.contains_xy``);
  polygon tests (collisions, red lights, the front bumper) are ``intersects`` (touching counts).
* "In an intersection": the box centre for DDC (v2) and LK, the rear axle for TTC.
* The tracker's start state has steering angle, steering rate, yaw rate and yaw acceleration 0
  (as NAVSIM builds it from the log), and so has the logged past of HC.
* HC moves the acceleration to the box centre along x only, a_x + 1.461 (w^2 + alpha) (nuPlan's
  convention); a_y is unchanged. EC uses the rear-axle accelerations of the states.
* EC features are filtered over each plan's own 41 states, then compared on the overlap.
* PDM-Closed contributes only its multiplicative product and raw progress (EP normaliser).
  Given as its 41 poses at 0.1 s (NAVSIM's cached trajectory) it is tracked as it is, pose 0
  included; given as 8 poses it is interpolated like a plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
import torch
from shapely.geometry import LineString, Point

from idol_rl.data import keys

from .comfort import comfort_v1, extended_comfort, history_comfort
from .geometry import SceneGeometry, build_geometry, ego_geometry, points_in_any, scene_arrays
from .tracker import HEADING, NUM_STATES, VX, VY, X, Y, initial_state, track

# Thresholds (SCORER.md section 2).
EGO_STOPPED_SPEED = 0.05  # [m/s] NC rule 1 (<=)
TRACK_STOPPED_SPEED = 5e-2  # [m/s] NC rule 2 (<=): nuPlan v1.2 is_track_stopped
TTC_STOPPED_SPEED = 5e-3  # [m/s] TTC: an ego slower than this (<) is skipped
BEHIND_ANGLE = np.deg2rad(150.0)
AHEAD_ANGLE = np.deg2rad(30.0)  # TTC (<): nuPlan v1.2 is_agent_ahead default
DDC_WINDOW = 10  # steps (1 s)
DDC_COMPLIANT, DDC_VIOLATION = 2.0, 6.0  # [m]
PROGRESS_MIN = 5.0  # [m] EP normaliser threshold
TTC_OFFSETS = (0, 3, 6, 9)  # steps: projections 0, 0.3, 0.6, 0.9 s ahead
TTC_LAST_STEP = {"v1": 40, "v2": 31}
LK_DISTANCE = 0.5  # [m]
LK_MAX_COUNT = 20  # steps

WEIGHTS_V1 = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}
WEIGHTS_V2 = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0, "ec": 2.0}
MULTIPLICATIVE = {"v1": ("nc", "dac"), "v2": ("nc", "dac", "ddc", "tlc")}
HUMAN_FILTERED = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")


# ----------------------------------------------------------------------------------------
# Input handling
# ----------------------------------------------------------------------------------------
def _plan_array(trajectory, name: str, states: bool = False) -> np.ndarray:
    """[8, 3] plan (or, with ``states``, also [41, 3] poses at 0.1 s) as float64 numpy."""
    if isinstance(trajectory, torch.Tensor):
        trajectory = trajectory.detach().cpu().double().numpy()
    arr = np.asarray(trajectory, dtype=np.float64)
    shapes = [(keys.PLAN_STEPS, 3)] + ([(NUM_STATES, 3)] if states else [])
    if arr.shape not in shapes:
        raise ValueError(f"{name}: expected shape {' or '.join(str(list(s)) for s in shapes)} (x, y, heading), got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: {int((~np.isfinite(arr)).sum())} non-finite values")
    return arr


def simulate_reference(scene, trajectory, start_index: int = keys.CURRENT_INDEX) -> np.ndarray:
    """Track a plan with the reference LQR + kinematic bicycle.

    Args:
        scene: one scene TensorDict (batch size []), keys of ``idol_rl.data.keys``.
        trajectory: [8, 3] rear-axle poses, 0.5 s apart after the start time, in the current
            rear-axle frame (torch or numpy).
        start_index: log index of the logged ego state the simulation starts from.

    Returns:
        [41, 11] float64 states at 0.1 s (fields of SCORER.md section 0 in that order).
    """
    plan = _plan_array(trajectory, "trajectory")
    ego = scene_arrays(scene)["world"]["ego"]
    return track(initial_state(ego, start_index), plan)


# ----------------------------------------------------------------------------------------
# Per-step ego areas
# ----------------------------------------------------------------------------------------
@dataclass
class EgoAreas:
    multiple_lanes: np.ndarray  # [41]
    non_drivable: np.ndarray  # [41]
    oncoming: np.ndarray  # [41]
    centre_in_intersection: np.ndarray  # [41]
    rear_axle_in_intersection: np.ndarray  # [41]


def ego_areas(geo: SceneGeometry, corners: np.ndarray, centres: np.ndarray, rear_axle: np.ndarray) -> EgoAreas:
    n = len(centres)
    # Per lane: how many of the 4 corners it holds at each step.
    counts = [points_in_any(polys, corners).sum(axis=-1) for polys in geo.lanes_by_id.values()]
    counts = np.stack(counts, axis=0) if counts else np.zeros((0, n), dtype=int)  # [lanes, T]
    lanes_touched = (counts > 0).sum(axis=0)
    one_lane_holds_all = (counts == 4).any(axis=0)
    return EgoAreas(
        multiple_lanes=(lanes_touched > 1) & ~one_lane_holds_all,
        non_drivable=points_in_any(geo.drivable, corners).sum(axis=-1) < 4,
        oncoming=~points_in_any(geo.on_route, centres),
        centre_in_intersection=points_in_any(geo.intersections, centres),
        rear_axle_in_intersection=points_in_any(geo.intersections, rear_axle),
    )


def _relative_angle(ego_pose: np.ndarray, point: np.ndarray) -> float:
    """Angle [rad, 0..pi] between the ego heading and the rear-axle -> point direction."""
    d = point - ego_pose[:2]
    norm = np.hypot(d[0], d[1])
    if norm == 0.0:
        return 0.0
    cos = (np.cos(ego_pose[2]) * d[0] + np.sin(ego_pose[2]) * d[1]) / norm
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _first_appearance(geo: SceneGeometry, obj: int) -> int:
    """Log index of the object's first valid step in the horizon t = 0 .. 40."""
    window = geo.obj_valid[obj, keys.CURRENT_INDEX : keys.CURRENT_INDEX + NUM_STATES]
    return keys.CURRENT_INDEX + int(np.argmax(window))


# ----------------------------------------------------------------------------------------
# Sub-metrics
# ----------------------------------------------------------------------------------------
def no_at_fault_collision(geo, states, corners, areas) -> float:
    """NC; an object found not at fault is ignored by NC for the rest of the proposal."""
    ego_polys = shapely.polygons(corners)  # [41]
    ignored: set[int] = set()
    score = 1.0
    for t in range(NUM_STATES):
        idx, polys = geo.objects_at(t)
        if len(idx) == 0:
            continue
        hits = np.flatnonzero(shapely.intersects(ego_polys[t], polys))
        for h in hits:
            obj = int(idx[h])
            if obj in ignored:
                continue
            ego_speed = np.hypot(states[t, VX], states[t, VY])
            first = _first_appearance(geo, obj)
            obj_speed = np.hypot(*geo.obj_velocity[obj, first])
            centroid = geo.obj_pose[obj, keys.CURRENT_INDEX + t, :2]
            if ego_speed <= EGO_STOPPED_SPEED:
                at_fault = False
            elif not geo.obj_is_agent[obj] or obj_speed <= TRACK_STOPPED_SPEED:
                at_fault = True
            elif _relative_angle(states[t, :3], centroid) > BEHIND_ANGLE:
                at_fault = False
            elif LineString([corners[t, 0], corners[t, 3]]).intersects(polys[h]):
                at_fault = True
            else:
                at_fault = bool(areas.multiple_lanes[t] or areas.non_drivable[t])
            if at_fault:
                value = 0.0 if int(geo.obj_class[obj]) in keys.AGENT_CLASSES else 0.5
                score = min(score, value)
            else:
                ignored.add(obj)
    return score


def driving_direction(centres: np.ndarray, areas: EgoAreas, version: str) -> float:
    step = np.zeros(len(centres))
    step[1:] = np.linalg.norm(np.diff(centres, axis=0), axis=-1)
    counts = areas.oncoming.copy()
    if version == "v2":
        counts &= ~areas.centre_in_intersection
    step[~counts] = 0.0
    worst = max(step[max(0, t - DDC_WINDOW) : t + 1].sum() for t in range(len(step)))
    if worst < DDC_COMPLIANT:
        return 1.0
    if worst < DDC_VIOLATION:
        return 0.5
    return 0.0


def traffic_light(geo: SceneGeometry, corners: np.ndarray) -> float:
    if not geo.lights:
        return 1.0
    ego_polys = shapely.polygons(corners)
    for t in range(NUM_STATES):
        for poly in geo.red_lights_at(t):
            if shapely.intersects(ego_polys[t], poly):
                return 0.0
    return 1.0


def raw_progress(geo: SceneGeometry, centres: np.ndarray) -> float:
    start = geo.route.project(Point(centres[0]))
    end = geo.route.project(Point(centres[-1]))
    return max(end - start, 0.0)


def time_to_collision(geo, states, corners, areas, version: str) -> float:
    """TTC in {0, 1}, with TTC's own ignore list (empty at the start; NC's does not reach it)."""
    speeds = np.hypot(states[:, VX], states[:, VY])
    direction = np.stack([np.cos(states[:, HEADING]), np.sin(states[:, HEADING])], axis=-1)  # [41, 2]
    ignored: set[int] = set()
    for t in range(TTC_LAST_STEP[version] + 1):
        if speeds[t] < TTC_STOPPED_SPEED:
            continue
        ego_in_risky_area = bool(
            areas.multiple_lanes[t] or areas.non_drivable[t] or areas.rear_axle_in_intersection[t]
        )
        for k in TTC_OFFSETS:
            idx, polys = geo.objects_at(t + k)
            if len(idx) == 0:
                continue
            shifted = corners[t] + speeds[t] * direction[t] * (k * 0.1)
            hits = np.flatnonzero(shapely.intersects(shapely.polygons(shifted), polys))
            for h in hits:
                obj = int(idx[h])
                if obj in ignored:
                    continue
                centroid = geo.obj_pose[obj, keys.CURRENT_INDEX + t + k, :2]
                angle = _relative_angle(states[t, :3], centroid)
                if angle < AHEAD_ANGLE or (ego_in_risky_area and angle <= BEHIND_ANGLE):
                    return 0.0  # TTC is 0 from here on whatever the list holds later
                ignored.add(obj)
    return 1.0


def lane_keeping(geo: SceneGeometry, centres: np.ndarray, areas: EgoAreas) -> float:
    distances = shapely.distance(geo.route, shapely.points(centres))
    counter = 0
    for t in range(len(centres)):
        if areas.centre_in_intersection[t]:
            continue
        counter = counter + 1 if distances[t] > LK_DISTANCE else 0
        if counter >= LK_MAX_COUNT:
            return 0.0
    return 1.0


# ----------------------------------------------------------------------------------------
# One proposal, two proposals, aggregation
# ----------------------------------------------------------------------------------------
def _proposal_metrics(
    geo, arrays, states, version, previous_states=None, normaliser_only: bool = False, history: bool = True
) -> tuple[dict[str, float], float]:
    """Every sub-metric except EP, and the raw progress [m].

    ``normaliser_only``: just the multiplicative metrics (what PDM-Closed contributes to EP).
    ``history``: False scores without the logged past, as NAVSIM scores the human for its
    filter: HC is then 1 (NAVSIM computes no comfort without a past trajectory).
    """
    corners, centres = ego_geometry(states)
    areas = ego_areas(geo, corners, centres, states[:, [X, Y]])
    nc = no_at_fault_collision(geo, states, corners, areas)
    m = {"nc": nc, "dac": 0.0 if areas.non_drivable.any() else 1.0}
    if version == "v2":
        m["ddc"] = driving_direction(centres, areas, version)
        m["tlc"] = traffic_light(geo, corners)
    if normaliser_only:
        return m, raw_progress(geo, centres)
    m["ttc"] = time_to_collision(geo, states, corners, areas, version)
    if version == "v1":
        m["comfort"] = comfort_v1(states)
    else:
        m["lk"] = lane_keeping(geo, centres, areas)
        m["hc"] = history_comfort(states, arrays["world"]["ego"]) if history else 1.0
        m["ec"] = 1.0 if previous_states is None else extended_comfort(states, previous_states)
    return m, raw_progress(geo, centres)


def _product(m: dict[str, float], version: str) -> float:
    out = 1.0
    for name in MULTIPLICATIVE[version]:
        out *= m[name]
    return out


def _ego_progress(raw: float, product: float, normaliser: float, version: str) -> float:
    if normaliser > PROGRESS_MIN:
        if version == "v2":
            return float(np.clip(raw / normaliser, 0.0, 1.0))
        return raw * product / normaliser
    if version == "v1" and product == 0.0:
        return 0.0
    return 1.0


def aggregate(m: dict[str, float], version: str, has_previous: bool = True) -> float:
    """PDMS (v1) or EPDMS (v2) of one proposal from its sub-metrics (SCORER.md section 3)."""
    weights = dict(WEIGHTS_V1 if version == "v1" else WEIGHTS_V2)
    if version == "v2" and not has_previous:
        weights.pop("ec")
    weighted = sum(w * m[k] for k, w in weights.items()) / sum(weights.values())
    return _product(m, version) * weighted


def _check_version(version: str) -> None:
    if version not in ("v1", "v2"):
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")


def _prepare(scene):
    arrays = scene_arrays(scene)
    geo = build_geometry(arrays)
    if geo.route is None:
        raise ValueError("scene key 'world.route.centerline' has fewer than 2 valid points: no route to score progress on")
    return arrays, geo


def _score_pair(arrays, geo, plan, pdm_plan, version, previous=None, history: bool = True):
    ego = arrays["world"]["ego"]
    states = track(initial_state(ego, keys.CURRENT_INDEX), plan)
    prev_states = None
    if previous is not None:
        prev_states = track(initial_state(ego, keys.CURRENT_INDEX - keys.PLAN_STRIDE), previous)
    m, raw = _proposal_metrics(geo, arrays, states, version, prev_states, history=history)
    pdm_states = track(initial_state(ego, keys.CURRENT_INDEX), pdm_plan)
    m_pdm, raw_pdm = _proposal_metrics(geo, arrays, pdm_states, version, normaliser_only=True)
    product = _product(m, version)
    normaliser = max(raw * product, raw_pdm * _product(m_pdm, version))
    m["ep"] = _ego_progress(raw, product, normaliser, version)
    return m, states


def _ordered(m: dict[str, float], version: str, has_previous: bool) -> dict[str, float]:
    names = keys.METRICS_V1 if version == "v1" else keys.METRICS_V2
    out = {k: float(m[k]) for k in names}
    out["pdms" if version == "v1" else "epdms"] = float(aggregate(m, version, has_previous))
    return out


def score_reference(
    scene, trajectory, pdm_closed, version: str = "v1", previous_trajectory=None, return_states: bool = False
) -> dict:
    """Score one proposal against PDM-Closed in a two-proposal run.

    Args:
        scene: one scene TensorDict (batch size []), keys of ``idol_rl.data.keys``.
        trajectory: [8, 3] rear-axle poses at t = 0.5 .. 4.0 s, current rear-axle frame.
        pdm_closed: [41, 3] the PDM-Closed trajectory's poses at t = 0 .. 4.0 s (NAVSIM's:
            tracked as they are) or [8, 3] poses of it (interpolated like a plan); its raw
            progress x its multiplicative product enters the EP normaliser.
        version: "v1" (PDMS) or "v2" (EPDMS).
        previous_trajectory: v2 only, [8, 3] poses of the plan made at t = -0.5 s for its
            times t = 0.0 .. 3.5 s, in the current rear-axle frame; simulated from the logged
            ego at t = -0.5 s for EC. Without it EC = 1 and its weight drops out.
        return_states: also return the 41 simulated states under "states" ([41, 11]).

    Returns:
        nc, dac, ep, ttc, comfort, pdms (v1) or nc, dac, ddc, tlc, ep, ttc, lk, hc, ec, epdms
        (v2), as floats.
    """
    _check_version(version)
    plan = _plan_array(trajectory, "trajectory")
    pdm_plan = _plan_array(pdm_closed, "pdm_closed", states=True)
    previous = None if previous_trajectory is None else _plan_array(previous_trajectory, "previous_trajectory")
    if version == "v1" and previous is not None:
        raise ValueError("previous_trajectory is only used by v2 (extended comfort)")
    arrays, geo = _prepare(scene)
    m, states = _score_pair(arrays, geo, plan, pdm_plan, version, previous)
    out: dict = _ordered(m, version, previous is not None)
    if return_states:
        out["states"] = states
    return out


def score_reference_human_filtered(scene, trajectory, pdm_closed, previous_trajectory=None, synthetic: bool = False) -> dict:
    """v2 EPDMS with NAVSIM's human filter.

    The scene's expert trajectory is scored alone and without the logged past (its HC is 1);
    every sub-metric among NC, DAC, DDC, TLC, EP, TTC, LK, HC that is exactly 0 for the human
    is set to 1 for the agent, then the product and weighted sum are recomputed. A
    ``synthetic`` (two-stage stage-2) scene is not filtered.
    """
    plan = _plan_array(trajectory, "trajectory")
    pdm_plan = _plan_array(pdm_closed, "pdm_closed", states=True)
    human_plan = _plan_array(scene.get(("expert", "trajectory")), "expert.trajectory")
    previous = None if previous_trajectory is None else _plan_array(previous_trajectory, "previous_trajectory")
    arrays, geo = _prepare(scene)
    m, _ = _score_pair(arrays, geo, plan, pdm_plan, "v2", previous)
    if not synthetic:
        # Alone: EP normalised by the human's own progress (PDM-Closed is not in its run).
        human, _ = _score_pair(arrays, geo, human_plan, human_plan, "v2", history=False)
        for name in HUMAN_FILTERED:
            if human[name] == 0.0:
                m[name] = 1.0
    return _ordered(m, "v2", previous is not None)
