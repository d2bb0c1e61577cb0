"""Per-proposal sub-metrics of simulated ego states (SCORER.md sections 1 and 2).

:func:`measure` takes the simulated states of P proposals per scene and returns every raw
sub-metric (before EP normalisation and aggregation) as [B, P] tensors. Each proposal is
measured on its own (its own NC and TTC ignore lists of not-at-fault objects, kept apart as
in NAVSIM), so metrics of a candidate never depend on the other candidates of the batch
(SCORER.md section 2b).

Each metric has its own function, named after NAVSIM's ``PDMScorer._calculate_*``:
:func:`no_at_fault_collisions`, :func:`drivable_area_compliance`,
:func:`driving_direction_compliance`, :func:`traffic_light_compliance`,
:func:`ego_progress_raw`, :func:`time_to_collision`, :func:`lane_keeping`,
:func:`history_comfort` and :func:`extended_comfort` (v1 comfort:
:func:`idol_rl.sim.comfort.comfort_v1`). They share the per-step ego geometry
(:class:`EgoGeometry`, :func:`ego_geometry`) and, for NC and TTC, the ego / object pairs that
may touch (:class:`ObjectPairs`, :func:`object_pairs`), each computed once.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import (
    AGENT_CLASSES,
    CURRENT_INDEX,
    DT,
    EGO_LENGTH,
    EGO_WIDTH,
    NUM_LOG,
    PLAN_STRIDE,
)
from idol_rl.sim import comfort
from idol_rl.sim.geometry import (
    angle_to,
    box_corners,
    box_intersects_polygon,
    boxes_intersect_u,
    segment_intersects_box,
)
from idol_rl.sim.map_index import MERGE_BLOCK, MERGE_TOLERANCE, MapIndex, simplify_polylines
from idol_rl.sim.savgol import phase_unwrap
from idol_rl.sim.tracker import StateIndex, box_centre, wrap_angle

EGO_STOPPED_SPEED = 5e-2  # NC: ego at or below this speed is never at fault (NAVSIM get_collision_type)
TRACK_STOPPED_SPEED = 5e-2  # NC: an agent at or below this speed is static (nuPlan v1.2 is_track_stopped)
TTC_STOPPED_SPEED = 5e-3  # TTC: ego below this speed is skipped (NAVSIM PDMScorerConfig.stopped_speed_threshold)
BEHIND_ANGLE = math.radians(150.0)  # nuPlan v1.2 is_agent_behind's default
AHEAD_ANGLE = math.radians(30.0)  # TTC: nuPlan v1.2 is_agent_ahead's default cone (NAVSIM passes none)
TTC_OFFSETS = (0, 3, 6, 9)  # 0, 0.3, 0.6, 0.9 s
DDC_HORIZON = 10  # window [t - 10, t] of 0.1 s steps
DDC_COMPLIANCE = 2.0
DDC_VIOLATION = 6.0
LK_COUNTER = 20
PROGRESS_THRESHOLD = 5.0
# HC's past as NAVSIM builds it (times in us, as NAVSIM computes them). The human's past is
# InterpolatedTrajectory(scenario.get_ego_past_trajectory(0, 1.5)) (metric_cache_processor.py):
# sample_past_indices at 0.5 s intervals gives iterations -3 .. 0, i.e. the 2 Hz log frames at
# t = -1.5, -1.0, -0.5 and 0 s, the current frame included (navsim_scenario.py /
# navsim_scenario_utils.py). _calculate_history_comfort (pdm_scorer.py) samples it at
# np.arange(start, end, 0.1 s)[:-1]: 14 samples, t = -1.5 .. -0.2 s (-0.1 s is dropped).
HC_PAST_FRAMES_US = (-1_500_000, -1_000_000, -500_000, 0)
HC_PAST_TIMES_US = tuple(int(t) for t in np.arange(HC_PAST_FRAMES_US[0], HC_PAST_FRAMES_US[-1], 100_000)[:-1])
NUM_HISTORY_COMFORT = len(HC_PAST_TIMES_US)  # 14 past samples prepended for HC


def ego_boxes(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre [..., 2], heading [...] and corners [..., 4, 2] of the ego box of states."""
    centre = box_centre(states)
    heading = states[..., StateIndex.HEADING]
    return centre, heading, box_corners(centre, heading, EGO_LENGTH, EGO_WIDTH)


