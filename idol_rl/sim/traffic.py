"""Reactive IDM traffic as NAVSIM v2 simulates it, batched over scenes and proposals.

NAVSIM v2 can score a plan against vehicles that react to the ego (``traffic_agents_policy:
reactive``, navsim/traffic_agents_policies/navsim_IDM_traffic_agents.py, config
common/traffic_agents_policy/navsim_IDM_traffic_agents.yaml). :func:`reactive_traffic`
rolls that policy out for P simulated ego trajectories of each of B scenes at once and
returns per-proposal object tracks over the 41 scoring steps (t = 0 .. 4.0 s) in the
layout the scorer reads ``world.objects`` in, with a proposal dimension.

What NAVSIM / nuPlan do (NAVSIM main, nuPlan devkit v1.2; file:line)
--------------------------------------------------------------------
* Who is simulated. Only ``VEHICLE`` tracks are simulated; every other type (pedestrians,
  bicycles, cones, barriers, signs, generic objects) is log-replayed and merged back
  (abstract_traffic_agents_policy.py:141-165). Step 0 is the logged current frame for every
  object (:165). Vehicles are built from the t = 0 frame only (navsim_IDM_traffic_agents.py
  :81-83): a vehicle absent at t = 0 is absent from the whole reactive future.
* Rails (navsim_idm_agents_builder.py:66-132, nuPlan idm_agents_builder.py:26-54). A
  vehicle's route is the one lane its centre lies in (``LANE`` layer; else, inside an
  ``INTERSECTION``, a lane connector containing it), the candidate whose nearest baseline
  pose has the closest heading. It is snapped to the nearest baseline pose; a lateral
  deviation > ``idm_snap_threshold`` (3.0 m) or a snapped box that intersects the logged
  t = 0 ego box or an already accepted vehicle's snapped box (in track order, :90-98)
  leaves it out. Its IDM speed is |v| of the log (:109); its target speed the lane's speed
  limit, else 10 m/s (:119, idm_agent.py:78-80).
* Paths never grow. ``plan_route`` (appending successor lanes) and red-light stop lines run
  only when a traffic-light status is given (navsim_idm_agent_manager.py:66-71), and NAVSIM
  passes ``getattr(metric_cache, "traffic_light_status", None)``
  (navsim_IDM_traffic_agents.py:97), a field ``MetricCache`` does not have
  (metric_cache.py:29-51): agents follow their starting lane only, ignore red lights, and
  with nothing ahead treat the end of that lane as a stopped lead (below).
  ``minimum_path_length`` is therefore never used.
* One step (navsim_idm_agent_manager.py:37-136), k = 1 .. 40, with the ego state of step
  k - 1 (navsim_IDM_traffic_agents.py:121-131):
  1. the ego's box goes into the occupancy map (:56). NAVSIM rebuilds it with
     ``CarFootprint(center=rear-axle pose)`` (navsim_IDM_traffic_agents.py:29-35): the box
     is centred on the rear axle, 1.461 m behind the true box;
  2. agents whose box centre is > ``radius`` (100 m) from the ego's ``center`` (that same
     rear axle) are removed for good (nuPlan idm_agent_manager.py:144-161);
  3. agents are then updated one after the other, in track order (:64): the path to go
     (from the agent's centre to its path's end) buffered by half its width with flat caps
     (:74-82) is intersected with the occupancy map (ego box, other agents' geometries,
     open-loop detections: none, ``open_loop_detections_types: []``); if anything besides
     itself meets it, the lead is the entry nearest (shapely polygon distance) to the
     agent's own geometry (strtree_occupancy_map.py:26-34), the gap is that distance, the
     lead's rear length 0, and its velocity the ego's rear-axle speed or the other agent's
     IDM speed times cos(relative heading) (:96-114; anything else: 0). Otherwise the lead
     is the path's end: progress left to go (unclamped), speed 0, rear length half the
     agent's length (:119-123);
  4. IDM (nuPlan idm_policy.py:84-148): forward Euler over 0.1 s from progress 0,
     s_alpha = max(gap - l_rear, s0), s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b)),
     dv/dt = a (1 - (v / v0)^4 - (s* / s_alpha)^2) clipped to [-b, a]; progress += 0.1 v;
     v = max(v + 0.1 dv/dt, 0) (idm_agent.py:82-86);
  5. the agent's occupancy becomes its *projected footprint*: its box at the clamped
     progress united with its path from progress - L/2 to progress + L/2 + v T (clamped to
     the path) buffered by half its width (idm_agent.py:106-115). From the second step on an
     agent's own geometry, from which gaps are measured, is therefore that footprint: the
     gap excludes v T ahead of it (a follower settles near s0 + 2 v T, not s0 + v T). And a
     follower whose footprint reaches past its leader's centre (true gap < v T - L / 2)
     meets the leader's path to go: the leader's nearest entry is then that follower, at
     distance 0, and the leader brakes at ``decel_max`` (four cars 12 m apart at 12 m/s:
     the first slows to 7.4 m/s within 3 s, where it would speed up with the quirk off).
  The agent's pose is its path at the clamped progress, its velocity v along the path
  heading (idm_agent.py:244-271).
* Parked and off-lane vehicles (navsim_idm_agents.py:121-164, ``add_open_loop_parked_
  vehicles: true``): at every step each t = 0 vehicle that is not an active IDM agent is
  kept, frozen at its t = 0 pose and velocity, if it (a) moves at < 0.1 m/s and its centre
  is in no lane or intersection, or (b) has a lane but lies > 3.0 m from it; and its t = 0
  box meets no active agent's box at that step. Every other non-IDM vehicle disappears.
  Parked vehicles are not in the occupancy map: IDM agents do not see them, nor any
  log-replayed object.
* pdm_score.py:149 simulates the traffic once, for the agent's proposal, and scores both
  PDM-Closed (the EP normaliser) and the proposal against it; the human filter reruns it for
  the human trajectory (:180).

Where this implementation departs, and why
------------------------------------------
* Rails are our map's lane centrelines: the segments of one ``lane_id`` chained in export
  order (consecutive pieces share two points) form one rail, the analogue of a nuPlan lane
  or lane connector (highway-env lanes run from node to node as nuPlan lanes run from
  junction to junction). ``LANE`` rails play the lane layer, ``CONNECTOR`` rails the lane
  connectors, and area polygons of kind INTERSECTION / ROUNDABOUT the intersection layer.
  Heading differences are wrapped (nuPlan compares unwrapped global headings,
  idm_agents_builder.py:47-51; ours are in the ego frame, so that quirk has no equivalent).
* The exported map is cropped (60 m behind, 200 m ahead, 100 m aside in the highway world):
  a rail whose last point lies beyond the crop (``map_crop``) ends where the map does, not
  where the lane does, and is continued straight by ``crop_extension`` (1 km) so that the
  crop does not act as NAVSIM's stopped lead at the end of the lane. A lane that truly ends
  inside the crop keeps NAVSIM's end-of-path lead. ``extend_path_ends=True`` (not NAVSIM)
  continues every rail straight by ``minimum_path_length + v0 T``, what ``plan_route``
  would keep ahead on a straight road.
* Vehicles beyond the crop but inside the 100 m radius (60 .. 100 m behind the ego) have a
  lane in NAVSIM's map and none in ours: they follow their logged path from t = 0 as a rail
  (standing-still samples dropped, continued straight by ``crop_extension``), with the
  speed limit of the nearest lane heading their way (``off_map_log_rails``; the issue's
  fallback for rails the map cannot give).
* Jacobi by default, not NAVSIM's Gauss-Seidel order within a step: every agent reads the
  other agents' states (pose, speed, footprint) of the previous step, where NAVSIM's
  sequential loop lets an agent read the already updated states of the agents before it in
  the track list (and, at the first step, their projected footprints instead of their
  snapped boxes). That order is the order of nuPlan's detection list, which means nothing
  physically and which our scenes cannot reproduce anyway (their objects are listed nearest
  first); a simultaneous update is order-independent and batches over agents.
  ``sequential=True`` runs NAVSIM's order (a loop over the A agent slots inside each step,
  still batched over scenes and proposals). On 8 highway scenes x 16 tracked random plans
  the two differ by at most 0.38 m (mean 1.5 cm) in agent positions over 4 s; sequential
  costs ~3x the time.
* Geometry in path coordinates, as PDM-Closed here was before ``SCORER_RULES`` 7: an obstacle (the ego
  box, another agent's projected footprint, taken as a rectangle around the middle of the
  footprint's stretch of rail, along the rail there) is projected on the agent's rail; its extent there is the
  bounding box of the rotated rectangle in (arc length, lateral offset). "Meets the
  corridor" is interval overlap in both, and the polygon distance is the gap of the two
  arc-length intervals (the agent's own geometry spans [s - L/2, s + L/2 (+ v T)] on its
  rail). Equal to NAVSIM's polygons on straight rails for aligned boxes; on curves and for
  rotated boxes the bounding box errs on the near side (up to a few dm). Projections of
  other agents go through a per-pair table along each rail (1 m samples, linear
  interpolation: < 1 cm on 20 m radius curves).
* Vehicles are ``class == VEHICLE`` (our ``is_agent`` flag is copied, not used to choose).
* Not modelled: NaN velocities (our logs are finite), and the last-segment corridor of an
  agent at its path's very end (nuPlan's ``trim_path_up_to_progress`` then returns the last
  two path points, idol_rl takes the corridor from the last rail segment's start too, but
  as a straight interval).

Everything runs over [B, P, A] tensors (A: the scene's IDM agents) with a Python loop over
the 40 steps (and, with ``sequential=True``, over the A agents within a step). Setup that does
not depend on the proposals (rails, snapping, the agents' mutual projections) runs once per
call.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase

from idol_rl.data.keys import (
    CURRENT_INDEX,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    NUM_LOG,
    AreaKind,
    LaneKind,
    ObjectClass,
)
from idol_rl.sim.driver_model import idm_acceleration
from idol_rl.sim.geometry import boxes_intersect_u, points_in_polygons
from idol_rl.sim.map_index import simplify_polylines
from idol_rl.sim.pdm_closed import _polyline_frames, _sample
from idol_rl.sim.tracker import NUM_STATE_FIELDS, NUM_STATES, StateIndex


@dataclass(frozen=True)
class ReactiveTrafficConfig:
    """NAVSIM v2's reactive traffic (navsim_IDM_traffic_agents.yaml) and idol-rl's map
    adaptations. Units: m, s, m/s, m/s^2."""

    #: Free-road speed where the lane has no speed limit (the lane's limit wins, as NAVSIM).
    target_velocity: float = 10.0
    min_gap_to_lead_agent: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.0
    decel_max: float = 2.0
    #: nuPlan's IDMPolicy hard-codes 4 (idm_policy.py:113).
    acceleration_exponent: float = 4.0
    #: Agents farther than this from the ego (its rear axle, see ``navsim_ego_box``) are
    #: removed for the rest of the rollout.
    radius: float = 100.0
    #: A vehicle farther than this from its lane's centreline does not become an IDM agent.
    idm_snap_threshold: float = 3.0
    #: Keep non-IDM vehicles that are parked (slow and off the lanes) or off-lane, frozen at
    #: their t = 0 state, unless an active agent's box meets them.
    add_open_loop_parked_vehicles: bool = True
    parked_speed: float = 0.1
    #: False (NAVSIM): a vehicle that is not, or no longer (radius), an IDM agent and is not
    #: kept as parked disappears from the tracks. True (not NAVSIM): it follows its log.
    log_replay_non_idm: bool = False
    #: ObjectClass values whose logged boxes the IDM agents react to (speed 0), NAVSIM's
    #: ``open_loop_detections_types`` (empty in its config: agents see only the ego and
    #: each other).
    open_loop_classes: tuple[int, ...] = ()
    #: True (NAVSIM): the ego box the agents see, and the radius centre, sit on the ego's
    #: rear axle (NAVSIM builds ``CarFootprint(center=rear axle)``). False: the true box.
    navsim_ego_box: bool = True
    #: True (NAVSIM): an agent's own geometry is, from the second step on, its projected
    #: footprint (box + v T ahead), so gaps exclude v T, and the nearest entry that meets its
    #: path to go may be behind it (a close follower's footprint: gap 0). False: gaps from
    #: the agent's box, and only obstacles whose centre is ahead of the agent's centre lead.
    navsim_lead_quirks: bool = True
    #: False (NAVSIM): a rail ends where its lane ends (a stopped lead for an agent with
    #: nothing ahead). True: every rail continues straight by minimum_path_length + v0 T.
    extend_path_ends: bool = False
    minimum_path_length: float = 20.0
    #: (behind, ahead, side) of the exported map crop in the current ego frame: a rail whose
    #: last point lies beyond it ends with the map, not the lane, and continues straight by
    #: ``crop_extension``. None: no rail is a crop end. The default is the highway world's
    #: HighwaySceneConfig (map_behind, map_ahead, map_side).
    map_crop: tuple[float, float, float] | None = (60.0, 200.0, 100.0)
    crop_extension: float = 1000.0
    #: True: a vehicle whose centre lies beyond ``map_crop`` (where NAVSIM's map still has
    #: its lane, but ours has none) gets its logged path from t = 0 as its rail, continued
    #: straight by ``crop_extension``, and the speed limit of the nearest lane heading its
    #: way (the issue's fallback). False: it has no lane, as in an unmapped place.
    off_map_log_rails: bool = True
    #: False: all agents of a step are updated at once against the others' previous states
    #: (Jacobi, order-independent). True: NAVSIM's order (navsim_idm_agent_manager.py:64):
    #: one after the other in track order, each seeing the agents before it already moved;
    #: A times the work per step.
    sequential: bool = False
    dt: float = 0.1
    steps: int = NUM_STATES - 1
    #: Spacing (m) of the per-pair projection tables along each agent's rail.
    table_spacing: float = 1.0


# ----------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------
def _require(td: TensorDictBase, key: tuple[str, ...], shape: tuple[int | None, ...], dtype: torch.dtype | None = None) -> torch.Tensor:
    name = ".".join(key)
    if key not in td.keys(include_nested=True):
        raise KeyError(f"reactive_traffic: scenes lack {name!r}")
    x = td.get(key)
    ok = x.dim() == len(shape) and all(want is None or want == got for want, got in zip(shape, x.shape, strict=False))
    if not ok:
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"reactive_traffic: {name} has shape {list(x.shape)}, expected {want}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"reactive_traffic: {name} has dtype {x.dtype}, expected {dtype}")
    return x


def _check_inputs(scenes: TensorDictBase, states: torch.Tensor) -> None:
    if scenes.batch_dims != 1:
        raise ValueError(f"reactive_traffic: scenes must be a TensorDict [B], got batch size {list(scenes.batch_size)}")
    b = scenes.batch_size[0]
    if states.dim() != 4 or states.shape[0] != b or states.shape[2] != NUM_STATES or states.shape[3] != NUM_STATE_FIELDS:
        raise ValueError(f"reactive_traffic: states has shape {list(states.shape)}, expected [{b}, P, {NUM_STATES}, {NUM_STATE_FIELDS}]")
    if not states.is_floating_point() or not bool(torch.isfinite(states).all()):
        raise ValueError("reactive_traffic: states must be finite floating-point values")
    o = ("world", "objects")
    pose = _require(scenes, o + ("pose",), (b, None, NUM_LOG, 3))
    m = pose.shape[1]
    _require(scenes, o + ("velocity",), (b, m, NUM_LOG, 2))
    _require(scenes, o + ("size",), (b, m, 3))
    _require(scenes, o + ("class",), (b, m), torch.int64)
    _require(scenes, o + ("is_agent",), (b, m), torch.bool)
    _require(scenes, o + ("valid",), (b, m, NUM_LOG), torch.bool)
    mp = ("world", "map")
    cl = _require(scenes, mp + ("lane_centerline",), (b, None, None, 2))
    s, p = cl.shape[1:3]
    _require(scenes, mp + ("lane_point_valid",), (b, s, p), torch.bool)
    for k in ("lane_width", "lane_speed_limit"):
        _require(scenes, mp + (k,), (b, s))
    for k in ("lane_id", "lane_kind"):
        _require(scenes, mp + (k,), (b, s), torch.int64)
    _require(scenes, mp + ("lane_valid",), (b, s), torch.bool)
    ap = _require(scenes, mp + ("area_polygon",), (b, None, None, 2))
    _require(scenes, mp + ("area_vertex_valid",), (b, *ap.shape[1:3]), torch.bool)
    _require(scenes, mp + ("area_kind",), (b, ap.shape[1]), torch.int64)
    _require(scenes, mp + ("area_valid",), (b, ap.shape[1]), torch.bool)


# ----------------------------------------------------------------------------------------
# Rails: lane centrelines chained per lane
# ----------------------------------------------------------------------------------------
@dataclass
class Rails:
    """The scenes' lanes as polylines [B, L, R, 2] (valid prefix [B, L, R]), one per chain of
    consecutive segments of one ``lane_id``; ``length`` [B, L] includes any extension,
    ``map_length`` [B, L] is the exported part; ``kind``, ``width``, ``speed_limit`` [B, L]
    come from the chain's first segment; ``exists`` [B, L]. ``simple_points`` [B, L, R', 2]
    (valid prefix ``simple_valid``) are the same lines for projections: straight runs merged
    to 1 mm, curves to 1 cm chords."""

    points: torch.Tensor
    valid: torch.Tensor
    length: torch.Tensor
    map_length: torch.Tensor
    kind: torch.Tensor
    width: torch.Tensor
    speed_limit: torch.Tensor
    exists: torch.Tensor
    simple_points: torch.Tensor
    simple_valid: torch.Tensor


def lane_rails(scenes: TensorDictBase, cfg: ReactiveTrafficConfig, dtype=torch.float32) -> Rails:
    """Chain the exported lane segments of each scene into rails (see the module docstring)."""
    mp = scenes["world", "map"]
    cl = mp["lane_centerline"].to(dtype)  # [B, S, Pp, 2]
    seg_ok = mp["lane_valid"]
    pv = mp["lane_point_valid"] & seg_ok[..., None]
    b, s, pp = pv.shape
    device = cl.device
    n = pv.long().sum(-1)  # [B, S]
    seg_ok = seg_ok & (n >= 2)
    last = torch.gather(cl, 2, (n - 1).clamp_min(0)[..., None, None].expand(b, s, 1, 2))[:, :, 0]
    second_last = torch.gather(cl, 2, (n - 2).clamp_min(0)[..., None, None].expand(b, s, 1, 2))[:, :, 0]
    prev = lambda x: torch.cat([torch.zeros_like(x[:, :1]), x[:, :-1]], 1)  # noqa: E731
    close = lambda p, q: (p - q).abs().amax(-1) < 1e-4  # noqa: E731
    cont = seg_ok & prev(seg_ok) & (mp["lane_id"] == prev(mp["lane_id"]))
    cont &= close(cl[:, :, 0], prev(second_last)) & close(cl[:, :, 1], prev(last))
    cont[:, 0] = False
    starts = seg_ok & ~cont
    rail_of_seg = torch.cumsum(starts.long(), 1) - 1  # [B, S]
    n_rails = int(starts.long().sum(1).max()) if starts.numel() else 0
    n_rails = max(n_rails, 1)
    keep = pv & seg_ok[..., None] & ~(cont[..., None] & (torch.arange(pp, device=device) < 2))  # [B, S, Pp]
    flat_keep = keep.reshape(b, -1)
    order = torch.cumsum(flat_keep.long(), 1) - 1  # index of a kept point in scene order
    rail_pt = rail_of_seg[..., None].expand(b, s, pp).reshape(b, -1).clamp_min(0)
    big = torch.iinfo(torch.long).max
    first = torch.full((b, n_rails), big, dtype=torch.long, device=device)
    first.scatter_reduce_(1, rail_pt, torch.where(flat_keep, order, torch.full_like(order, big)), reduce="amin")
    pos = order - torch.gather(first, 1, rail_pt)
    count = torch.zeros((b, n_rails), dtype=torch.long, device=device)
    count.scatter_add_(1, rail_pt, flat_keep.long())
    r = max(int(count.max()) + 1 if count.numel() else 0, 2)  # one more point for the extension
    pts = torch.zeros((b, n_rails, r, 2), dtype=dtype, device=device)
    valid = torch.zeros((b, n_rails, r), dtype=torch.bool, device=device)
    ib = torch.arange(b, device=device)[:, None].expand_as(rail_pt)
    sel = flat_keep
    pts[ib[sel], rail_pt[sel], pos[sel]] = cl.reshape(b, -1, 2)[sel]
    valid[ib[sel], rail_pt[sel], pos[sel]] = True

    def per_rail(x, fill):
        out = torch.full((b, n_rails), fill, dtype=x.dtype, device=device)
        bi, si = starts.nonzero(as_tuple=True)
        out[bi, rail_of_seg[bi, si]] = x[bi, si]
        return out

    exists = count > 0
    kind = per_rail(mp["lane_kind"], -1)
    width = per_rail(mp["lane_width"].to(dtype), 0.0)
    limit = per_rail(mp["lane_speed_limit"].to(dtype), 0.0)
    seg_len = torch.linalg.vector_norm(torch.diff(pts, dim=2), dim=-1) * (valid[:, :, 1:] & valid[:, :, :-1])
    map_length = seg_len.sum(-1)

    # Extensions: straight on along the last edge, from the last exported point.
    cnt = count.clamp_min(1)
    end = torch.gather(pts, 2, (cnt - 1)[..., None, None].expand(b, n_rails, 1, 2))[:, :, 0]
    before = torch.gather(pts, 2, (cnt - 2).clamp_min(0)[..., None, None].expand(b, n_rails, 1, 2))[:, :, 0]
    u = end - before
    u = u / torch.linalg.vector_norm(u, dim=-1, keepdim=True).clamp_min(1e-9)
    extension = torch.zeros_like(map_length)
    if cfg.map_crop is not None:
        behind, ahead, side = cfg.map_crop
        beyond = (end[..., 0] <= -behind) | (end[..., 0] >= ahead) | (end[..., 1].abs() >= side)
        extension = torch.where(beyond, torch.full_like(extension, cfg.crop_extension), extension)
    if cfg.extend_path_ends:
        v0 = torch.where(limit > 0, limit, torch.full_like(limit, cfg.target_velocity))
        extension = torch.maximum(extension, cfg.minimum_path_length + v0 * cfg.headway_time)
    grow = exists & (extension > 0) & (count >= 2)
    bi, li = grow.nonzero(as_tuple=True)
    pts[bi, li, count[bi, li]] = end[bi, li] + extension[bi, li, None] * u[bi, li]
    valid[bi, li, count[bi, li]] = True
    length = map_length + torch.where(grow, extension, torch.zeros_like(extension))
    simple_pts, simple_valid = simplify_polylines(pts, valid, 64, 1e-3)
    simple_pts, simple_valid = simplify_polylines(simple_pts, simple_valid, 4, 1e-2)
    return Rails(pts, valid, length, map_length, kind, width, limit, exists, simple_pts, simple_valid)


# ----------------------------------------------------------------------------------------
# Projection onto polylines
# ----------------------------------------------------------------------------------------
def project_on_polylines(points: torch.Tensor, line: torch.Tensor, line_valid: torch.Tensor, max_elements: int = 1 << 22):
    """Nearest-point projection of points [N, Q, 2] on polylines [N, R, 2] (valid prefix
    [N, R]): arc length s [N, Q] (continued linearly before the first and past the last
    vertex), signed lateral offset d [N, Q] (left of the driving direction positive) and the
    unit tangent [N, Q, 2] of the nearest edge. Processed in chunks of at most
    ``max_elements`` point-edge pairs."""
    n, q, _ = points.shape
    a, bpt = line[:, :-1], line[:, 1:]
    seg_ok = line_valid[:, 1:] & line_valid[:, :-1]
    e = bpt - a
    seg_len = torch.linalg.vector_norm(e, dim=-1)
    start = torch.cat([torch.zeros_like(seg_len[:, :1]), torch.cumsum(torch.where(seg_ok, seg_len, 0.0), 1)[:, :-1]], 1)
    n_seg = seg_ok.long().sum(1)  # [N]
    inv_len2 = 1.0 / (seg_len**2).clamp_min(1e-18)
    s_out = points.new_zeros(n, q)
    d_out = points.new_zeros(n, q)
    t_out = points.new_zeros(n, q, 2)
    rows = max(1, max_elements // max(q * max(a.shape[1], 1), 1))
    for i in range(0, n, rows):
        j = slice(i, min(i + rows, n))
        rx = points[j, :, None, 0] - a[j, None, :, 0]
        ry = points[j, :, None, 1] - a[j, None, :, 1]
        ex, ey = e[j, None, :, 0], e[j, None, :, 1]
        t_raw = (rx * ex + ry * ey) * inv_len2[j, None]
        t = t_raw.clamp(0, 1)
        dx, dy = rx - t * ex, ry - t * ey
        dist2 = torch.where(seg_ok[j, None], dx * dx + dy * dy, torch.full_like(dx, float("inf")))
        idx = dist2.argmin(-1, keepdim=True)  # [n, Q, 1]
        tr = torch.gather(t_raw, 2, idx)[..., 0]
        is_first = idx[..., 0] == 0
        is_last = idx[..., 0] == (n_seg[j, None] - 1)
        tc = torch.where((is_first & (tr < 0)) | (is_last & (tr > 1)), tr, tr.clamp(0, 1))
        ln = torch.gather(seg_len[j, None].expand(-1, q, -1), 2, idx)[..., 0]
        s_out[j] = torch.gather(start[j, None].expand(-1, q, -1), 2, idx)[..., 0] + tc * ln
        ux = torch.gather(ex.expand(-1, q, -1), 2, idx)[..., 0] / ln.clamp_min(1e-12)
        uy = torch.gather(ey.expand(-1, q, -1), 2, idx)[..., 0] / ln.clamp_min(1e-12)
        px, py = torch.gather(rx, 2, idx)[..., 0], torch.gather(ry, 2, idx)[..., 0]
        d_out[j] = ux * py - uy * px
        t_out[j] = torch.stack([ux, uy], -1)
    return s_out, d_out, t_out


# ----------------------------------------------------------------------------------------
# The rollout
# ----------------------------------------------------------------------------------------
def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _extents(u: torch.Tensor, t: torch.Tensor, half_len, half_wid):
    """Half extents (along, lateral) in a rail's frame (tangent t) of a rectangle with unit
    heading u: the bounding box of the rotated rectangle."""
    c = (u * t).sum(-1).abs()
    s = _cross(t, u).abs()
    return half_len * c + half_wid * s, half_len * s + half_wid * c


def _with_log_rails(rails: Rails, log_xy: torch.Tensor, log_ok: torch.Tensor, log_heading: torch.Tensor, use: torch.Tensor,
                    speed_limit: torch.Tensor, extension: float) -> Rails:
    """Rails plus one rail per object [B, M]: its logged positions log_xy [B, M, T, 2] (valid
    where log_ok, a prefix is used) with standing-still samples dropped, continued straight
    along its last heading by ``extension``; ``use`` [B, M] marks the rails that exist."""
    b, m, n, _ = log_xy.shape
    ok = torch.cumprod(log_ok.long(), -1).bool()
    step = torch.linalg.vector_norm(torch.diff(log_xy, dim=2), dim=-1) > 1e-3
    keep = ok & torch.cat([torch.ones_like(ok[..., :1]), step], -1)
    order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)
    pts = torch.gather(log_xy, 2, order[..., None].expand(b, m, n, 2))
    cnt = keep.long().sum(-1).clamp_min(1)
    pts = torch.cat([pts, torch.zeros_like(pts[:, :, :1])], 2)
    last = torch.gather(pts, 2, (cnt - 1)[..., None, None].expand(b, m, 1, 2))[:, :, 0]
    h = torch.gather(log_heading, 2, (ok.long().sum(-1) - 1).clamp_min(0)[..., None])[..., 0]
    u = torch.stack([torch.cos(h), torch.sin(h)], -1)
    pts.scatter_(2, cnt[..., None, None].expand(b, m, 1, 2), (last + extension * u)[:, :, None])
    valid = torch.arange(n + 1, device=pts.device) <= cnt[..., None]
    seg = torch.linalg.vector_norm(torch.diff(pts, dim=2), dim=-1) * (valid[..., 1:] & valid[..., :-1])
    length = seg.sum(-1)
    simple_pts, simple_valid = simplify_polylines(pts, valid, 64, 1e-3)
    simple_pts, simple_valid = simplify_polylines(simple_pts, simple_valid, 4, 1e-2)

    def cat(x, y, dim=1):
        if x.dim() > 2:  # pad the point dimension
            r = max(x.shape[2], y.shape[2])
            x = torch.nn.functional.pad(x, (0, 0) * (x.dim() - 3) + (0, r - x.shape[2]))
            y = torch.nn.functional.pad(y, (0, 0) * (y.dim() - 3) + (0, r - y.shape[2]))
        return torch.cat([x, y], dim)

    kind = torch.full((b, m), int(LaneKind.LANE), dtype=rails.kind.dtype, device=pts.device)
    return Rails(
        cat(rails.points, pts), cat(rails.valid, valid), cat(rails.length, length), cat(rails.map_length, length - extension),
        cat(rails.kind, kind), cat(rails.width, torch.zeros_like(length)), cat(rails.speed_limit, speed_limit),
        cat(rails.exists, use), cat(rails.simple_points, simple_pts), cat(rails.simple_valid, simple_valid),
    )


@dataclass
class _AgentRails:
    """The rails of a set of agents [B, A]: polylines and their frames."""

    end: torch.Tensor  # [B, A] rail length (with any extension)
    last_edge: torch.Tensor  # [B, A] length of the rail's last edge
    frame_points: torch.Tensor  # [B x A, R, 2] (tail padded)
    arc: torch.Tensor  # [B x A, R]
    tangent: torch.Tensor  # [B x A, R, 2]


def _agent_rails(rails: Rails, rail: torch.Tensor) -> _AgentRails:
    b, a = rail.shape
    r = rails.points.shape[2]
    pts = torch.gather(rails.points, 1, rail[..., None, None].expand(b, a, r, 2))
    valid = torch.gather(rails.valid, 1, rail[..., None].expand(b, a, r))
    end = torch.gather(rails.length, 1, rail)
    cnt = valid.long().sum(-1)
    e_last = torch.gather(pts, 2, (cnt - 1).clamp_min(0)[..., None, None].expand(b, a, 1, 2))[:, :, 0]
    e_prev = torch.gather(pts, 2, (cnt - 2).clamp_min(0)[..., None, None].expand(b, a, 1, 2))[:, :, 0]
    fpts, farc, ftan, _ = _polyline_frames(pts.reshape(b * a, r, 2), valid.reshape(b * a, r))
    return _AgentRails(end, torch.linalg.vector_norm(e_last - e_prev, dim=-1), fpts, farc, ftan)


def _rail_pose(fr: _AgentRails, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rail point and unit tangent of each agent at progress s [B, X, A] -> [B, X, A, 2] x 2."""
    b, x, a = s.shape
    q = s.permute(0, 2, 1).reshape(b * a, x)
    xy = _sample(fr.arc, fr.frame_points, q).reshape(b, a, x, 2).permute(0, 2, 1, 3)
    tg = _sample(fr.arc, fr.tangent, q).reshape(b, a, x, 2).permute(0, 2, 1, 3)
    tg = tg / torch.linalg.vector_norm(tg, dim=-1, keepdim=True).clamp_min(1e-9)
    return xy, tg


