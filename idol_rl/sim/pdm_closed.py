"""PDM-Closed for the embedded world: the EP normaliser and a privileged baseline planner.

NAVSIM's PDM-Closed (Dauner et al., "Parting with misconceptions about learning-based
vehicle motion planning") forms proposals by following the route centreline and its
+/- 1 m lateral offsets with IDM policies at 0.2, 0.4, 0.6, 0.8 and 1.0 of the speed limit,
simulates and scores all of them with the PDM scorer and keeps the best. Ours does the same
on the scene tensors: 3 paths x 5 IDM targets = 15 proposals per scene, IDM parameters as
NAVSIM's metric cache configures them (metric_cache_processor.py: min gap 1.0 m, headway
1.5 s, a_max 1.5, b 3.0 m/s^2, exponent 10, fallback target 15 m/s). A proposal is the
0.1 s state sequence NAVSIM's ``PDMGenerator.generate_proposals`` unrolls (41 poses at
t = 0 .. 4.0 s), and the chosen one is what NAVSIM caches and tracks as the EP normaliser
(pdm_score.py: ``metric_cache.trajectory`` sampled at 0.1 s), not 8 poses of it.

The leading agent follows NAVSIM's ``PDMGenerator._update_leading_agents`` as its code runs
(``IDMConfig.navsim_lead_quirks``): refreshed at every second step only, so step 1 reads the
never-filled zero lead (a moving ego brakes at ``decel_max`` for 0.1 s); with nothing ahead
the end of the path is a stopped lead. Leading obstacles are the objects whose boxes overlap
the driving corridor (the path over the ego's width, 5 s at the highest target speed), and
red on-route lights, as PDM-Closed observes them in NAVSIM's metric cache: the planner is
given only the objects and the lights of t = 0 (metric_cache_processor.py
``_get_planner_inputs``: a history of one frame, the lights of iteration 0), and
``PDMObservation.update`` forecasts each agent's box at constant speed along its heading from
t = 0 (static objects stay; the lights of t = 0 hold). ``IDMConfig.leads_from_logged_future``
reads the objects' logged future and each step's lights instead (privileged, idol-rl's rule
before ``SCORER_RULES`` 5).

Of the objects of t = 0, PDM-Closed's observation holds only the nearest of each type
(:func:`_nearest_per_type`: 50 vehicles, 25 pedestrians, 10 bicycles, 50 static objects) and
ignores those whose box touches the ego's at t = 0 (:func:`_overlapping_ego`), as NAVSIM's
``PDMObjectManager`` and ``PDMObservation.update`` do (``SCORER_RULES`` 6).

A red light is the polygon of its lane connector, an obstacle like an object box
(pdm_observation.py ``_get_traffic_light_geometries``: the red lights of t = 0 on on-route
connectors, appended to every observation sample): it leads when the polygon meets the
driving corridor and its centroid projects ahead of the ego's progress, at the distance
between the ego's box and the polygon, 0 once they overlap (so an ego whose front is already
over the connector stops hard); the lead row gets no velocity from it; a light whose polygon
holds the ego's whole box at t = 0 is ignored (``SCORER_RULES`` 8; before, a light led only
while its entry along the path was ahead of the ego's front, at the distance from the front to
that entry, in any lateral position).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import (
    CURRENT_INDEX,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    PLAN_STEPS,
    PLAN_STRIDE,
    ObjectClass,
)
from idol_rl.sim.driver_model import idm_acceleration
from idol_rl.sim.geometry import (
    box_intersects_polygon,
    boxes_intersect,
    boxes_intersect_u,
    points_in_polygons,
    polygon_edges,
    segment_intersects_box,
)
from idol_rl.sim.map_index import MERGE_BLOCK, MERGE_TOLERANCE, simplify_polylines
from idol_rl.sim.metrics import route_arclength
from idol_rl.sim.tracker import box_centre


@dataclass(frozen=True)
class IDMConfig:
    """PDM-Closed's proposals as NAVSIM's metric cache builds them (metric_cache_processor.py,
    batch_idm_policy.py, pdm_generator.py)."""

    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)  # centreline first, as NAVSIM
    fallback_target_velocity: float = 15.0
    min_gap_to_lead_agent: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.5
    decel_max: float = 3.0
    exponent: float = 10.0
    dt: float = 0.1
    steps: int = 40
    #: s: the driving corridor in which leads are looked for reaches this long at the highest
    #: target speed (NAVSIM's ``_get_driving_corridor``: the trajectory sampling, 50 x 0.1 s).
    corridor_horizon: float = 5.0
    #: True (default): the lead as NAVSIM's ``PDMGenerator`` computes it, quirks included:
    #: (1) refreshed at even steps only (``leading_agent_update_rate`` 2), held in between, so
    #: step 1 reads the row never filled (a stopped lead at progress 0: a moving ego brakes at
    #: ``decel_max`` for 0.1 s); (2) nothing ahead: the end of the path is a stopped lead whose
    #: rear is half the ego's length behind it; (3) a field a proposal does not set carries
    #: over from the previous proposal on its path at that step (the lead velocity when nothing
    #: or a red light is nearest, the rear length when something is ahead); (4) the IDM speed
    #: is not clamped at 0. False: a corrected IDM (scores then differ from NAVSIM's): the lead
    #: is refreshed every step, nothing ahead is a free road, no carry-over, speed >= 0.
    navsim_lead_quirks: bool = True
    #: False (default): what NAVSIM's PDM-Closed observes (pdm_observation.py ``update``, fed
    #: by metric_cache_processor.py ``_get_planner_inputs`` with t = 0 only): the objects
    #: valid at t = 0, each agent's box moved at its speed along its heading (turned by pi
    #: when it drives backwards, pdm_object_manager.py ``add_object``) with the heading held,
    #: sampled every second step (``observation_sample_res`` 2: steps 2k and 2k + 1 see the
    #: forecast of 0.2 k s), static objects held; objects more than ``map_radius`` from the
    #: ego's centre are unseen; a lead's speed is that of t = 0 along its heading; the red
    #: lights of t = 0 hold over the horizon. True: privileged, the objects' logged future
    #: (each step's log sample) and each step's lights (2 Hz log), as idol-rl planned before
    #: ``SCORER_RULES`` 5.
    leads_from_logged_future: bool = False
    #: m: NAVSIM's PDM-Closed drops objects whose centre lies farther than this from the ego's
    #: centre at t = 0 (metric_cache_processor.py ``_map_radius``; the default observation only).
    map_radius: float = 100.0
    #: How many objects of each type NAVSIM's PDM-Closed observes (pdm_object_manager.py:13-18
    #: ``MAX_DYNAMIC_OBJECTS``, ``MAX_STATIC_OBJECTS``): the nearest to the ego's centre within
    #: ``map_radius`` (:func:`_nearest_per_type`); None: no cap (idol-rl's rule before
    #: ``SCORER_RULES`` 6). The default observation only.
    max_vehicles: int | None = 50
    max_pedestrians: int | None = 25
    max_bicycles: int | None = 10
    #: traffic cones, barriers, construction-zone signs and generic objects, counted together
    max_static_objects: int | None = 50
    #: True (default): objects whose box touches the ego's box at t = 0 are ignored by
    #: PDM-Closed, as leads and when it ranks its proposals (NAVSIM's ``collided_track_ids``,
    #: :func:`_overlapping_ego`); False: idol-rl's rule before ``SCORER_RULES`` 6. The default
    #: observation only.
    ignore_initial_overlaps: bool = True


def _polyline_frames(route: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Arc length [B, R], unit tangent [B, R, 2] and left normal of a valid-prefix polyline
    (invalid tail points repeat the last valid point)."""
    count = valid.long().sum(1).clamp_min(1)
    idx = torch.minimum(torch.arange(route.shape[1], device=route.device)[None], count[:, None] - 1)
    pts = torch.gather(route, 1, idx[..., None].expand(-1, -1, 2))
    seg = torch.diff(pts, dim=1)
    seg_len = torch.linalg.vector_norm(seg, dim=-1)
    arc = torch.cat([torch.zeros_like(seg_len[:, :1]), torch.cumsum(seg_len, 1)], 1)
    tangent = seg / seg_len.clamp_min(1e-9)[..., None]
    # Tangent at a vertex: the outgoing edge (the last vertex keeps the incoming one);
    # degenerate (repeated) points take the previous tangent.
    tangent = torch.cat([tangent, tangent[:, -1:]], 1)
    good = torch.cat([seg_len > 1e-9, torch.zeros_like(seg_len[:, :1], dtype=torch.bool)], 1)
    for _ in range(2):  # fill isolated degenerate tangents from the left
        shifted = torch.cat([tangent[:, :1], tangent[:, :-1]], 1)
        tangent = torch.where(good[..., None], tangent, shifted)
        good = good | torch.cat([good[:, :1], good[:, :-1]], 1)
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], -1)
    return pts, arc, tangent, normal