def query_region(states: torch.Tensor, margin: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-scene box (lo [B, 2], hi [B, 2]) holding every map query :func:`measure` makes
    for states [B, P, T, 11]: corners, centre and rear axle all lie within the ego box's
    circumscribed circle around its centre."""
    centre = box_centre(states[..., :3].float()).flatten(1, 2)  # [B, P x T, 2] (x, y, heading converted, not all 11 fields)
    reach = math.hypot(EGO_LENGTH / 2, EGO_WIDTH / 2) + margin
    lo, hi = torch.aminmax(centre, dim=1)  # one pass
    return lo - reach, hi + reach


def route_polyline(scenes: TensorDictBase, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """The scenes' route centreline [B, R', 2] and valid prefix [B, R'] with straight runs
    merged (:func:`idol_rl.sim.map_index.simplify_polylines`, within 10 um): arc lengths
    along it equal those along the exported route to that tolerance, at a fraction of the
    projection cost."""
    route = scenes["world", "route", "centerline"].to(dtype)
    return simplify_polylines(route, scenes["world", "route", "valid"], MERGE_BLOCK, MERGE_TOLERANCE)


def route_arclength(points: torch.Tensor, route: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Arc length (m) of each point's nearest point on the route polyline.

    points [B, Q, 2]; route [B, R, 2] with valid prefix [B, R] -> [B, Q].
    """
    a, b = route[:, :-1], route[:, 1:]  # [B, R-1, 2]
    seg_ok = valid[:, 1:] & valid[:, :-1]
    d = b - a
    seg_len = torch.linalg.vector_norm(d, dim=-1)
    start = torch.cat([torch.zeros_like(seg_len[:, :1]), torch.cumsum(torch.where(seg_ok, seg_len, 0.0), 1)[:, :-1]], 1)
    # x and y apart: [B, Q, R-1] tensors only
    rx = points[:, :, None, 0] - a[:, None, :, 0]
    ry = points[:, :, None, 1] - a[:, None, :, 1]
    dx, dy = d[:, None, :, 0], d[:, None, :, 1]
    t = ((rx * dx + ry * dy) / (seg_len**2).clamp_min(1e-18)[:, None]).clamp(0, 1)
    ex, ey = rx - t * dx, ry - t * dy
    dist2 = torch.where(seg_ok[:, None], ex * ex + ey * ey, torch.full_like(ex, float("inf")))
    idx = dist2.argmin(-1)  # first minimum, as a left-to-right scan
    arc = torch.gather(start, 1, idx) + torch.gather(t, 2, idx[..., None])[..., 0] * torch.gather(seg_len, 1, idx)
    return arc


def measure(
    version: str,
    scenes: TensorDictBase,
    index: MapIndex,
    states: torch.Tensor,
    *,
    previous_states: torch.Tensor | None = None,
    objects: TensorDictBase | None = None,
) -> dict[str, torch.Tensor]:
    """Raw sub-metrics of simulated proposals.

    Args:
        version: "v1" or "v2".
        scenes: TensorDict [B] (scene contract).
        index: :class:`MapIndex` of the same scenes, covering :func:`query_region` of states.
        states: [B, P, 41, 11] simulated states (current rear-axle frame).
        previous_states: v2 only, [B, P, 41, 11] states of the plan made 0.5 s earlier
            (t = -0.5 .. 3.5 s); EC is computed when given.
        objects: optional per-proposal objects, a TensorDict [B, P] as
            :func:`idol_rl.sim.traffic.reactive_traffic` returns it (``pose`` [M, H, 3],
            ``velocity`` [M, H, 2], ``valid`` [M, H], ``size`` [M, 3], ``class`` [M],
            ``is_agent`` [M]; index h is log index ``CURRENT_INDEX + h``): NC and TTC test
            each proposal against its own objects instead of the scene's logged
            ``world.objects`` (see :func:`object_pairs`).

    Returns:
        dict of [B, P] float tensors: nc, dac, ttc, progress (raw, m), and comfort (v1) or
        ddc, tlc, lk, hc and, with ``previous_states``, ec (v2).
    """
    dtype = states.dtype
    geo = ego_geometry(version, index, states)
    pairs = object_pairs(version, scenes, index, geo, objects=objects)
    out = {
        "nc": no_at_fault_collisions(geo, pairs).to(dtype),
        "ttc": time_to_collision(geo, pairs).to(dtype),
        "dac": drivable_area_compliance(geo).to(dtype),
        "progress": ego_progress_raw(scenes, states),
    }
    if version == "v1":
        out["comfort"] = comfort.comfort_v1(states).to(dtype)
        return out
    out["ddc"] = driving_direction_compliance(geo)
    out["tlc"] = traffic_light_compliance(scenes, geo).to(dtype)
    out["lk"] = lane_keeping(geo).to(dtype)
    out["hc"] = history_comfort(scenes, states).to(dtype)
    if previous_states is not None:
        out["ec"] = extended_comfort(states, previous_states).to(dtype)
    return out


# ---------------- shared per-step geometry (section 1) --------------------------------------
@dataclass
class EgoGeometry:
    """The ego boxes of P simulated proposals per scene at every step, with the ego-area
    flags every proposal needs. Float32 (cm-level decisions need no more; progress and comfort
    read the states in their own dtype). Shapes [B, P, T, ...]."""

    centre: torch.Tensor  # [B, P, T, 2] box centre
    heading: torch.Tensor  # [B, P, T]
    corners: torch.Tensor  # [B, P, T, 4, 2], the front bumper from corner 0 to corner 3
    ego_u: torch.Tensor  # [B, P, T, 2] heading unit vector
    rear: torch.Tensor  # [B, P, T, 2] rear axle
    speed: torch.Tensor  # [B, P, T] m/s
    non_drivable: torch.Tensor  # [B, P, T] fewer than 4 corners in the drivable area
    # v2 only (DDC, LK): the centre's relations to the route, else None
    on_route: torch.Tensor | None = None  # [B, P, T] centre in an on-route lane
    near_route: torch.Tensor | None = None  # [B, P, T] centre within LK's distance of the route
    centre_in_intersection: torch.Tensor | None = None  # [B, P, T]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(B, P, T)."""
        return tuple(self.heading.shape)

    def step_index(self, ib: torch.Tensor, ip: torch.Tensor, it: torch.Tensor) -> torch.Tensor:
        """Flat indices into [B x P x T] of ego steps (scene, proposal, step)."""
        _, p, t = self.shape
        return (ib * p + ip) * t + it


def ego_geometry(version: str, index: MapIndex, states: torch.Tensor) -> EgoGeometry:
    """:class:`EgoGeometry` of states [B, P, T, 11] (v2: with the centre's route relations)."""
    b, p, t_len, _ = states.shape
    states = states[..., : StateIndex.VELOCITY_Y + 1].float()  # the fields read here: pose and velocity
    centre, heading, corners = ego_boxes(states)  # [B, P, T, 2], [B, P, T], [B, P, T, 4, 2]
    # DAC needs every corner's drivability; the lane and intersection flags matter only at
    # the steps where NC or TTC meets an object, so they are looked up there (area_flags).
    qc = index.query(corners.reshape(b, -1, 2), None)  # points grouped by scene
    geo = EgoGeometry(
        centre=centre,
        heading=heading,
        corners=corners,
        ego_u=torch.stack([torch.cos(heading), torch.sin(heading)], -1),
        rear=states[..., :2],
        speed=torch.hypot(states[..., StateIndex.VELOCITY_X], states[..., StateIndex.VELOCITY_Y]),
        non_drivable=qc.drivable.reshape(b, p, t_len, 4).sum(-1) < 4,
    )
    if version == "v2":  # DDC and LK need the centre's route relations (not its drivability)
        qp = index.query(centre.reshape(b, -1, 2), None, route=True, corridors=False)
        geo.on_route = qp.on_route.reshape(b, p, t_len)
        geo.near_route = qp.near_route.reshape(b, p, t_len)
        geo.centre_in_intersection = qp.intersection.reshape(b, p, t_len)
    return geo


def area_flags(index: MapIndex, geo: EgoGeometry, steps: torch.Tensor, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """multiple_lanes and rear axle in an intersection at flat ego steps ``steps`` [N] (of
    scenes ``scene`` [N])."""
    c = geo.corners.reshape(-1, 4, 2).index_select(0, steps)  # [N, 4, 2]
    q_lane = index.query(c.reshape(-1, 2), scene.repeat_interleave(4), lanes=True, corridors=False)  # lane membership only
    per_lane = q_lane.lane.reshape(steps.numel(), 4, -1)[..., :-1].sum(-2)  # corners inside each lane [N, L]
    multiple = ((per_lane > 0).sum(-1) > 1) & ~(per_lane == 4).any(-1)
    rear_in = index.query(geo.rear.reshape(-1, 2).index_select(0, steps), scene, corridors=False).intersection
    return multiple, rear_in


def _take(x: torch.Tensor, i: torch.Tensor, lead: int = 3) -> torch.Tensor:
    """Rows ``i`` of ``x`` with its ``lead`` leading dimensions flattened (index_select is
    several times faster than multi-index gathers on these lists)."""
    return x.reshape(-1, *x.shape[lead:]).index_select(0, i)


# ---------------- objects: the pairs NC and TTC test -----------------------------------------
@dataclass
class ObjectPairs:
    """The scenes' objects over the horizon (log steps from t = 0) and the ego / object pairs
    whose boxes may touch, found once for NC and TTC (circumscribed-circle screening).

    Pairs are index lists (scene, proposal, step, object) of equal length, in no particular
    order. Objects belong to an owner: the scene (the logged objects, shared by its
    proposals; O = B) or, with per-proposal objects (reactive traffic), the (scene, proposal)
    (O = B x P). An object is addressed by its flat index into [O x M]
    (:meth:`object_index`), a sample of it by a flat index into [O x M x H] (:meth:`sample`)."""

    per_proposal: int  # 0: one object set per scene; P: one per (scene, proposal)
    num_objects: int  # M
    horizon: int  # H log steps from t = 0
    ttc_steps: int  # TTC's steps t = 0 .. ttc_steps - 1
    pose: torch.Tensor  # [O x M x H, 3] box centre and heading
    u: torch.Tensor  # [O x M x H, 2] heading unit vector
    length: torch.Tensor  # [O x M]
    width: torch.Tensor  # [O x M]
    is_static: torch.Tensor  # [O x M] not an agent, or stopped at its first appearance
    penalty: torch.Tensor  # [O x M] NC at fault: 0 (vehicle, pedestrian, bicycle) or 0.5
    nc: tuple[torch.Tensor, ...]  # (ib, ip, it, im): ego box at t near the object at t
    # per TTC offset k: (k, the shifted ego centres [B, P, ttc_steps, 2], (ib, ip, it, im)
    # near the object at t + k)
    ttc: list[tuple[int, torch.Tensor, tuple[torch.Tensor, ...]]]
    multiple_lanes: torch.Tensor  # [B x P x T] at the steps some pair needs, else False
    fault_area: torch.Tensor  # [B x P x T] multiple_lanes | non_drivable | rear axle in an intersection

    def object_index(self, ib: torch.Tensor, ip: torch.Tensor, im: torch.Tensor) -> torch.Tensor:
        """Flat indices into [O x M] of object ``im`` as proposal ``ip`` of scene ``ib`` sees it."""
        owner = ib * self.per_proposal + ip if self.per_proposal else ib
        return owner * self.num_objects + im

    def sample(self, om: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """Flat indices into [O x M x H] of objects ``om`` (:meth:`object_index`) at step
        ``step`` of the horizon."""
        return om * self.horizon + step


def ttc_steps(version: str, t_len: int) -> int:
    """TTC's steps: every step (v1), the steps whose furthest offset stays in the horizon (v2)."""
    return t_len if version == "v1" else t_len - TTC_OFFSETS[-1]


def _proposal_objects(objects: TensorDictBase, b: int, p: int, horizon: int) -> TensorDictBase:
    """Per-proposal objects [B, P] (:func:`measure`) with their leading dimensions flattened
    to [B x P]; refuses other shapes and horizons shorter than ``horizon``, naming them."""
    if not isinstance(objects, TensorDictBase) or tuple(objects.batch_size) != (b, p):
        got = list(objects.batch_size) if isinstance(objects, TensorDictBase) else type(objects).__name__
        raise ValueError(f"objects: expected a TensorDict of batch size [B, P] = [{b}, {p}], got {got}")
    missing = [k for k in ("pose", "velocity", "valid", "size", "class", "is_agent") if k not in objects.keys()]
    if missing:
        raise KeyError(f"objects: missing {missing}")
    h = objects["pose"].shape[3]
    if h < horizon:
        raise ValueError(f"objects: NC and TTC need {horizon} steps (t = 0 .. {(horizon - 1) * DT:.1f} s), got {h}")
    return objects.select("pose", "velocity", "valid", "size", "class", "is_agent").reshape(b * p)


def object_pairs(
    version: str, scenes: TensorDictBase, index: MapIndex, geo: EgoGeometry, *, objects: TensorDictBase | None = None
) -> ObjectPairs | None:
    """:class:`ObjectPairs` of the scenes' objects against ``geo``; None without objects.

    ``objects`` (optional, [B, P], see :func:`measure`) replaces the scenes' logged objects
    with one object set per proposal (reactive traffic): each proposal is tested against its
    own. "Stopped" and the first appearance are then read per proposal too (step 0 is the log
    in reactive traffic, so they equal the log's for every object present at t = 0)."""
    b, p, t_len = geo.shape
    n_ttc = ttc_steps(version, t_len)
    horizon = max(t_len, n_ttc + TTC_OFFSETS[-1])  # steps from t = 0 that NC and TTC read
    if objects is None:
        last_log = CURRENT_INDEX + horizon - 1
        if last_log >= NUM_LOG:
            raise ValueError(f"the object log ends at index {NUM_LOG - 1}; TTC needs index {last_log}")
        obj = scenes["world", "objects"]
        sl = slice(CURRENT_INDEX, last_log + 1)
        per_proposal = 0
    else:
        obj = _proposal_objects(objects, b, p, horizon)  # [B x P]
        sl = slice(0, horizon)
        per_proposal = p
    m = obj["pose"].shape[1]
    if not m:
        return None
    gdtype, device = geo.centre.dtype, geo.centre.device
    o_pose = obj["pose"].to(gdtype)[:, :, sl]  # [O, M, H, 3]
    o_valid = obj["valid"][:, :, sl]  # [O, M, H]
    o_size = obj["size"].to(gdtype)  # [O, M, 3]
    o_vel = obj["velocity"].to(gdtype)[:, :, sl]
    n_own = o_pose.shape[0]  # O owners: B scenes, or B x P proposals
    q = p if per_proposal else 1  # owners per scene
    o_u = torch.stack([torch.cos(o_pose[..., 2]), torch.sin(o_pose[..., 2])], -1)  # [O, M, H, 2]
    seen = o_valid.any(-1)
    first = torch.where(seen, o_valid.float().argmax(-1), torch.zeros_like(o_valid[..., 0], dtype=torch.long))  # [O, M]
    first_speed = torch.linalg.vector_norm(torch.gather(o_vel, 2, first[..., None, None].expand(n_own, m, 1, 2))[:, :, 0], dim=-1)
    # "Stopped" is decided once, at the object's first appearance in the horizon (NAVSIM
    # keeps the first-seen tracked object per token); geometry uses the current box.
    is_static = ~obj["is_agent"] | (first_speed <= TRACK_STOPPED_SPEED)  # [O, M]
    agent_class = torch.zeros_like(obj["is_agent"])
    for c in AGENT_CLASSES:
        agent_class |= obj["class"] == int(c)
    one = torch.ones(n_own, 1, dtype=gdtype, device=device)
    penalty = torch.where(agent_class, torch.zeros_like(one), torch.full_like(one, 0.5))  # [O, M]
    o_len, o_wid = o_size[..., 0], o_size[..., 1]

    # Circumscribed-circle screening: only pairs that can touch get the exact tests.
    ego_radius = math.hypot(EGO_LENGTH / 2, EGO_WIDTH / 2)
    reach = ego_radius + torch.hypot(o_len, o_wid) / 2 + 1e-3  # [O, M]

    def candidate_pairs(ego_xy, t0, steps):
        """(b, p, t, m) index lists of ego boxes at ``ego_xy`` [B, P, steps, 2] near
        objects at log steps t0 .. t0 + steps - 1 (in no particular order)."""
        oc = o_pose[:, :, t0 : t0 + steps, :2]  # [O, M, steps, 2]
        ov = o_valid[:, :, t0 : t0 + steps]
        # First (proposal, object) pairs whose tracks' bounding boxes come within reach,
        # then their steps one by one.
        inf = torch.full_like(oc, float("inf"))
        o_lo, o_hi = torch.where(ov[..., None], oc, inf).amin(2), torch.where(ov[..., None], oc, -inf).amax(2)  # [O, M, 2]
        o_lo, o_hi = o_lo.reshape(b, q, m, 2), o_hi.reshape(b, q, m, 2)  # [B, 1 or P, M, 2]
        e_lo, e_hi = ego_xy.amin(2), ego_xy.amax(2)  # [B, P, 2]
        gap = (o_lo - e_hi[:, :, None]).clamp_min(0) + (e_lo[:, :, None] - o_hi).clamp_min(0)  # [B, P, M, 2]
        tb, tp, tm = ((gap * gap).sum(-1) <= (reach**2).reshape(b, q, m)).nonzero(as_tuple=True)
        bm = ((tb * p + tp) if per_proposal else tb) * m + tm  # ObjectPairs.object_index
        d = ego_xy.reshape(b * p, steps, 2).index_select(0, tb * p + tp) - oc.reshape(n_own * m, steps, 2).index_select(0, bm)  # [N, steps, 2]
        near = ((d * d).sum(-1) <= (reach**2).reshape(-1).index_select(0, bm)[:, None]) & ov.reshape(n_own * m, steps).index_select(0, bm)
        i, it = near.nonzero(as_tuple=True)
        return tb[i], tp[i], it, tm[i]

    nc_pairs = candidate_pairs(geo.centre, 0, t_len)
    direction = geo.ego_u[:, :, :n_ttc]  # [B, P, Tt, 2]
    ttc_pairs = []
    for k in TTC_OFFSETS:  # TTC: ego box at t moved by speed x dt along its heading vs objects at t + k
        shift = geo.centre[:, :, :n_ttc] + direction * (geo.speed[:, :, :n_ttc, None] * (k * 0.1))
        if k == 0:  # unmoved boxes against the objects of their own step: NC's pairs of TTC's steps, in the same order
            keep = (nc_pairs[2] < n_ttc).nonzero()[:, 0]  # found once for the four index lists
            pairs_k = tuple(x.index_select(0, keep) for x in nc_pairs)
        else:
            pairs_k = candidate_pairs(shift, k, n_ttc)
        ttc_pairs.append((k, shift, pairs_k))
    # The lane / intersection flags at every ego step some pair needs, looked up once.
    needed = torch.unique(torch.cat([geo.step_index(*nc_pairs[:3])] + [geo.step_index(*pairs[:3]) for _, _, pairs in ttc_pairs]))
    multiple_lanes = torch.zeros(b * p * t_len, dtype=torch.bool, device=device)
    rear_in_intersection = torch.zeros_like(multiple_lanes)
    if needed.numel():
        multiple_lanes[needed], rear_in_intersection[needed] = area_flags(index, geo, needed, needed // (p * t_len))
    return ObjectPairs(
        per_proposal=per_proposal,
        num_objects=m,
        horizon=o_pose.shape[2],
        ttc_steps=n_ttc,
        pose=o_pose.reshape(-1, 3),
        u=o_u.reshape(-1, 2),
        length=o_len.reshape(-1),
        width=o_wid.reshape(-1),
        is_static=is_static.reshape(-1),
        penalty=penalty.reshape(-1),
        nc=nc_pairs,
        ttc=ttc_pairs,
        multiple_lanes=multiple_lanes,
        fault_area=multiple_lanes | geo.non_drivable.reshape(-1) | rear_in_intersection,
    )


# ---------------- the multiplicative metrics ------------------------------------------------
def no_at_fault_collisions(geo: EgoGeometry, pairs: ObjectPairs | None) -> torch.Tensor:
    """NC [B, P] (float32): the ego box against the object boxes of the same step, steps
    0 .. T-1 (NAVSIM ``_calculate_no_at_fault_collision``). Each (proposal, object)'s first
    not-at-fault contact puts the object on the proposal's ignore list; at-fault contacts
    before it count: 0 for an agent class, 0.5 for a static class; NC is the minimum."""
    b, p, t_len = geo.shape
    if pairs is None:
        return torch.ones(b, p, dtype=geo.centre.dtype, device=geo.centre.device)
    m = pairs.num_objects
    ib, ip, it, im = pairs.nc
    es, bm = geo.step_index(ib, ip, it), pairs.object_index(ib, ip, im)
    o_i = pairs.sample(bm, it)
    o_sel = pairs.pose.index_select(0, o_i)
    o_xy, o_h = o_sel[:, :2], o_sel[:, 2]
    lw = (pairs.length.index_select(0, bm), pairs.width.index_select(0, bm))
    e_c, e_h = _take(geo.centre, es), _take(geo.heading, es)
    touch = boxes_intersect_u(e_c, _take(geo.ego_u, es), EGO_LENGTH, EGO_WIDTH, o_xy, pairs.u.index_select(0, o_i), *lw)
    ego_stopped = _take(geo.speed, es) <= EGO_STOPPED_SPEED
    behind = angle_to(_take(geo.rear, es), e_h, o_xy) > BEHIND_ANGLE
    c_front = _take(geo.corners, es)  # [N, 4, 2]
    front = segment_intersects_box(c_front[:, 0], c_front[:, 3], o_xy, o_h, *lw)
    lateral_fault = pairs.multiple_lanes.index_select(0, es) | _take(geo.non_drivable, es)
    fault = ~ego_stopped & (pairs.is_static.index_select(0, bm) | (~behind & (front | lateral_fault)))
    # Per (proposal, object): the first not-at-fault contact; at-fault contacts before it
    # count (sparse over the contact pairs, not a dense [B, P, T, M] grid).
    pair_bpm = (ib * p + ip) * m + im
    first_nf = torch.full((b * p * m,), t_len, dtype=torch.long, device=ib.device)
    nf = touch & ~fault
    first_nf.scatter_reduce_(0, pair_bpm[nf], it[nf], reduce="amin")
    counted = touch & fault & (it < first_nf[pair_bpm])
    nc = torch.ones(b * p, dtype=geo.centre.dtype, device=ib.device)
    nc.scatter_reduce_(0, (ib * p + ip)[counted], pairs.penalty[bm[counted]], reduce="amin")
    return nc.reshape(b, p)


def drivable_area_compliance(geo: EgoGeometry) -> torch.Tensor:
    """DAC [B, P] (bool): every corner in the drivable area at every step."""
    return ~geo.non_drivable.any(-1)


def driving_direction_compliance(geo: EgoGeometry) -> torch.Tensor:
    """DDC [B, P] (float32, v2): the largest centre progress against the route's direction
    over any window of 1 s: < 2 m -> 1, < 6 m -> 0.5, else 0. Steps inside an intersection
    count no progress."""
    step = torch.linalg.vector_norm(torch.diff(geo.centre, dim=2), dim=-1)  # [B, P, T-1]
    step = torch.cat([torch.zeros_like(step[..., :1]), step], -1)
    step = torch.where(~geo.on_route & ~geo.centre_in_intersection, step, torch.zeros_like(step))
    csum = torch.cumsum(step, -1)
    lagged = torch.cat([torch.zeros_like(csum[..., : DDC_HORIZON + 1]), csum[..., : -(DDC_HORIZON + 1)]], -1)
    window = (csum - lagged).amax(-1)
    return torch.where(
        window < DDC_COMPLIANCE, torch.ones_like(window), torch.where(window < DDC_VIOLATION, torch.full_like(window, 0.5), torch.zeros_like(window))
    )


def traffic_light_compliance(scenes: TensorDictBase, geo: EgoGeometry) -> torch.Tensor:
    """TLC [B, P] (float32, v2): 0 if the ego box touches a red light's polygon at any step (the 2 Hz
    light states held for 5 steps)."""
    b, p, t_len = geo.shape
    centre, heading, ego_u = geo.centre, geo.heading, geo.ego_u
    device, gdtype = centre.device, centre.dtype
    lights = scenes["world", "lights"]
    tlc = torch.ones(b, p, dtype=gdtype, device=device)
    if not lights["polygon"].shape[1]:
        return tlc
    active = lights["valid"] & lights["on_route"] & (lights["vertex_valid"].long().sum(-1) >= 3)  # [B, C]
    red = lights["red"][:, :, torch.arange(t_len, device=device) // 5] & active[..., None]  # [B, C, T]
    if not bool(red.any()):
        return tlc
    # The padding past the last valid vertex of any polygon takes no part in any test.
    used = lights["vertex_valid"].flatten(0, 1).any(0).nonzero()  # vertex slots valid somewhere
    v_max = int(used[-1, 0]) + 1 if used.numel() else 1
    verts = lights["polygon"][:, :, :v_max].to(gdtype)  # [B, C, V', 2]
    vval = lights["vertex_valid"][:, :, :v_max]
    big = torch.finfo(gdtype).max
    lo = torch.where(vval[..., None], verts, torch.full_like(verts, big)).amin(2)  # [B, C, 2]
    hi = torch.where(vval[..., None], verts, torch.full_like(verts, -big)).amax(2)
    # Screen (proposal, step, light) triples by the ego's circumscribed circle against the
    # light polygon's bounding box, then test the few candidates exactly. The screen runs in
    # two stages: (proposal, light) pairs whose centre track's bounding box comes within reach
    # of a light that is red at some step, then those pairs' steps. The first stage is a
    # superset of the second (the track's box holds every centre, and rounding is monotone),
    # so the triples are those of one dense [B, P, T, C] test, at a fraction of its cost.
    reach2 = math.hypot(EGO_LENGTH / 2, EGO_WIDTH / 2) ** 2 + 1e-6
    track_lo, track_hi = centre.amin(2), centre.amax(2)  # [B, P, 2]
    gap = (lo[:, None] - track_hi[:, :, None]).clamp_min(0) + (track_lo[:, :, None] - hi[:, None]).clamp_min(0)  # [B, P, C, 2]
    pb, pp, pc = (((gap**2).sum(-1) <= reach2) & red.any(-1)[:, None]).nonzero(as_tuple=True)
    c_track = centre[pb, pp]  # [N, T, 2]
    zero = torch.zeros_like(lo[pb, pc][:, None])
    gap = torch.maximum(lo[pb, pc][:, None] - c_track, zero) + torch.maximum(c_track - hi[pb, pc][:, None], zero)  # [N, T, 2]
    near = ((gap**2).sum(-1) <= reach2) & red[pb, pc]  # [N, T]
    i, it = near.nonzero(as_tuple=True)
    ib, ip, ic = pb[i], pp[i], pc[i]
    # The ego box against the polygon's bounding box (separating axes), then exactly.
    box_c, box_size = (lo + hi) / 2, hi - lo  # [B, C, 2]
    axis_x = torch.zeros_like(box_c[ib, ic])
    axis_x[:, 0] = 1.0
    maybe = boxes_intersect_u(
        centre[ib, ip, it], ego_u[ib, ip, it], EGO_LENGTH, EGO_WIDTH, box_c[ib, ic], axis_x, box_size[ib, ic, 0], box_size[ib, ic, 1]
    )
    ib, ip, it, ic = ib[maybe], ip[maybe], it[maybe], ic[maybe]
    touch = box_intersects_polygon(centre[ib, ip, it], heading[ib, ip, it], EGO_LENGTH, EGO_WIDTH, verts[ib, ic], vval[ib, ic])
    bad = torch.zeros(b, p, dtype=torch.bool, device=device)
    bad[ib[touch], ip[touch]] = True
    return torch.where(bad, torch.zeros_like(tlc), tlc)


# ---------------- the weighted metrics ------------------------------------------------------
def ego_progress_raw(scenes: TensorDictBase, states: torch.Tensor) -> torch.Tensor:
    """Raw progress [B, P] (m, the states' dtype): arc length along the route of the final
    box centre minus that of the initial one, clipped at 0 (NAVSIM ``_calculate_progress``
    before normalisation; :func:`idol_rl.sim.aggregate.ego_progress` normalises it)."""
    # The route with its straight runs merged (10 um, as the map index): the projection
    # then scans tens of segments instead of hundreds.
    route, rvalid = route_polyline(scenes, states.dtype)
    centre = ego_boxes(states[:, :, [0, -1]])[0]  # progress in full precision [B, P, 2, 2]
    # Every proposal of a scene starts from the same logged state: project its start once.
    start = route_arclength(centre[:, :1, 0], route, rvalid)  # [B, 1]
    end = route_arclength(centre[:, :, 1], route, rvalid)  # [B, P]
    return (end - start).clamp_min(0.0)


def time_to_collision(geo: EgoGeometry, pairs: ObjectPairs | None) -> torch.Tensor:
    """TTC [B, P] (float32, NAVSIM ``_calculate_ttc``): for each step t, the ego box moved by
    speed x dt along its heading (dt = 0, 0.3, 0.6, 0.9 s) against the objects at t + dt.

    TTC keeps its own ignore list, empty at the start of each proposal (steps outer, offsets
    inner): an object found not at fault at (t, k) is skipped at every later (step, offset) in
    that order; an at-fault contact before it counts. NC's list does not reach TTC."""
    b, p, _ = geo.shape
    ttc = torch.ones(b, p, dtype=geo.centre.dtype, device=geo.centre.device)
    if pairs is None:
        return ttc
    m, n_ttc, n_off = pairs.num_objects, pairs.ttc_steps, len(TTC_OFFSETS)
    t_pair, t_order, t_fault = [], [], []
    for j, (k, shift, (ib, ip, it, im)) in enumerate(pairs.ttc):
        es, bm = geo.step_index(ib, ip, it), pairs.object_index(ib, ip, im)
        o_i = pairs.sample(bm, it + k)
        o_xy = pairs.pose.index_select(0, o_i)[:, :2]
        inter = boxes_intersect_u(
            _take(shift, (ib * p + ip) * n_ttc + it), _take(geo.ego_u, es), EGO_LENGTH, EGO_WIDTH, o_xy,
            pairs.u.index_select(0, o_i), pairs.length.index_select(0, bm), pairs.width.index_select(0, bm),
        )
        ang = angle_to(_take(geo.rear, es), _take(geo.heading, es), o_xy)
        fault = (ang < AHEAD_ANGLE) | (pairs.fault_area.index_select(0, es) & (ang <= BEHIND_ANGLE))
        checked = inter & (_take(geo.speed, es) >= TTC_STOPPED_SPEED)  # a slow ego: skipped, not listed
        t_pair.append(((ib * p + ip) * m + im)[checked])
        t_order.append((it * n_off + j)[checked])
        t_fault.append(fault[checked])
    t_pair, t_order, t_fault = torch.cat(t_pair), torch.cat(t_order), torch.cat(t_fault)
    first_nf = torch.full((b * p * m,), n_ttc * n_off, dtype=torch.long, device=ttc.device)
    first_nf.scatter_reduce_(0, t_pair[~t_fault], t_order[~t_fault], reduce="amin")
    ok = t_fault & (t_order < first_nf.index_select(0, t_pair))
    hit = torch.zeros(b * p, dtype=torch.bool, device=ttc.device)
    hit[t_pair[ok] // m] = True
    return torch.where(hit.reshape(b, p), torch.zeros_like(ttc), ttc)


def lane_keeping(geo: EgoGeometry) -> torch.Tensor:
    """LK [B, P] (bool, v2): fails once the centre has been further than 0.5 m from the route
    centreline for 20 steps in a row; steps inside an intersection neither count nor reset."""
    b, p, t_len = geo.shape
    counter = torch.zeros(b, p, dtype=torch.long, device=geo.centre.device)
    failed = torch.zeros(b, p, dtype=torch.bool, device=geo.centre.device)
    for t in range(t_len):
        skip = geo.centre_in_intersection[..., t]
        far = ~geo.near_route[..., t]
        counter = torch.where(skip, counter, torch.where(far, counter + 1, torch.zeros_like(counter)))
        failed |= counter >= LK_COUNTER
    return ~failed


def history_comfort(scenes: TensorDictBase, states: torch.Tensor) -> torch.Tensor:
    """HC [B, P] (bool, v2): comfort of the human's past (:func:`past_states`) followed by the
    simulated states [B, P, 41, 11] (:func:`idol_rl.sim.comfort.history_comfort`)."""
    past = past_states(scenes, states.dtype)[:, None]  # [B, 1, 14, 11] (NAVSIM's interpolated 2 Hz past)
    return comfort.history_comfort(states, past)


def extended_comfort(states: torch.Tensor, previous_states: torch.Tensor) -> torch.Tensor:
    """EC [B, P] (bool, v2): this plan's states against those of the plan made 0.5 s earlier,
    over their overlap (t = 0 .. 3.5 s: states[:-5] vs previous[5:])."""
    shift = PLAN_STRIDE  # 0.5 s between the plans
    return comfort.extended_comfort(states[:, :, :-shift], previous_states[:, :, shift:])


def past_states(scenes: TensorDictBase, dtype=torch.float64) -> torch.Tensor:
    """The human's past ego states as NAVSIM's HC reads them: [B, 14, 11] at t = -1.5 .. -0.2 s.

    The logged 2 Hz frames at t = -1.5, -1.0, -0.5 and 0 s (log indices 0, 5, 10, 15), linearly
    interpolated in time as nuPlan's ``InterpolatedTrajectory`` does (``EgoState.to_split_state``:
    x, y, body velocity, body acceleration and steering angle linearly; the heading unwrapped,
    linearly, then wrapped to [-pi, pi)); the 10 Hz log between the frames is not read. Steering
    angle, steering rate, yaw rate and yaw acceleration are 0: NAVSIM builds every logged ego
    state so (navsim_scenario_utils.py ``ego_status_to_ego_state``: tire_steering_angle=0.0,
    angular velocity and acceleration left at 0) and the interpolated states keep them.
    """
    ego = scenes["world", "ego"]
    frames = [CURRENT_INDEX + round(t * 1e-6 / DT) for t in HC_PAST_FRAMES_US]
    if frames[0] < 0:
        raise ValueError(f"HC's past needs the log from t = {HC_PAST_FRAMES_US[0] * 1e-6} s (log index {frames[0]})")
    pose = ego["pose"].to(dtype)[:, frames]  # [B, 4, 3]
    linear = torch.cat([pose[..., :2], ego["velocity"].to(dtype)[:, frames], ego["acceleration"].to(dtype)[:, frames]], -1)  # [B, 4, 6]
    weights = _past_interpolation(str(pose.device), dtype)  # [14, 4]
    b = pose.shape[0]
    s = torch.zeros(b, NUM_HISTORY_COMFORT, len(StateIndex), dtype=dtype, device=pose.device)
    lin = weights @ linear  # [B, 14, 6]
    s[..., 0:2] = lin[..., 0:2]
    s[..., 2] = wrap_angle(weights @ phase_unwrap(pose[..., 2])[..., None])[..., 0]
    s[..., 3:7] = lin[..., 2:6]
    return s


@functools.lru_cache(maxsize=8)
def _past_interpolation(device: str, dtype: torch.dtype) -> torch.Tensor:
    """[14, 4] weights of the 2 Hz frames at each HC past sample (linear in time, as scipy's
    interp1d that InterpolatedTrajectory uses)."""
    frames = np.asarray(HC_PAST_FRAMES_US, dtype=np.float64)
    w = np.zeros((NUM_HISTORY_COMFORT, len(frames)))
    for i, t in enumerate(HC_PAST_TIMES_US):
        j = min(int(np.searchsorted(frames, t, side="right")) - 1, len(frames) - 2)
        a = (t - frames[j]) / (frames[j + 1] - frames[j])
        w[i, j], w[i, j + 1] = 1.0 - a, a
    return torch.as_tensor(w, dtype=dtype, device=device)