def reactive_traffic(scenes: TensorDictBase, states: torch.Tensor, cfg: ReactiveTrafficConfig | None = None, dtype=torch.float32) -> TensorDict:
    """Object tracks of each proposal's reactive world, t = 0 .. 4.0 s at 0.1 s.

    Args:
        scenes: TensorDict [B] (scene contract, ``world.objects`` and ``world.map`` read).
        states: [B, P, 41, 11] simulated ego states (rear axle, :class:`StateIndex`) at
            t = 0 .. 4.0 s, current rear-axle frame of each scene.
        cfg: :class:`ReactiveTrafficConfig` (NAVSIM v2's values by default).

    Returns:
        TensorDict [B, P] holding, with H = 41 steps (index h is t = 0.1 h s, i.e. log index
        ``CURRENT_INDEX + h``): ``pose`` [M, H, 3] (box centre, heading), ``velocity``
        [M, H, 2], ``valid`` [M, H], ``size`` [M, 3], ``class`` [M], ``is_agent`` [M] (the
        scene's, as expanded views) and ``idm`` [M, H] (the object is an active IDM agent at that step). Step
        0 is the log for every object; later steps of vehicles are the IDM rollout (or a
        frozen parked vehicle, or absent); every other class is the log.
    """
    cfg = cfg or ReactiveTrafficConfig()
    _check_inputs(scenes, states)
    if cfg.steps != NUM_STATES - 1:
        raise ValueError(f"reactive_traffic: cfg.steps must be {NUM_STATES - 1} (one per simulated ego step), got {cfg.steps}")
    b, p = states.shape[:2]
    h_len = cfg.steps + 1
    device = states.device
    states = states.to(dtype)
    obj = scenes["world", "objects"]
    sl = slice(CURRENT_INDEX, CURRENT_INDEX + h_len)
    log_pose = obj["pose"].to(dtype)[:, :, sl]  # [B, M, H, 3]
    log_vel = obj["velocity"].to(dtype)[:, :, sl]
    log_valid = obj["valid"][:, :, sl]
    size = obj["size"].to(dtype)  # [B, M, 3]
    cls = obj["class"]
    m = log_pose.shape[1]

    out_pose = log_pose[:, None].expand(b, p, m, h_len, 3).clone()
    out_vel = log_vel[:, None].expand(b, p, m, h_len, 2).clone()
    out_valid = log_valid[:, None].expand(b, p, m, h_len).clone()
    out_idm = torch.zeros((b, p, m, h_len), dtype=torch.bool, device=device)

    def result() -> TensorDict:
        return TensorDict(
            {
                "pose": out_pose, "velocity": out_vel, "valid": out_valid, "idm": out_idm,
                "size": size[:, None].expand(b, p, m, 3), "class": cls[:, None].expand(b, p, m),
                "is_agent": obj["is_agent"][:, None].expand(b, p, m),
            },
            batch_size=[b, p], device=device,
        )

    vehicle = (cls == int(ObjectClass.VEHICLE)) & log_valid[:, :, 0]  # [B, M]: built at t = 0
    # Vehicles are simulated from step 1 on: absent unless IDM or parked.
    out_valid[:, :, :, 1:] &= ~(cls == int(ObjectClass.VEHICLE))[:, None, :, None]
    if m == 0 or not bool(vehicle.any()):
        return result()

    # ---------------- building the agents (t = 0, same for every proposal) ---------------
    rails = lane_rails(scenes, cfg, dtype)
    n_l = rails.points.shape[1]
    xy0, h0 = log_pose[:, :, 0, :2], log_pose[:, :, 0, 2]
    u0 = torch.stack([torch.cos(h0), torch.sin(h0)], -1)
    length, width = size[..., 0], size[..., 1]
    # Every vehicle centre on every rail [B, L, M].
    s_all, d_all, t_all = project_on_polylines(
        xy0[:, None].expand(b, n_l, m, 2).reshape(b * n_l, m, 2), rails.simple_points.reshape(b * n_l, -1, 2),
        rails.simple_valid.reshape(b * n_l, -1),
    )
    s_all, d_all, t_all = (x.reshape(b, n_l, m, *x.shape[2:]) for x in (s_all, d_all, t_all))
    inside = (
        rails.exists[..., None] & (d_all.abs() <= rails.width[..., None] / 2)
        & (s_all >= 0) & (s_all <= rails.map_length[..., None])
    )  # [B, L, M]
    is_lane = (rails.kind == int(LaneKind.LANE))[..., None]
    in_lane = (inside & is_lane).any(1)  # [B, M]: nuPlan's LANE layer
    mp = scenes["world", "map"]
    ak = mp["area_kind"]
    inter_poly = mp["area_valid"] & ((ak == int(AreaKind.INTERSECTION)) | (ak == int(AreaKind.ROUNDABOUT)))  # [B, G]
    if inter_poly.shape[1]:
        in_poly = points_in_polygons(xy0[:, :, None], mp["area_polygon"].to(dtype)[:, None], mp["area_vertex_valid"][:, None])  # [B, M, G]
        in_inter = (in_poly & inter_poly[:, None]).any(-1)
    else:
        in_inter = torch.zeros_like(in_lane)
    cand = torch.where(in_lane[:, None], inside & is_lane, inside & ~is_lane & in_inter[:, None])  # [B, L, M]
    dh = torch.atan2(_cross(t_all, u0[:, None]), (t_all * u0[:, None]).sum(-1)).abs()  # wrapped heading difference
    dh = torch.where(cand, dh, torch.full_like(dh, float("inf")))
    rail = dh.argmin(1)  # [B, M]
    has_route = cand.any(1) & vehicle
    pick = lambda x: torch.gather(x, 1, rail[:, None])[:, 0]  # noqa: E731
    s0 = pick(s_all).clamp_min(0.0)
    lat_dev = pick(d_all).abs()
    if cfg.off_map_log_rails and cfg.map_crop is not None:
        behind, ahead, side = cfg.map_crop
        off_map = vehicle & ((xy0[..., 0] < -behind) | (xy0[..., 0] > ahead) | (xy0[..., 1].abs() > side))
        if bool(off_map.any()):
            # The speed limit of the nearest lane heading the vehicle's way (beyond its ends too).
            over = torch.maximum(-s_all, s_all - rails.map_length[..., None]).clamp_min(0.0)
            dist = torch.hypot(d_all, over)
            same_way = ((t_all * u0[:, None]).sum(-1) > 0) & is_lane & rails.exists[..., None]
            dist = torch.where(same_way, dist, torch.full_like(dist, float("inf")))
            near_d, near = dist.min(1)  # [B, M]
            near_limit = torch.where(torch.isfinite(near_d), torch.gather(rails.speed_limit, 1, near), torch.zeros_like(near_d))
            future = slice(CURRENT_INDEX, NUM_LOG)
            rails = _with_log_rails(
                rails, obj["pose"].to(dtype)[:, :, future, :2], obj["valid"][:, :, future], obj["pose"].to(dtype)[:, :, future, 2],
                off_map, near_limit, cfg.crop_extension,
            )
            rail = torch.where(off_map, n_l + torch.arange(m, device=device), rail)
            n_l = rails.points.shape[1]
            has_route = has_route | off_map
            in_lane = in_lane | off_map  # in NAVSIM's map they lie in a lane
            s0 = torch.where(off_map, torch.zeros_like(s0), s0)
            lat_dev = torch.where(off_map, torch.zeros_like(lat_dev), lat_dev)
    snap_ok = has_route & (lat_dev <= cfg.idm_snap_threshold)
    # Snapped boxes: the rail at the projection.
    snap_xy, snap_u = (x[:, 0] for x in _rail_pose(_agent_rails(rails, rail), s0[:, None]))  # [B, M, 2]
    # Collision check against the logged ego box at t = 0 and the boxes accepted before (in
    # track order, NAVSIM's sequential insertions).
    ego0 = scenes["world", "ego", "pose"].to(dtype)[:, CURRENT_INDEX]
    ego0_u = torch.stack([torch.cos(ego0[:, 2]), torch.sin(ego0[:, 2])], -1)
    ego0_c = ego0[:, :2] + EGO_REAR_AXLE_TO_CENTER * ego0_u
    hits_ego = boxes_intersect_u(snap_xy, snap_u, length, width, ego0_c[:, None], ego0_u[:, None], EGO_LENGTH, EGO_WIDTH)
    pair = boxes_intersect_u(snap_xy[:, :, None], snap_u[:, :, None], length[:, :, None], width[:, :, None],
                             snap_xy[:, None], snap_u[:, None], length[:, None], width[:, None])  # [B, M, M]
    idm0 = torch.zeros_like(snap_ok)
    for j in range(m):  # greedy in track order: [B] ops per slot, once per call
        clear = snap_ok[:, j] & ~hits_ego[:, j] & ~(pair[:, :j, j] & idm0[:, :j]).any(1)
        idm0[:, j] = clear
    speed0 = torch.linalg.vector_norm(log_vel[:, :, 0], dim=-1)
    limit = torch.gather(rails.speed_limit, 1, rail)
    v_target = torch.where(limit > 0, limit, torch.full_like(limit, cfg.target_velocity))
    parked = vehicle & ~idm0 & (((speed0 < cfg.parked_speed) & ~(in_lane | in_inter)) | (has_route & (lat_dev > cfg.idm_snap_threshold)))
    if not cfg.add_open_loop_parked_vehicles:
        parked = torch.zeros_like(parked)

    # From here on only the IDM agents are rolled out: A slots per scene, in track order
    # (padding slots are inactive from the start). Agents beyond the radius of every
    # proposal's first ego state leave at step 1 before they move: they get no slot.
    ego_start = states[:, :, 0, :2]
    if not cfg.navsim_ego_box:
        ego_start = ego_start + EGO_REAR_AXLE_TO_CENTER * torch.stack([torch.cos(states[:, :, 0, 2]), torch.sin(states[:, :, 0, 2])], -1)
    near0 = (torch.linalg.vector_norm(snap_xy[:, None] - ego_start[:, :, None], dim=-1) <= cfg.radius).any(1)  # [B, M]
    rolled = idm0 & near0
    n_a = max(int(rolled.long().sum(1).max()), 1)
    slot = torch.argsort((~rolled).to(torch.int8), dim=1, stable=True)[:, :n_a]  # [B, A] object index

    def take(x: torch.Tensor) -> torch.Tensor:
        return torch.gather(x, 1, slot.reshape(b, n_a, *([1] * (x.dim() - 2))).expand(b, n_a, *x.shape[2:]))

    agent_ok = take(rolled)
    s0, speed_a, v_target = take(s0), take(speed0), take(v_target)
    length_a, width_a = take(length), take(width)
    rail_a = take(rail)
    fr = _agent_rails(rails, rail_a)
    a_end = fr.end
    last_edge = fr.last_edge
    # Projections go to the distinct rails of a scene's agents (U of them; agents share lanes).
    # (amax: padding slots may name a used rail too, and must not unmark it)
    used = torch.zeros((b, n_l), dtype=torch.long, device=device).scatter_reduce(1, rail_a, agent_ok.long(), reduce="amax").bool()
    n_u = max(int(used.long().sum(1).max()), 1)
    u_rail = torch.argsort((~used).to(torch.int8), dim=1, stable=True)[:, :n_u]  # [B, U] rail index
    inv = torch.zeros((b, n_l), dtype=torch.long, device=device).scatter(1, u_rail, torch.arange(n_u, device=device).expand(b, n_u))
    ua = torch.gather(inv, 1, rail_a)  # [B, A]: the agent's rail among the U
    r_s = rails.simple_points.shape[2]
    rp = torch.gather(rails.simple_points, 1, u_rail[..., None, None].expand(b, n_u, r_s, 2)).reshape(b * n_u, r_s, 2)
    rv = torch.gather(rails.simple_valid, 1, u_rail[..., None].expand(b, n_u, r_s)).reshape(b * n_u, r_s)

    def per_agent(x: torch.Tensor, dim: int) -> torch.Tensor:
        """Rows of the U rails (dimension ``dim`` of x [B, ...]) to the A agents."""
        return torch.gather(x, dim, ua.reshape(b, *([1] * (dim - 1)), n_a, *([1] * (x.dim() - dim - 1))).expand(*x.shape[:dim], n_a, *x.shape[dim + 1:]))

    def rail_pose(s: torch.Tensor):
        return _rail_pose(fr, s)

    # Per-pair table: agent b's rail sampled every table_spacing metres over the progress it
    # can reach, projected on each of the U rails: [B, U, Bo, N, (s, d, tx, ty)].
    tmax = cfg.steps * cfg.dt
    v_max = torch.maximum(speed_a, v_target) + cfg.accel_max * cfg.dt
    t_lo = s0
    t_hi = torch.minimum(s0 + v_max * (tmax + cfg.headway_time / 2) + length_a + 1.0, a_end).clamp_min(s0)
    n_tab = int(torch.ceil(((t_hi - t_lo) / cfg.table_spacing).masked_fill(~agent_ok, 0).max()).item()) + 2
    grid = t_lo[..., None] + cfg.table_spacing * torch.arange(n_tab, device=device, dtype=dtype)  # [B, A, N]
    tab_xy, _ = rail_pose(grid.permute(0, 2, 1))  # [B, N, A, 2]
    tab_xy = tab_xy.permute(0, 2, 1, 3).reshape(b, 1, n_a * n_tab, 2).expand(b, n_u, n_a * n_tab, 2)
    ts, td_, tt = project_on_polylines(tab_xy.reshape(b * n_u, n_a * n_tab, 2), rp, rv)
    table = torch.cat([ts[..., None], td_[..., None], tt], -1).reshape(b, n_u * n_a * n_tab, 4)
    ar = torch.arange(n_a, device=device)
    base = (ua[:, :, None] * n_a + ar[None, None]) * n_tab  # [B, A, Bo]: row of (a's rail, bo)

    def lookup(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Projection of agent bo's rail point at progress q [B, P, Bo] on every agent a's
        rail: s, d [B, P, A, Bo] and tangent [B, P, A, Bo, 2]."""
        f = ((q - t_lo[:, None]) / cfg.table_spacing).clamp(0, n_tab - 1)
        i0 = f.floor().long().clamp(max=n_tab - 2)
        w = (f - i0)[:, :, None, :, None]
        idx = base[:, None] + i0[:, :, None, :]  # [B, P, A, Bo]
        flat = idx.reshape(b, -1, 1).expand(-1, -1, 4)
        v0_ = torch.gather(table, 1, flat).reshape(b, p, n_a, n_a, 4)
        v1_ = torch.gather(table, 1, flat + 1).reshape(b, p, n_a, n_a, 4)
        v = v0_ + w * (v1_ - v0_)
        tg = v[..., 2:]
        tg = tg / torch.linalg.vector_norm(tg, dim=-1, keepdim=True).clamp_min(1e-9)
        return v[..., 0], v[..., 1], tg

    # External obstacles on every agent rail: the ego box of steps 0 .. 39 (per proposal)
    # and, if configured, logged open-loop objects at steps 1 .. 40.
    heading_e = states[:, :, :-1, StateIndex.HEADING]  # [B, P, K]
    u_e = torch.stack([torch.cos(heading_e), torch.sin(heading_e)], -1)
    rear_e = states[:, :, :-1, :2]
    centre_e = rear_e if cfg.navsim_ego_box else rear_e + EGO_REAR_AXLE_TO_CENTER * u_e  # [B, P, K, 2]
    speed_e = torch.hypot(states[:, :, :-1, StateIndex.VELOCITY_X], states[:, :, :-1, StateIndex.VELOCITY_Y])
    k_len = cfg.steps
    es, ed, et = project_on_polylines(
        centre_e.reshape(b, 1, p * k_len, 2).expand(b, n_u, p * k_len, 2).reshape(b * n_u, p * k_len, 2), rp, rv
    )
    es, ed = (per_agent(x.reshape(b, n_u, p, k_len).permute(0, 2, 3, 1), 3) for x in (es, ed))  # [B, P, K, A]
    et = per_agent(et.reshape(b, n_u, p, k_len, 2).permute(0, 2, 3, 1, 4), 3)
    open_loop = torch.zeros_like(vehicle)
    for c in cfg.open_loop_classes:
        open_loop |= cls == int(c)
    n_ol = int(open_loop.sum(1).max()) if bool(open_loop.any()) else 0
    if n_ol:
        ol_idx = torch.argsort((~open_loop).to(torch.int8), dim=1, stable=True)[:, :n_ol]  # [B, Q]
        ol_has = torch.gather(open_loop, 1, ol_idx)
        g = lambda x: torch.gather(x, 1, ol_idx.reshape(b, n_ol, *([1] * (x.dim() - 2))).expand(b, n_ol, *x.shape[2:]))  # noqa: E731
        ol_pose = g(log_pose)[:, :, 1:]  # [B, Q, K, 3]
        ol_valid = g(log_valid)[:, :, 1:] & ol_has[..., None]
        ol_size = g(size)
        ol_u = torch.stack([torch.cos(ol_pose[..., 2]), torch.sin(ol_pose[..., 2])], -1)
        os_, od_, ot_ = project_on_polylines(ol_pose[..., :2].reshape(b, 1, -1, 2).expand(b, n_u, -1, 2).reshape(b * n_u, -1, 2), rp, rv)
        os_, od_ = (per_agent(x.reshape(b, n_u, n_ol, k_len).permute(0, 3, 1, 2), 2) for x in (os_, od_))  # [B, K, A, Q]
        ot_ = per_agent(ot_.reshape(b, n_u, n_ol, k_len, 2).permute(0, 3, 1, 2, 4), 2)

    # ---------------- the rollout ------------------------------------------------------
    s = s0[:, None].expand(b, p, n_a).clone()  # unclamped progress [B, P, A]
    v = speed_a[:, None].expand(b, p, n_a).clone()
    active = agent_ok[:, None].expand(b, p, n_a).clone()
    end = a_end[:, None]  # [B, 1, A]
    hl, hw = (length_a / 2)[:, None], (width_a / 2)[:, None]  # [B, 1, A]
    v0 = v_target[:, None]
    s_min = cfg.min_gap_to_lead_agent
    not_self = ~torch.eye(n_a, dtype=torch.bool, device=device)
    inf = torch.tensor(float("inf"), dtype=dtype, device=device)
    sb = torch.minimum(s.clamp_min(0.0), end)
    xy, u = rail_pose(sb)
    a_xy = torch.zeros((b, p, n_a, h_len, 2), dtype=dtype, device=device)
    a_u = torch.zeros_like(a_xy)
    a_v = torch.zeros((b, p, n_a, h_len), dtype=dtype, device=device)
    a_active = torch.zeros((b, p, n_a, h_len), dtype=torch.bool, device=device)
    parked_free = torch.ones((b, p, m, h_len), dtype=torch.bool, device=device)
    def acceleration(k: int, s, v, sb, xy, u, active, moved):
        """IDM acceleration [B, P, A] of every agent against the world as it stands (step
        k's ego, the agents' current states; ``moved``: agents propagated at least once,
        whose occupancy is their projected footprint)."""
        # Each agent's own geometry on its rail: its box, once propagated its projected
        # footprint (box + v T ahead, clamped to the path).
        lo = sb - hl
        hi = sb + hl
        if cfg.navsim_lead_quirks:
            hi = torch.where(moved, torch.maximum(hi, torch.minimum(s + hl + v * cfg.headway_time, end)), hi)
        corr_lo = torch.minimum(sb, end - last_edge[:, None])
        # 3. obstacles: the other agents, the ego of step k - 1, open-loop objects.
        mid = (lo + hi) / 2
        os_b, od_b, ot_b = lookup(mid)  # [B, P, A, Bo]
        # The footprint follows its rail: its heading is the rail's at the footprint's middle
        # (on a shared rail then exactly the agent's own tangent there).
        _, u_mid = rail_pose(mid)
        along, lat = _extents(u_mid[:, :, None], ot_b, ((hi - lo) / 2)[:, :, None], hw[:, :, None])
        meets = (
            active[:, :, None] & not_self & (od_b.abs() <= lat + hw[..., None])
            & (os_b + along >= corr_lo[..., None]) & (os_b - along <= end[..., None])
        )
        if not cfg.navsim_lead_quirks:
            meets &= os_b > sb[..., None]
        gap_b = torch.maximum((os_b - along) - hi[..., None], lo[..., None] - (os_b + along)).clamp_min(0.0)
        gap_b = torch.where(meets, gap_b, inf)
        vl_b = v[:, :, None] * (u[:, :, None] * u[:, :, :, None]).sum(-1)  # lead speed along agent a [B, P, A, Bo]
        ue = u_e[:, :, k - 1, None]  # [B, P, 1, 2]
        along_e, lat_e = _extents(ue, et[:, :, k - 1], EGO_LENGTH / 2, EGO_WIDTH / 2)
        s_e, d_e = es[:, :, k - 1], ed[:, :, k - 1]  # [B, P, A]
        meets_e = (d_e.abs() <= lat_e + hw) & (s_e + along_e >= corr_lo) & (s_e - along_e <= end)
        if not cfg.navsim_lead_quirks:
            meets_e &= s_e > sb
        gap_e = torch.where(meets_e, torch.maximum((s_e - along_e) - hi, lo - (s_e + along_e)).clamp_min(0.0), inf)
        vl_e = speed_e[:, :, k - 1, None] * (ue * u).sum(-1)
        gaps = [gap_e[..., None], gap_b]
        leads = [vl_e[..., None], vl_b]
        if n_ol:
            q_s, q_d, q_t = os_[:, k - 1][:, None], od_[:, k - 1][:, None], ot_[:, k - 1][:, None]  # [B, 1, A, Q]
            qu = ol_u[:, :, k - 1][:, None, None]  # [B, 1, 1, Q, 2]
            along_q, lat_q = _extents(qu, q_t, (ol_size[..., 0] / 2)[:, None, None], (ol_size[..., 1] / 2)[:, None, None])
            meets_q = ol_valid[:, :, k - 1][:, None, None] & (q_d.abs() <= lat_q + hw[..., None]) & (q_s + along_q >= corr_lo[..., None]) & (q_s - along_q <= end[..., None])
            if not cfg.navsim_lead_quirks:
                meets_q = meets_q & (q_s > sb[..., None])
            gap_q = torch.where(meets_q, torch.maximum((q_s - along_q) - hi[..., None], lo[..., None] - (q_s + along_q)).clamp_min(0.0), inf)
            gaps.append(gap_q)
            leads.append(torch.zeros_like(gap_q))
        gaps = torch.cat(gaps, -1)
        gap, arg = gaps.min(-1)  # nearest entry (first on ties: the ego)
        v_lead = torch.gather(torch.cat(leads, -1), -1, arg[..., None])[..., 0]
        found = torch.isfinite(gap)
        rel = torch.where(found, gap, end - s)  # free road: the path's end, unclamped progress
        l_rear = torch.where(found, torch.zeros_like(gap), hl.expand_as(gap))
        v_lead = torch.where(found, v_lead, torch.zeros_like(v_lead))
        # 4. nuPlan's IDMPolicy (forward Euler: the acceleration at the step's start).
        return idm_acceleration(v, v0, rel - l_rear, v_lead, min_gap=s_min, headway=cfg.headway_time, accel_max=cfg.accel_max,
                                decel_max=cfg.decel_max, exponent=cfg.acceleration_exponent)

    moved = torch.zeros_like(active)
    for k in range(1, cfg.steps + 1):
        # 1-2. the ego of step k - 1; agents out of range leave for good.
        ce = centre_e[:, :, k - 1]  # [B, P, 2]
        active &= torch.linalg.vector_norm(xy - ce[:, :, None], dim=-1) <= cfg.radius
        if cfg.sequential:
            # NAVSIM's order: one agent after the other, each seeing those before it moved.
            for j in range(n_a):
                acc = acceleration(k, s, v, sb, xy, u, active, moved)[..., j]
                go = active[..., j]
                s_j = torch.where(go, s[..., j] + cfg.dt * v[..., j], s[..., j])
                v_j = torch.where(go, (v[..., j] + cfg.dt * acc).clamp_min(0.0), v[..., j])
                s, v = s.clone(), v.clone()
                s[..., j], v[..., j] = s_j, v_j
                moved = moved.clone()
                moved[..., j] |= go
                sb = torch.minimum(s.clamp_min(0.0), end)
                xy, u = rail_pose(sb)
        else:
            # Jacobi: every agent against the others' states of the previous step.
            acc = acceleration(k, s, v, sb, xy, u, active, moved)
            s = torch.where(active, s + cfg.dt * v, s)
            v = torch.where(active, (v + cfg.dt * acc).clamp_min(0.0), v)
            moved = moved | active
            sb = torch.minimum(s.clamp_min(0.0), end)
            xy, u = rail_pose(sb)
        # Outputs of step k (agents' rows, scattered to their objects after the loop).
        a_xy[:, :, :, k], a_u[:, :, :, k], a_v[:, :, :, k], a_active[:, :, :, k] = xy, u, v, active
        if bool(parked.any()):
            # Parked / off-lane vehicles, frozen at t = 0, unless an active agent's box meets theirs.
            touch = boxes_intersect_u(
                xy0[:, None, :, None], u0[:, None, :, None], length[:, None, :, None], width[:, None, :, None],
                xy[:, :, None], u[:, :, None], length_a[:, None, None], width_a[:, None, None],
            )  # [B, P, M, A]
            parked_free[:, :, :, k] = ~(touch & active[:, :, None]).any(-1)

    # Scatter the agents' rows to their objects (padding slots are never active).
    idx = slot[:, None, :, None].expand(b, p, n_a, h_len)
    active_m = torch.zeros((b, p, m, h_len), dtype=torch.bool, device=device).scatter(2, idx, a_active)
    heading = torch.atan2(a_u[..., 1], a_u[..., 0])
    v_xy = a_v[..., None] * a_u
    for target, rows in ((out_pose[..., 0], a_xy[..., 0]), (out_pose[..., 1], a_xy[..., 1]), (out_pose[..., 2], heading),
                         (out_vel[..., 0], v_xy[..., 0]), (out_vel[..., 1], v_xy[..., 1])):
        full = torch.zeros((b, p, m, h_len), dtype=dtype, device=device).scatter(2, idx, torch.where(a_active, rows, 0.0))
        target.copy_(torch.where(active_m, full, target))
    out_idm.copy_(active_m)
    keep = active_m.clone()
    free = parked[:, None, :, None] & ~active_m & parked_free
    free[..., 0] = False
    out_pose.copy_(torch.where(free[..., None], log_pose[:, None, :, :1], out_pose))
    out_vel.copy_(torch.where(free[..., None], log_vel[:, None, :, :1], out_vel))
    keep |= free
    if cfg.log_replay_non_idm:
        keep |= log_valid[:, None]  # the rest follow their log (out_pose holds it already)
    steps_1 = torch.arange(h_len, device=device) > 0
    out_valid.copy_(torch.where(vehicle[:, None, :, None] & steps_1, keep, out_valid))
    return result()