def _sample(arc: torch.Tensor, values: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of ``values`` [B, R, D] at arc lengths ``s`` [B, Q] -> [B, Q, D]."""
    r = arc.shape[1]
    i = torch.searchsorted(arc.contiguous(), s.contiguous(), right=True).clamp(1, r - 1)
    a0, a1 = torch.gather(arc, 1, i - 1), torch.gather(arc, 1, i)
    w = ((s - a0) / (a1 - a0).clamp_min(1e-9)).clamp(0, 1)[..., None]
    v0 = torch.gather(values, 1, (i - 1)[..., None].expand(-1, -1, values.shape[-1]))
    v1 = torch.gather(values, 1, i[..., None].expand(-1, -1, values.shape[-1]))
    return v0 + w * (v1 - v0)


def _carry_over(values: torch.Tensor) -> torch.Tensor:
    """NAVSIM's reused lead row: along the last dim (the proposals of one path, in order),
    a NaN (a field this proposal does not set) takes the last value set before it, or 0."""
    idx = torch.arange(values.shape[-1], device=values.device).expand_as(values)
    idx = torch.where(torch.isnan(values), torch.full_like(idx, -1), idx).cummax(-1).values
    out = values.gather(-1, idx.clamp_min(0))
    return torch.where(idx < 0, torch.zeros_like(out), out)


def _nearest_per_type(candidates: torch.Tensor, distance: torch.Tensor, cls: torch.Tensor, cfg: IDMConfig) -> torch.Tensor:
    """[B, M] the ``candidates`` [B, M] NAVSIM's ``PDMObjectManager.get_nearest_objects`` keeps:
    per type, the ``cap`` nearest by ``distance`` [B, M] (box centre to the ego's centre).

    NAVSIM (pdm_object_manager.py): agents (``AGENT_TYPES``: vehicle, pedestrian, bicycle) are
    filed by type (:61, :140), static objects (cone, barrier, construction-zone sign, generic
    object) in one list (:81, :156); each list is sorted by the distance of the box centre to
    the ego's centre (``ego_state.center``, pdm_observation.py:150) and cut at
    ``MAX_DYNAMIC_OBJECTS[type]`` (:13-17, :178-186: 50 vehicles, 25 pedestrians, 10 bicycles)
    or ``MAX_STATIC_OBJECTS`` (:18, :207-214: 50). The lists are filled after the
    ``map_radius`` filter (pdm_observation.py:362-370), so the caps count objects within it.

    Our types are NAVSIM's (``ObjectClass`` numbers ``TrackedObjectType``; there is no EGO
    object), the type read from ``class``. Ties in distance keep the scene's object order
    (a stable sort; NAVSIM's ``np.argsort`` quicksort is not stable beyond 16 objects)."""
    groups = (
        (cls == int(ObjectClass.VEHICLE), cfg.max_vehicles),
        (cls == int(ObjectClass.PEDESTRIAN), cfg.max_pedestrians),
        (cls == int(ObjectClass.BICYCLE), cfg.max_bicycles),
    )
    agent = groups[0][0] | groups[1][0] | groups[2][0]
    keep = torch.zeros_like(candidates)
    for member, cap in (*groups, (~agent, cfg.max_static_objects)):
        member = member & candidates
        if cap is None:
            keep |= member
            continue
        key = torch.where(member, distance, torch.full_like(distance, float("inf")))
        order = torch.sort(key, dim=1, stable=True).indices  # [B, M] nearest first
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
        keep |= member & (rank < cap)
    return keep


def _overlapping_ego(scenes: TensorDictBase, ego_pose: torch.Tensor, dtype) -> torch.Tensor:
    """[B, M] the objects whose box at t = 0 intersects or touches the ego's box at t = 0
    (``ego_pose`` [B, 3], the rear axle), which NAVSIM's PDM-Closed ignores.

    NAVSIM (pdm_observation.py:206-220, ``update``): the tokens of the occupancy map of t = 0
    (the kept objects' boxes, after the caps of :func:`_nearest_per_type`) that shapely's
    ``intersects`` finds for ``ego_state.car_footprint.geometry`` (the ego's box) become
    ``collided_track_ids``. The objects stay in the occupancy maps, but every reader skips
    them: the IDM's lead search (pdm_generator.py:263) and the scoring of PDM-Closed's
    proposals, NC (pdm_scorer.py:369-383) and TTC (:498-551); so dropping them is the same.
    A red light's polygon joins the list only when the ego's box lies within it
    (pdm_observation.py:212-215; :func:`pdm_closed_proposals` applies that rule). The scoring of the
    candidates is not touched: NAVSIM's scoring observation has no ``collided_track_ids``
    (metric_cache_processor.py ``_build_pdm_observation``, pdm_observation.py:349)."""
    obj = scenes["world", "objects"]
    pose = obj["pose"].to(dtype)[:, :, CURRENT_INDEX]  # [B, M, 3]
    size = obj["size"].to(dtype)
    return boxes_intersect(box_centre(ego_pose)[:, None], ego_pose[:, 2:3], EGO_LENGTH, EGO_WIDTH, pose[..., :2], pose[..., 2], size[..., 0], size[..., 1])


def _observed_objects(scenes: TensorDictBase, ego_pose: torch.Tensor, cfg: IDMConfig, dtype) -> torch.Tensor:
    """[B, M] the objects of t = 0 NAVSIM's PDM-Closed observes and heeds: valid at t = 0,
    within ``cfg.map_radius`` of the ego's centre (pdm_observation.py:365), the nearest of
    their type (:func:`_nearest_per_type`) and, with ``cfg.ignore_initial_overlaps``, not
    touching the ego at t = 0 (:func:`_overlapping_ego`), in NAVSIM's order: an object the ego
    overlaps takes its place under the cap before it is ignored."""
    obj = scenes["world", "objects"]
    pose = obj["pose"].to(dtype)[:, :, CURRENT_INDEX]  # [B, M, 3]
    distance = torch.linalg.vector_norm(pose[..., :2] - box_centre(ego_pose)[:, None], dim=-1)  # [B, M]
    seen = obj["valid"][:, :, CURRENT_INDEX] & (distance <= cfg.map_radius)
    seen = _nearest_per_type(seen, distance, obj["class"], cfg)
    if cfg.ignore_initial_overlaps:
        seen = seen & ~_overlapping_ego(scenes, ego_pose, dtype)
    return seen


def _constant_velocity_forecast(scenes: TensorDictBase, ego_pose: torch.Tensor, steps: int, cfg: IDMConfig,
                                dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The objects as NAVSIM's ``PDMObservation.update`` forecasts them from t = 0: poses
    [B, M, T, 3], valid [B, M, T] and velocity [B, M, T, 2] at the steps t = 0 .. ``steps``.

    An agent's box moves at its speed along its heading, turned by pi when its velocity points
    backwards (pdm_object_manager.py ``add_object``), with the heading held; the forecast is
    sampled every second step and held for the next (``observation_sample_res`` 2), so step t
    sees the forecast of 0.1 * 2 * (t // 2) s. Static objects stay where they are. Objects
    absent at t = 0, farther than ``cfg.map_radius`` from the ego's centre, beyond their type's
    cap or touching the ego at t = 0 are never seen (:func:`_observed_objects`). The velocity is
    that of t = 0 along the box heading (``_get_leading_agent_velocity``: the agent's speed, its
    heading)."""
    obj = scenes["world", "objects"]
    pose = obj["pose"].to(dtype)[:, :, CURRENT_INDEX]  # [B, M, 3]
    vel = obj["velocity"].to(dtype)[:, :, CURRENT_INDEX]  # [B, M, 2]
    agent = obj["is_agent"]  # [B, M]
    speed = torch.linalg.vector_norm(vel, dim=-1) * agent.to(dtype)
    heading = pose[..., 2]
    backwards = torch.cos(heading - torch.atan2(vel[..., 1], vel[..., 0])) <= 0.0  # |angle| >= pi / 2
    track = torch.where(backwards & agent, heading + torch.pi, heading)
    step = torch.arange(steps + 1, device=pose.device)
    t = (step // 2 * 2).to(dtype) * cfg.dt  # [T] the forecast each step reads
    dxy = speed[..., None] * torch.stack([torch.cos(track), torch.sin(track)], -1)  # [B, M, 2]
    xy = pose[:, :, None, :2] + t[None, None, :, None] * dxy[:, :, None]  # [B, M, T, 2]
    o_pose = torch.cat([xy, heading[:, :, None, None].expand(-1, -1, steps + 1, 1)], -1)
    seen = _observed_objects(scenes, ego_pose, cfg, dtype)  # [B, M]
    o_valid = seen[:, :, None].expand(-1, -1, steps + 1)
    along = speed[..., None] * torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # a lead's speed, its heading
    o_vel = along[:, :, None].expand(-1, -1, steps + 1, -1)
    return o_pose, o_valid, o_vel


def pdm_closed_observation(scenes: TensorDictBase, cfg: IDMConfig | None = None) -> TensorDictBase:
    """The scenes as PDM-Closed observes them, which its own scorer ranks its proposals in
    (NAVSIM's ``PDMClosedPlanner.compute_planner_trajectory`` scores them against its
    ``PDMObservation``): from t = 0 on, the objects forecast from t = 0
    (:func:`_constant_velocity_forecast`, over the whole logged future) and the red lights of
    t = 0 held; the past is the log's. With ``cfg.leads_from_logged_future`` the scenes as
    they are. A shallow copy: the input is not changed."""
    cfg = cfg or IDMConfig()
    if cfg.leads_from_logged_future:
        return scenes
    seen = scenes.clone(recurse=False)
    obj = seen["world", "objects"]
    pose0 = scenes["world", "ego", "pose"][:, CURRENT_INDEX].to(obj["pose"].dtype)
    steps = obj["pose"].shape[2] - 1 - CURRENT_INDEX
    pose, valid, vel = _constant_velocity_forecast(seen, pose0, steps, cfg, obj["pose"].dtype)
    past = slice(0, CURRENT_INDEX)
    obj.set("pose", torch.cat([obj["pose"][:, :, past], pose], 2))
    obj.set("valid", torch.cat([obj["valid"][:, :, past], valid], 2))
    obj.set("velocity", torch.cat([obj["velocity"][:, :, past], vel.to(obj["velocity"].dtype)], 2))
    red = seen["world", "lights", "red"]
    seen.set(("world", "lights", "red"), red[:, :, :1].expand_as(red).clone())
    return seen


def _unwrap(angle: torch.Tensor) -> torch.Tensor:
    """``np.unwrap`` along the last dim: steps of more than pi lose whole turns."""
    d = torch.diff(angle, dim=-1)
    wrapped = torch.remainder(d + torch.pi, 2 * torch.pi) - torch.pi
    wrapped = torch.where((wrapped == -torch.pi) & (d > 0), torch.full_like(d, torch.pi), wrapped)
    step = torch.where(d.abs() < torch.pi, torch.zeros_like(d), wrapped - d)
    return angle + torch.cat([torch.zeros_like(angle[..., :1]), torch.cumsum(step, -1)], -1)


@dataclass(frozen=True)
class _Paths:
    """PDM-Closed's proposal paths as NAVSIM's ``PDMPath``s (pdm_path.py:27-41), one per
    lateral offset (abstract_pdm_closed_planner.py:89-107): the
    states (x, y, heading unwrapped) [B, O, R, 3] with a valid prefix (the tail repeats the
    last state), their own arc length [B, O, R] and length [B, O], and the polylines [B * O,
    R', 2] with valid prefixes [B * O, R'] that projections onto them read (straight runs
    merged, :func:`idol_rl.sim.metrics.route_polyline`'s tolerance)."""

    states: torch.Tensor
    arc: torch.Tensor
    length: torch.Tensor
    proj: torch.Tensor
    proj_valid: torch.Tensor

    def interpolate(self, s: torch.Tensor) -> torch.Tensor:
        """``PDMPath.interpolate`` (pdm_path.py:68-87, scipy's ``interp1d`` over the states
        unwrapped at :38): [B, O, ...] progress -> [B, O, ..., 3] poses, the states
        interpolated linearly in the path's arc length (the heading too, then normalised),
        the progress clipped to [1e-5, length]."""
        b, o, r = self.arc.shape
        shape = s.shape
        s = s.reshape(b, o, -1)
        s = torch.minimum(s.clamp_min(1e-5), self.length[..., None])
        pose = _sample(self.arc.reshape(b * o, r), self.states.reshape(b * o, r, 3), s.reshape(b * o, -1))
        heading = torch.atan2(torch.sin(pose[..., 2]), torch.cos(pose[..., 2]))
        return torch.cat([pose[..., :2], heading[..., None]], -1).reshape(*shape, 3)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """``linestring.project``: [B, O, Q, 2] points -> [B, O, Q] arc length of the nearest
        point on each point's own path."""
        b, o = self.length.shape
        return route_arclength(points.reshape(b * o, -1, 2), self.proj, self.proj_valid).reshape(points.shape[:-1])


def _proposal_paths(route: torch.Tensor, valid: torch.Tensor, offsets: torch.Tensor) -> _Paths:
    """The centreline (each vertex heading along its outgoing edge, the last along its
    incoming one) and its parallels at ``offsets`` [O] m to the left: NAVSIM's
    ``parallel_discrete_path`` (pdm_geometry_utils.py:21-34) moves each state along its normal
    and keeps its heading, so an
    offset path is a polyline of its own whose length differs from the centreline's on a
    curve (by offset x the turned angle)."""
    pts, _, tangent, normal = _polyline_frames(route, valid)  # [B, R, 2]
    count = valid.long().sum(1).clamp_min(1)
    idx = torch.minimum(torch.arange(route.shape[1], device=route.device)[None], count[:, None] - 1)  # [B, R]
    heading = torch.atan2(tangent[..., 1], tangent[..., 0]).gather(1, idx)  # the tail repeats the last state
    normal = normal.gather(1, idx[..., None].expand(-1, -1, 2))
    xy = pts[:, None] + offsets[None, :, None, None] * normal[:, None]  # [B, O, R, 2]
    seg_len = torch.linalg.vector_norm(torch.diff(xy, dim=2), dim=-1)
    arc = torch.cat([torch.zeros_like(seg_len[..., :1]), torch.cumsum(seg_len, -1)], -1)  # [B, O, R]
    states = torch.cat([xy, _unwrap(heading)[:, None, :, None].expand(-1, offsets.numel(), -1, -1)], -1)
    b, o, r = arc.shape
    proj, proj_valid = simplify_polylines(xy.reshape(b * o, r, 2), valid[:, None].expand(b, o, r).reshape(b * o, r), MERGE_BLOCK, MERGE_TOLERANCE)
    return _Paths(states, arc, arc[..., -1], proj, proj_valid)


def _point_box_distance(p: torch.Tensor, centre: torch.Tensor, u: torch.Tensor, length, width) -> torch.Tensor:
    """Distance (m) of points p [..., 2] to oriented boxes (centre [..., 2], unit heading
    [..., 2]), 0 inside."""
    d = p - centre
    along = (d * u).sum(-1).abs() - length / 2
    side = (d[..., 1] * u[..., 0] - d[..., 0] * u[..., 1]).abs() - width / 2
    return torch.hypot(along.clamp_min(0.0), side.clamp_min(0.0))


def _point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance (m) of points p [..., 2] to segments a-b [..., 2]."""
    ab = b - a
    t = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)).clamp(0, 1)
    return torch.linalg.vector_norm(p - a - t[..., None] * ab, dim=-1)


def _box_corners_u(centre: torch.Tensor, u: torch.Tensor, length, width) -> torch.Tensor:
    """[..., 4, 2] corners of oriented boxes given by their unit heading u [..., 2]."""
    v = torch.stack([-u[..., 1], u[..., 0]], -1)
    sign = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=centre.dtype, device=centre.device)
    hl = torch.as_tensor(length, dtype=centre.dtype, device=centre.device)[..., None, None] / 2
    hw = torch.as_tensor(width, dtype=centre.dtype, device=centre.device)[..., None, None] / 2
    return centre[..., None, :] + sign[:, :1] * hl * u[..., None, :] + sign[:, 1:] * hw * v[..., None, :]


def _box_distance(c1: torch.Tensor, u1: torch.Tensor, l1, w1, c2: torch.Tensor, u2: torch.Tensor, l2, w2) -> torch.Tensor:
    """Distance (m) between two oriented boxes (centre [..., 2], unit heading [..., 2], length,
    width), 0 where they touch: shapely's ``Polygon.distance`` of two rectangles (apart, the
    nearest points are a corner of one and an edge of the other)."""
    l1, w1, l2, w2 = (torch.as_tensor(x, dtype=c1.dtype, device=c1.device) for x in (l1, w1, l2, w2))
    one = _point_box_distance(_box_corners_u(c1, u1, l1, w1), c2[..., None, :], u2[..., None, :], l2[..., None], w2[..., None])
    two = _point_box_distance(_box_corners_u(c2, u2, l2, w2), c1[..., None, :], u1[..., None, :], l1[..., None], w1[..., None])
    apart = torch.minimum(one.amin(-1), two.amin(-1))
    return torch.where(boxes_intersect_u(c1, u1, l1, w1, c2, u2, l2, w2), torch.zeros_like(apart), apart)


def _segment_distance(p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """Distance (m) between segments p0-p1 and q0-q1 ([..., 2]), 0 where they cross or touch
    (apart, or touching, the nearest points include an end of one of them)."""
    def side(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])

    crosses = (side(p0, p1, q0) * side(p0, p1, q1) < 0) & (side(q0, q1, p0) * side(q0, q1, p1) < 0)
    ends = torch.minimum(torch.minimum(_point_segment_distance(p0, q0, q1), _point_segment_distance(p1, q0, q1)),
                         torch.minimum(_point_segment_distance(q0, p0, p1), _point_segment_distance(q1, p0, p1)))
    return torch.where(crosses, torch.zeros_like(ends), ends)


def _box_polygon_distance(centre: torch.Tensor, u: torch.Tensor, length, width, vertices: torch.Tensor,
                          vertex_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Oriented boxes (centre [..., 2], unit heading [..., 2], length, width) against simple
    polygons (vertices [..., V, 2], valid prefix [..., V]): shapely's ``box.distance(polygon)``
    (m, 0 where they meet) and ``box.within(polygon)``, both [...]. They meet where a polygon
    edge meets the box or the box's centre is inside the polygon (the box within it); apart,
    the nearest points are a vertex of one and an edge of the other."""
    corners = _box_corners_u(centre, u, length, width)  # [..., 4, 2]
    start, end, valid = polygon_edges(vertices, vertex_valid)  # [..., V, 2]
    inf = torch.full_like(start[..., 0], float("inf"))
    to_edges = torch.where(valid[..., None, :], _point_segment_distance(corners[..., :, None, :], start[..., None, :, :], end[..., None, :, :]),
                           inf[..., None, :]).amin(-1).amin(-1)
    to_box = torch.where(vertex_valid, _point_box_distance(vertices, centre[..., None, :], u[..., None, :], length, width), inf).amin(-1)
    heading = torch.atan2(u[..., 1], u[..., 0])
    edge_meets = (segment_intersects_box(start, end, centre[..., None, :], heading[..., None], length, width) & valid).any(-1)
    inside = points_in_polygons(centre, vertices, vertex_valid)
    distance = torch.where(edge_meets | inside, torch.zeros_like(to_box), torch.minimum(to_edges, to_box))
    return distance, inside & ~edge_meets


def _polygon_centroid(vertices: torch.Tensor, vertex_valid: torch.Tensor) -> torch.Tensor:
    """[..., 2] area centroid of simple polygons (vertices [..., V, 2], valid prefix [..., V]),
    shapely's ``centroid``; taken about the first vertex, for precision."""
    start, end, valid = polygon_edges(vertices, vertex_valid)
    origin = vertices[..., :1, :]
    a, b = start - origin, end - origin
    cross = torch.where(valid, a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], torch.zeros_like(a[..., 0]))
    return origin[..., 0, :] + ((a + b) * cross[..., None]).sum(-2) / (3 * cross.sum(-1))[..., None]


def _polygons_meet_corridor(xy: torch.Tensor, arc: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, vertices: torch.Tensor,
                            vertex_valid: torch.Tensor) -> torch.Tensor:
    """[O, N] whether each of N simple polygons (vertices [N, V, 2], valid prefix [N, V]) meets
    the driving corridor of each of the O paths of one scene (as
    :func:`_project_and_meet_corridor`: the polyline cut to [``lo``, ``hi``] buffered by half
    the ego's width, square caps): within w / 2 of a cut edge, holding the polyline, or over a
    cap."""
    half = EGO_WIDTH / 2
    pa, pb, live = _corridor_pieces(xy, arc, lo, hi)  # [O, E, 2]
    start, end, valid = polygon_edges(vertices, vertex_valid)  # [N, V, 2]
    # Exact distances only for the edges whose bounding box comes within w / 2 of the polygon's.
    big = torch.finfo(vertices.dtype).max
    p_lo = torch.where(vertex_valid[..., None], vertices, torch.full_like(vertices, big)).amin(1) - half  # [N, 2]
    p_hi = torch.where(vertex_valid[..., None], vertices, torch.full_like(vertices, -big)).amax(1) + half
    near = (torch.minimum(pa, pb)[:, None] <= p_hi[None, :, None]).all(-1) & (torch.maximum(pa, pb)[:, None] >= p_lo[None, :, None]).all(-1)
    oi, ni, ei = (live[:, None] & near).nonzero(as_tuple=True)  # [K]
    d = _segment_distance(pa[oi, ei][:, None], pb[oi, ei][:, None], start[ni], end[ni])  # [K, V]
    d = torch.where(valid[ni], d, torch.full_like(d, float("inf"))).amin(-1)
    meets = torch.zeros(xy.shape[0], vertices.shape[0], dtype=torch.bool, device=xy.device)
    meets[oi[d <= half], ni[d <= half]] = True
    # A polyline wholly inside a polygon (no edge near its boundary): its first live point is.
    first = pa[torch.arange(xy.shape[0], device=xy.device), live.to(torch.uint8).argmax(1)]  # [O, 2]
    meets |= points_in_polygons(first[:, None], vertices[None], vertex_valid[None]) & live.any(1)[:, None]
    cap_c, cap_u = _corridor_caps(xy, arc, lo, hi)  # [O, 2, 2]
    cap_h = torch.atan2(cap_u[..., 1], cap_u[..., 0])
    for k in range(2):
        meets |= box_intersects_polygon(cap_c[:, None, k], cap_h[:, None, k], half, EGO_WIDTH, vertices[None], vertex_valid[None])
    return meets


def _corridor_pieces(xy: torch.Tensor, arc: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The driving corridor's polyline, the O paths of one scene (states' xy [O, R, 2], arc
    length [O, R]) cut to arc lengths [``lo``, ``hi``] [O]: each edge's cut ends (start,
    end [O, E, 2]) and whether any of it lies in the range (live [O, E])."""
    a0, a1 = arc[:, :-1], arc[:, 1:]  # [O, E]
    p0, p1 = xy[:, :-1], xy[:, 1:]
    span = (a1 - a0).clamp_min(1e-12)
    pa = p0 + ((lo[:, None] - a0) / span).clamp(0, 1)[..., None] * (p1 - p0)
    pb = p0 + ((hi[:, None] - a0) / span).clamp(0, 1)[..., None] * (p1 - p0)
    live = (a0 < hi[:, None]) & (a1 > lo[:, None]) & ((p1 - p0) ** 2).sum(-1).gt(0)
    return pa, pb, live


def _corridor_caps(xy: torch.Tensor, arc: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The square caps of the corridor of :func:`_corridor_pieces` (shapely's
    ``cap_style=square``): boxes w / 2 long and w wide beyond either end of the cut polyline,
    along its end edge; centres and unit headings [O, 2, 2] (start cap, end cap)."""
    half = EGO_WIDTH / 2
    n_r = arc.shape[1]
    centres, units = [], []
    for at, right, sign in ((lo, True, -1.0), (hi, False, 1.0)):
        k = (torch.searchsorted(arc.contiguous(), at[:, None].contiguous(), right=right)[:, 0] - 1).clamp(0, n_r - 2)  # [O]
        q0, q1 = xy[torch.arange(len(k), device=k.device), k], xy[torch.arange(len(k), device=k.device), k + 1]
        k0, k1 = arc.gather(1, k[:, None])[:, 0], arc.gather(1, k[:, None] + 1)[:, 0]
        tip = q0 + ((at - k0) / (k1 - k0).clamp_min(1e-12)).clamp(0, 1)[:, None] * (q1 - q0)
        d = (q1 - q0) / torch.linalg.vector_norm(q1 - q0, dim=-1, keepdim=True).clamp_min(1e-12)
        centres.append(tip + sign * half / 2 * d)
        units.append(d)
    return torch.stack(centres, 1), torch.stack(units, 1)


def _project_and_meet_corridor(xy: torch.Tensor, arc: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, centre: torch.Tensor,
                               u: torch.Tensor, length: torch.Tensor, width: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Q boxes (centre [Q, 2], unit heading [Q, 2], length, width [Q]) against the O paths of
    one scene (states' xy [O, R, 2], arc length [O, R]): the arc length of each box centre's
    projection onto each path (shapely's ``project``: the first nearest edge) and whether the
    box meets the path's driving corridor, its polyline from arc length ``lo`` to ``hi`` [O]
    buffered by half the ego's width with round joins and square caps (shapely's
    ``buffer(w / 2, cap_style=square)``): within w / 2 of the polyline or over a cap. Both
    [O, Q]."""
    half = EGO_WIDTH / 2
    a, b = xy[:, None, :-1], xy[:, None, 1:]  # [O, 1, E, 2]
    a0, a1 = arc[:, None, :-1], arc[:, None, 1:]  # [O, 1, E]
    ab = b - a
    seg_len2 = (ab * ab).sum(-1)
    p = centre[None, :, None]  # [1, Q, 1, 2]
    t = (((p - a) * ab).sum(-1) / seg_len2.clamp_min(1e-18)).clamp(0, 1)  # [O, Q, E]
    dist = torch.linalg.vector_norm(p - a - t[..., None] * ab, dim=-1)
    dist = torch.where(seg_len2 > 0, dist, torch.full_like(dist, float("inf")))
    nearest = dist.argmin(-1, keepdim=True)  # the first minimum, as GEOS's scan
    s = (a0.expand_as(t).gather(-1, nearest) + t.gather(-1, nearest) * (a1 - a0).expand_as(t).gather(-1, nearest))[..., 0]
    # The corridor's edges, cut to [lo, hi]: exact tests only where an edge is within the box's
    # half-diagonal plus w / 2 of its centre.
    pa_all, pb_all, live = _corridor_pieces(xy, arc, lo, hi)
    reach = torch.hypot(length, width)[None, :, None] / 2 + half
    oi, qi, ei = (live[:, None] & (dist <= reach)).nonzero(as_tuple=True)
    pa, pb = pa_all[oi, ei], pb_all[oi, ei]
    c, uu, ln, wd = centre[qi], u[qi], length[qi], width[qi]
    cross = segment_intersects_box(pa, pb, c, torch.atan2(uu[:, 1], uu[:, 0]), ln, wd)
    near = _point_segment_distance(_box_corners_u(c, uu, ln, wd), pa[:, None], pb[:, None]).amin(-1)
    near = torch.minimum(near, torch.minimum(_point_box_distance(pa, c, uu, ln, wd), _point_box_distance(pb, c, uu, ln, wd)))
    meets = torch.zeros(xy.shape[0], centre.shape[0], dtype=torch.bool, device=xy.device)
    meets[oi[cross | (near <= half)], qi[cross | (near <= half)]] = True
    cap_c, cap_u = _corridor_caps(xy, arc, lo, hi)  # [O, 2, 2]
    for k in range(2):
        meets |= boxes_intersect_u(cap_c[:, None, k], cap_u[:, None, k], half, EGO_WIDTH, centre[None], u[None], length[None], width[None])
    return s, meets


def pdm_closed_proposals(scenes: TensorDictBase, cfg: IDMConfig | None = None, dtype=torch.float64) -> torch.Tensor:
    """The PDM-Closed proposals of each scene: [B, 15, 41, 3] rear-axle poses at t = 0, 0.1,
    .., 4.0 s (path-major: centreline, -1 m, +1 m; within a path, IDM targets 0.2 .. 1.0).

    Each path is a ``PDMPath`` of its own (:func:`_proposal_paths`): the IDM progress is
    measured along it from the ego's projection onto it, and pose t is the path's state
    interpolated at the IDM progress of step t, clipped to the path (``PDMPath.interpolate``);
    pose 0 is the ego's projection, not the ego's pose (NAVSIM's ``_initialize_states``).
    The ego's progress starts at its rear axle's projection onto each path
    (pdm_generator.py:194-203). A lead is an object whose box meets the driving corridor of
    the path (:344-365: the path's vertices from the ego's progress to 5 s at the highest
    target, pdm_path.py:89-106, buffered by half the ego's width with square caps) and whose
    centre projects ahead of the ego's progress on the path (pdm_generator.py:262-278); its
    gap is the distance between its box and the ego's box at the previous state (:281-295),
    its speed the speed along its heading projected on the ego's heading (:298-302,
    :313-331); with nothing ahead the lead is the end of this path (:304-309). A red light
    is a lead on the same terms, its connector's polygon in place of a box (the polygon meets
    the corridor, its centroid projects ahead, the gap is the ego box's distance to the
    polygon), with no velocity of its own (:297-302: the lead row keeps the one the path's
    previous proposal left); the lights of t = 0 hold over the horizon (each step's 2 Hz
    state with ``cfg.leads_from_logged_future``), and one whose polygon holds the ego's box
    at t = 0 is ignored (pdm_observation.py:206-216, ``collided_track_ids``)."""
    cfg = cfg or IDMConfig()
    quirks = cfg.navsim_lead_quirks
    route = scenes["world", "route", "centerline"].to(dtype)
    rvalid = scenes["world", "route", "valid"]
    b = route.shape[0]
    device = route.device
    offsets = torch.tensor(cfg.lateral_offsets, dtype=dtype, device=device)  # [O]
    fractions = torch.tensor(cfg.speed_limit_fractions, dtype=dtype, device=device)  # [F]
    n_o, n_f = offsets.numel(), fractions.numel()
    paths = _proposal_paths(route, rvalid, offsets)
    end = paths.length  # [B, O]

    ego = scenes["world", "ego"]
    pose0 = ego["pose"].to(dtype)[:, CURRENT_INDEX]  # [B, 3]
    v_start = ego["velocity"].to(dtype)[:, CURRENT_INDEX, 0]  # rear-axle body vx, as NAVSIM's
    if not quirks:
        v_start = v_start.clamp_min(0.0)
    s0 = paths.project(pose0[:, None, None, :2].expand(b, n_o, 1, 2))[..., 0]  # [B, O] on each path
    # Speed limit at the ego's place along the route.
    limits = scenes["world", "route", "speed_limit"].to(dtype)
    centre_path = list(cfg.lateral_offsets).index(0.0) if 0.0 in cfg.lateral_offsets else 0
    arc_c = paths.arc[:, centre_path]
    near = torch.searchsorted(arc_c.contiguous(), s0[:, centre_path, None].contiguous()).clamp(0, arc_c.shape[1] - 1)[:, 0]
    limit = limits.gather(1, near[:, None])[:, 0]
    limit = torch.where(limit > 0, limit, torch.full_like(limit, cfg.fallback_target_velocity))
    target_v = (fractions[None] * limit[:, None])[:, None, :].expand(b, n_o, n_f)  # [B, O, F]
    # The driving corridor (NAVSIM's _get_driving_corridor): the path from the ego over max
    # target speed x horizon, buffered by half the ego's width with square caps. PDMPath's
    # substring keeps the path's vertices in that range (when two or more are): it starts at
    # the first vertex past the ego and ends at the last one before the reach.
    reach = torch.minimum(s0 + (fractions.max() * limit * cfg.corridor_horizon)[:, None], end)  # [B, O]
    inside = (paths.arc >= s0[..., None]) & (paths.arc <= reach[..., None])  # [B, O, R]
    big = torch.full_like(paths.arc, float("inf"))
    lo_v = torch.where(inside, paths.arc, big).amin(-1)
    hi_v = torch.where(inside, paths.arc, -big).amax(-1)
    snapped = inside.sum(-1) > 1  # arc lengths repeat on the padded tail: the count is of states
    corridor_lo = torch.where(snapped, lo_v, s0)  # [B, O]
    corridor_hi = torch.where(snapped, hi_v, reach)

    # Obstacles: objects (forecast from t = 0, or their logged future) and red on-route lights.
    obj = scenes["world", "objects"]
    steps = cfg.steps
    update_rate = 2 if quirks else 1
    o_size = obj["size"].to(dtype)
    if cfg.leads_from_logged_future:
        sl = slice(CURRENT_INDEX, CURRENT_INDEX + steps + 1)
        o_pose = obj["pose"].to(dtype)[:, :, sl]  # [B, M, T, 3]
        o_valid = obj["valid"][:, :, sl]
        o_vel = obj["velocity"].to(dtype)[:, :, sl]
        o_speed = torch.linalg.vector_norm(o_vel, dim=-1) * obj["is_agent"][:, :, None].to(dtype)
    else:
        o_pose, o_valid, o_vel = _constant_velocity_forecast(scenes, pose0, steps, cfg, dtype)
        o_speed = torch.linalg.vector_norm(o_vel, dim=-1)  # 0 for static objects
    m = o_pose.shape[1]
    lead_steps = list(range(update_rate, steps + 1, update_rate))  # the steps whose lead row is computed
    if m:
        # The objects at the lead steps only, against every path: per scene, the valid
        # samples only (padding is most of M).
        n_u = len(lead_steps)
        u_pose = o_pose[:, :, lead_steps]  # [B, M, U, 3]
        u_valid = o_valid[:, :, lead_steps]
        u_dir = torch.stack([torch.cos(u_pose[..., 2]), torch.sin(u_pose[..., 2])], -1)  # [B, M, U, 2]
        u_xy = u_pose[..., :2]
        s_obj = torch.zeros(b, n_o, m, n_u, dtype=dtype, device=device)
        in_corridor = torch.zeros(b, n_o, m, n_u, dtype=torch.bool, device=device)
        length, width = o_size[..., None, 0].expand(-1, -1, n_u), o_size[..., None, 1].expand(-1, -1, n_u)
        for i in range(b):
            sel = u_valid[i]
            if bool(sel.any()):
                s_obj[i][:, sel], in_corridor[i][:, sel] = _project_and_meet_corridor(
                    paths.states[i, ..., :2], paths.arc[i], corridor_lo[i], corridor_hi[i], u_xy[i][sel], u_dir[i][sel], length[i][sel], width[i][sel])
        u_speed = o_speed[:, :, lead_steps]
    # Red lights (NAVSIM's PDMObservation): each valid on-route light red in the 2 Hz state a
    # step reads (t = 0's held over the horizon, NAVSIM's planner input; each step's with
    # leads_from_logged_future) is its connector's polygon; N such lights over the batch.
    lights = scenes["world", "lights"]
    light_idx = torch.arange(steps + 1, device=device) // 5 if cfg.leads_from_logged_future else torch.zeros(steps + 1, dtype=torch.long, device=device)
    usable = lights["valid"] & lights["on_route"] & (lights["vertex_valid"].long().sum(-1) >= 3)  # [B, C]
    red = lights["red"][:, :, light_idx] & usable[..., None]  # [B, C, T]
    li_b, li_c = red.any(-1).nonzero(as_tuple=True)  # [N]
    n_l = li_b.numel()
    if n_l:
        l_verts = lights["polygon"].to(dtype)[li_b, li_c]  # [N, V, 2]
        l_vv = lights["vertex_valid"][li_b, li_c]
        l_red = red[li_b, li_c]  # [N, T]
        # collided_track_ids (pdm_observation.py update): a light red at t = 0 whose polygon
        # holds the ego's footprint at t = 0 (touching it is not enough) is hidden for the
        # whole horizon.
        u0 = torch.stack([torch.cos(pose0[:, 2]), torch.sin(pose0[:, 2])], -1)
        _, l_holds_ego = _box_polygon_distance(box_centre(pose0)[li_b], u0[li_b], EGO_LENGTH, EGO_WIDTH, l_verts, l_vv)
        l_holds_ego &= l_red[:, 0]
        # The centroid's progress along each path, and whether the polygon meets its corridor.
        row = (li_b[:, None] * n_o + torch.arange(n_o, device=device)).reshape(-1)  # [N * O]
        centroid = _polygon_centroid(l_verts, l_vv)  # [N, 2]
        l_prog = route_arclength(centroid.repeat_interleave(n_o, 0)[:, None], paths.proj[row], paths.proj_valid[row]).reshape(n_l, n_o)
        l_meets = torch.zeros(n_l, n_o, dtype=torch.bool, device=device)
        for i in li_b.unique().tolist():
            sel = li_b == i
            l_meets[sel] = _polygons_meet_corridor(paths.states[i, ..., :2], paths.arc[i], corridor_lo[i], corridor_hi[i], l_verts[sel], l_vv[sel]).T
        l_lead = l_meets & ~l_holds_ego[:, None]  # [N, O]
        # Only the lights that can lead on some path are measured at every lead step.
        keep = l_lead.any(1)
        li_b, l_verts, l_vv, l_red, l_prog, l_lead = (x[keep] for x in (li_b, l_verts, l_vv, l_red, l_prog, l_lead))
        n_l = li_b.numel()

    def leading_agents(ti: int, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """NAVSIM's lead row at step ``ti`` for egos at progress ``s`` [B, O, F] (step ti - 1):
        (progress, velocity, rear length), each [B, O, F]."""
        dist = torch.full_like(s, float("inf"))  # ego box -> nearest obstacle ahead
        v_lead = torch.zeros_like(s)
        light = torch.zeros_like(s, dtype=torch.bool)
        ego_pose = paths.interpolate(s)  # [B, O, F, 3] the state at ti - 1
        ego_dir = torch.stack([torch.cos(ego_pose[..., 2]), torch.sin(ego_pose[..., 2])], -1)
        centre = ego_pose[..., :2] + EGO_REAR_AXLE_TO_CENTER * ego_dir
        if m:
            k = lead_steps.index(ti)
            ahead = in_corridor[..., k, None] & (s_obj[..., k, None] > s[:, :, None])  # centre ahead [B, O, M, F]
            gap = _box_distance(centre[:, :, None], ego_dir[:, :, None], EGO_LENGTH, EGO_WIDTH,
                                u_xy[:, None, :, k, None], u_dir[:, None, :, k, None],
                                o_size[:, None, :, 0, None], o_size[:, None, :, 1, None])  # [B, O, M, F]
            gap = torch.where(ahead, gap, torch.full_like(gap, float("inf")))
            dist, arg = gap.min(2)
            cos = (u_dir[:, None, :, k, None] * ego_dir[:, :, None]).sum(-1)  # [B, O, M, F]
            v_along = u_speed[:, None, :, k, None] * cos
            v_lead = torch.gather(v_along, 2, arg[:, :, None])[:, :, 0]
        if n_l:
            # A red light leads as an object does (pdm_generator.py:262-295): its polygon meets
            # the corridor, its centroid projects ahead of the ego's progress, the gap is the
            # ego box's distance to the polygon (0 once they overlap); it has no velocity.
            ahead = (l_lead & l_red[:, ti, None])[..., None] & (l_prog[..., None] > s[li_b])  # [N, O, F]
            ni, oi, fi = ahead.nonzero(as_tuple=True)
            d_l = torch.full(ahead.shape, float("inf"), dtype=dtype, device=device)
            d_l[ni, oi, fi] = _box_polygon_distance(centre[li_b[ni], oi, fi], ego_dir[li_b[ni], oi, fi], EGO_LENGTH, EGO_WIDTH, l_verts[ni], l_vv[ni])[0]
            stop_d = torch.full_like(s, float("inf")).scatter_reduce_(0, li_b[:, None, None].expand_as(d_l), d_l, "amin")  # nearest light per scene
            light = stop_d < dist  # ties go to the objects, which come first in NAVSIM's occupancy map
            dist = torch.where(light, stop_d, dist)
        found = torch.isfinite(dist)
        if not quirks:
            progress = torch.where(found, s + dist, torch.full_like(s, 1e9))  # nothing ahead: free road
            return progress, torch.where(found & ~light, v_lead, torch.zeros_like(v_lead)), torch.zeros_like(s)
        progress = torch.where(found, s + dist, end[..., None].expand_as(s))  # nothing ahead: the path's end
        nan = torch.full_like(s, float("nan"))
        velocity = _carry_over(torch.where(found & ~light, v_lead, nan))
        rear = _carry_over(torch.where(found, nan, torch.full_like(s, EGO_LENGTH / 2)))
        return progress, velocity, rear

    s = s0[:, :, None].expand(b, n_o, n_f).clone()
    v = v_start[:, None, None].expand(b, n_o, n_f).clone()
    progress = [s]
    # NAVSIM's _leading_agent_array at step 0: zeros, never filled (read at step 1 when held).
    lead_s, lead_v, lead_rear = torch.zeros_like(s), torch.zeros_like(s), torch.zeros_like(s)
    for ti in range(1, steps + 1):  # NAVSIM's time_idx: from the state at ti - 1 to ti
        if ti % update_rate == 0:
            lead_s, lead_v, lead_rear = leading_agents(ti, s)
        acc = idm_acceleration(v, target_v.clamp_min(1e-6), lead_s - s - lead_rear, lead_v, min_gap=cfg.min_gap_to_lead_agent,
                               headway=cfg.headway_time, accel_max=cfg.accel_max, decel_max=cfg.decel_max, exponent=cfg.exponent)
        s = s + cfg.dt * v
        v = v + cfg.dt * acc
        if not quirks:
            v = v.clamp_min(0.0)
        progress.append(s)
    prog = torch.stack(progress, -1)  # [B, O, F, 41]
    return paths.interpolate(prog).reshape(b, n_o * n_f, steps + 1, 3)


def plan_poses(states: torch.Tensor) -> torch.Tensor:
    """[..., 41, 3] poses at t = 0 .. 4.0 s (0.1 s) -> [..., 8, 3] the plan's poses at 0.5 .. 4.0 s."""
    return states[..., PLAN_STRIDE::PLAN_STRIDE, :][..., :PLAN_STEPS, :]
