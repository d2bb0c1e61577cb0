"""One scene of the embedded world: build a highway-env road, populate it, simulate it at
10 Hz and export the log and the map in the ego's current rear-axle frame.

``simulate_scene(seed, family, split, config)`` is a pure function of its arguments: the
same arguments give bit-identical arrays.
"""

from __future__ import annotations

import logging
import math
import weakref
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import Road

from idol_rl.data import keys as K
from idol_rl.data.keys import DrivingCommand, Family, LaneKind, ObjectClass, Split
from idol_rl.worlds.highway.road import FastRoad
from idol_rl.worlds.highway.roads import RoadLayout, build_layout, lane_indices
from idol_rl.worlds.highway.traffic import (
    RED,
    Cyclist,
    Driver,
    ExpertDriver,
    Pedestrian,
    SceneObject,
    SignalPlan,
    World,
)

WORLD_VERSION = "highway-1"

# highway-env warns each time a vehicle that missed its exit re-plans around a roundabout;
# that is ordinary traffic here, not a problem worth a log line per step.
logging.getLogger("highway_env.road.road").setLevel(logging.ERROR)


@dataclass(frozen=True)
class SceneConfig:
    """Sizes of the exported arrays and of the map crop (all in the current ego frame)."""

    max_objects: int = 32
    max_lane_segments: int = 256
    segment_points: int = 41  # 20 m pieces at 0.5 m
    point_spacing: float = 0.5
    max_areas: int = 24
    area_vertices: int = 64
    max_lights: int = 12
    route_points: int = 640  # 320 m at 0.5 m
    route_behind: float = 30.0
    map_behind: float = 60.0
    map_ahead: float = 200.0
    map_side: float = 100.0
    warmup_s: float = 2.0
    #: the hard split's event probabilities are multiplied by this
    hard_event_scale: float = 2.0


DEFAULT_CONFIG = SceneConfig()


# Traffic density per family: vehicles per metre of spawn lane.
DENSITY = {
    Family.HIGHWAY_DENSE: 1 / 24.0,
    Family.HIGHWAY_SPARSE: 1 / 110.0,
    Family.MERGE: 1 / 35.0,
    Family.INTERSECTION: 1 / 28.0,
    Family.ROUNDABOUT: 1 / 30.0,
    Family.CURVED: 1 / 45.0,
}


class SceneGenerationError(RuntimeError):
    """A scene could not be built with the given seed (the generator retries with a derived seed)."""


# ----------------------------------------------------------------------------------------
# population
# ----------------------------------------------------------------------------------------
def _clear(positions: list[np.ndarray], p: np.ndarray, gap: float) -> bool:
    return all(np.linalg.norm(p - q) >= gap for q in positions)


def _populate(road: Road, layout: RoadLayout, rng: np.random.Generator, split: Split, cfg: SceneConfig):
    family = layout.family
    hard = split == Split.HARD
    scale = cfg.hard_event_scale if hard else 1.0
    net = road.network
    # --- the ego ---------------------------------------------------------------------
    lane_index, (s_lo, s_hi) = layout.ego_starts[int(rng.integers(len(layout.ego_starts)))]
    lane = net.get_lane(lane_index)
    s0 = float(rng.uniform(s_lo, min(s_hi, lane.length)))
    standstill = rng.random() < 0.08
    limit = lane.speed_limit or 20.0
    v0 = 0.0 if standstill else float(limit * rng.uniform(0.6, 1.0))
    ego = ExpertDriver(road, lane.position(s0, 0.0), lane.heading_at(s0), v0,
                       target_speed=float(limit * rng.uniform(0.85, 1.0)))
    ego.randomize_behavior()
    if layout.destinations:
        here = lane_index[0]
        choices = [d for d in layout.destinations if not d.endswith(here[-1:]) or family != Family.INTERSECTION]
        ego.plan_route_to(choices[int(rng.integers(len(choices)))])
    road.vehicles.append(ego)
    placed = [ego.position.copy()]
    # --- static objects and events ---------------------------------------------------
    objects: list[SceneObject] = []
    ego_s_at_t0 = s0 + v0 * (cfg.warmup_s + K.PAST_S)
    blocked: list[tuple[tuple, float, float]] = []  # (lane, s range) where traffic must not spawn
    if family in (Family.HIGHWAY_DENSE, Family.HIGHWAY_SPARSE):
        lanes = len(net.graph["0"]["1"])
        w = StraightLane.DEFAULT_WIDTH
        if rng.random() < 0.25 * scale:  # lane closure: cone taper, then barriers
            k = int(rng.integers(lanes))
            closed = ("0", "1", k)
            cl = net.get_lane(closed)
            sc = ego_s_at_t0 + float(rng.uniform(25.0, 140.0))
            side = -1.0 if k == 0 else 1.0  # taper from the outer edge of the closed lane
            for i in range(4):
                lat = side * (w / 2 - 0.3) * (1.0 - i / 3.0)
                objects.append(SceneObject(road, cl.position(sc + 6.0 * i, lat), 0.0, ObjectClass.TRAFFIC_CONE, 0.4, 0.4, 0.7))
            for i in range(3):
                objects.append(SceneObject(road, cl.position(sc + 24.0 + 5.0 * i, 0.0), 0.0, ObjectClass.BARRIER, 4.0, 0.6, 1.0))
            blocked.append((closed, sc - 60.0, sc + 50.0))
            if layout.shoulders:
                sh_lane = net.get_lane(layout.shoulders[0][0])
                objects.append(SceneObject(road, sh_lane.position(sc - 40.0, w / 2 + 1.5), 0.0, ObjectClass.CZONE_SIGN, 0.6, 0.6, 1.8))
        if layout.shoulders and rng.random() < 0.3 * scale:  # parked vehicles on the shoulder
            sh_lane = net.get_lane(layout.shoulders[0][0])
            sp = ego_s_at_t0 + float(rng.uniform(-20.0, 120.0))
            for i in range(int(rng.integers(1, 3))):
                objects.append(SceneObject(road, sh_lane.position(sp + 9.0 * i, w / 2 + 1.5), 0.0, ObjectClass.VEHICLE,
                                           float(rng.uniform(4.2, 5.0)), 1.9, 1.6))
        if layout.shoulders and rng.random() < 0.15 * scale:  # debris on the shoulder
            sh_lane = net.get_lane(layout.shoulders[0][0])
            objects.append(SceneObject(road, sh_lane.position(ego_s_at_t0 + float(rng.uniform(10.0, 120.0)), w / 2 + 1.2), 0.0,
                                       ObjectClass.GENERIC_OBJECT, 0.8, 0.8, 0.4))
    if family == Family.MERGE:  # the ramp ends at a barrier, as in highway-env's merge-v0
        ramp = net.get_lane(("b", "c", 2))
        objects.append(SceneObject(road, ramp.position(ramp.length, 0.0), ramp.heading_at(ramp.length),
                                   ObjectClass.BARRIER, 2.0, 2.0, 1.0))
    # pedestrians at crosswalks
    w = AbstractLane.DEFAULT_WIDTH
    for cw_lane, s_cw, widths in layout.crosswalks:
        p_ped = (0.5 if family == Family.INTERSECTION else 0.35) * scale
        if rng.random() >= p_ped:
            continue
        cl = net.get_lane(cw_lane)
        for _ in range(int(rng.integers(1, 3))):
            near = cl.width_at(s_cw) / 2 + 1.5
            far = -(widths - 0.5) * w - 1.5
            a, b = (near, far) if rng.random() < 0.5 else (far, near)
            jitter = float(rng.uniform(-0.5, 0.5))
            start = cl.position(s_cw + jitter, a)
            end = cl.position(s_cw + jitter, b)
            ped = Pedestrian(road, start, end, float(rng.uniform(1.1, 1.6)),
                             wait_for_walk_signal=family == Family.INTERSECTION,
                             delay=float(rng.uniform(0.0, 6.0)))
            objects.append(ped)
    if family == Family.INTERSECTION and rng.random() < 0.3:  # a bin at a street corner (off-road)
        c = 11.0 + 2.5
        sx, sy = (1 if rng.random() < 0.5 else -1), (1 if rng.random() < 0.5 else -1)
        objects.append(SceneObject(road, np.array([sx * c, sy * c]), 0.0, ObjectClass.GENERIC_OBJECT, 0.7, 0.7, 1.1))
    road.objects.extend(objects)
    for o in objects:
        placed.append(o.position.copy())
    # --- traffic ---------------------------------------------------------------------
    density = DENSITY[family] * (1.5 if hard else 1.0)
    cyclist_p = 0.1 if family in (Family.INTERSECTION, Family.CURVED, Family.ROUNDABOUT) else 0.0
    for index, (lo, hi) in layout.spawn_lanes:
        lane = net.get_lane(index)
        hi = min(hi, lane.length)
        if hi <= lo:
            continue
        n = int(rng.poisson(density * (hi - lo)))
        for s in np.sort(rng.uniform(lo, hi, size=n)):
            if any(index == b and b0 <= s <= b1 for b, b0, b1 in blocked):
                continue
            p = lane.position(float(s), 0.0)
            lim = lane.speed_limit or 20.0
            speed = float(lim * rng.uniform(0.5, 0.95))
            if not _clear(placed, p, 9.0 + 0.6 * speed):
                continue
            if rng.random() < cyclist_p:
                veh = Cyclist(road, p, lane.heading_at(float(s)), min(speed, 5.0), target_speed=float(rng.uniform(4.0, 6.0)))
            else:
                truck = family in (Family.HIGHWAY_DENSE, Family.HIGHWAY_SPARSE) and rng.random() < 0.08
                length = float(rng.uniform(9.0, 12.0) if truck else rng.uniform(4.2, 5.2))
                width = float(2.5 if truck else rng.uniform(1.8, 2.1))
                veh = Driver(road, p, lane.heading_at(float(s)), speed, target_speed=float(lim * rng.uniform(0.8, 1.05)),
                             length=length, width=width)
                veh.height = 3.6 if truck else float(rng.uniform(1.4, 1.9))
            veh.randomize_behavior()
            if layout.destinations:
                veh.plan_route_to(layout.destinations[int(rng.integers(len(layout.destinations)))])
            road.vehicles.append(veh)
            placed.append(p.copy())
    return ego, objects


# ----------------------------------------------------------------------------------------
# export helpers
# ----------------------------------------------------------------------------------------
class Frame:
    """World -> current rear-axle frame."""

    def __init__(self, origin: np.ndarray, heading: float):
        self.origin = np.asarray(origin, np.float64)
        self.heading = float(heading)
        c, s = math.cos(heading), math.sin(heading)
        self.rot = np.array([[c, s], [-s, c]])  # rows: ego x and y axes in world coordinates

    def points(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, np.float64) - self.origin) @ self.rot.T

    def vectors(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, np.float64) @ self.rot.T

    def angles(self, h: np.ndarray) -> np.ndarray:
        return np.arctan2(np.sin(np.asarray(h) - self.heading), np.cos(np.asarray(h) - self.heading))


#: lane -> {(spacing, s_from, s_to): read-only centreline samples}. Lanes never change, and
#: an export samples each lane up to twice (route and lane lists) while the closed loop
#: exports the same world every step; sampling is one highway-env call per point.
_LANE_POINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _lane_points(lane: AbstractLane, spacing: float, s_from: float = 0.0, s_to: float | None = None) -> np.ndarray:
    """World-frame centreline points of a lane every ``spacing`` m (read-only array)."""
    s_to = lane.length if s_to is None else s_to
    cached = _LANE_POINTS.setdefault(lane, {})
    key = (float(spacing), float(s_from), float(s_to))
    if key not in cached:
        n = max(int(math.ceil((s_to - s_from) / spacing)), 1)
        s = np.linspace(s_from, s_to, n + 1)
        pts = np.array([lane.position(float(x), 0.0) for x in s])
        pts.flags.writeable = False
        cached[key] = pts
    return cached[key]


def _corridor_polygon(lane: AbstractLane, spacing: float = 1.0) -> np.ndarray:
    """Counter-clockwise polygon of a lane corridor: right edge forward, left edge back."""
    n = max(int(math.ceil(lane.length / spacing)), 1)
    s = np.linspace(0.0, lane.length, n + 1)
    half = [lane.width_at(float(x)) / 2 for x in s]
    # highway-env's lateral axis points to the right of the driving direction (y down in its
    # screen frame): lateral +w/2 is the right edge in a left-handed view; orientation is
    # fixed below by the signed area.
    right = np.array([lane.position(float(x), h) for x, h in zip(s, half, strict=True)])
    left = np.array([lane.position(float(x), -h) for x, h in zip(s, half, strict=True)])
    poly = np.concatenate([right, left[::-1]])
    return _ccw(poly)


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return poly if area >= 0 else poly[::-1].copy()


def _resample_polygon(poly: np.ndarray, max_vertices: int) -> np.ndarray:
    if len(poly) <= max_vertices:
        return poly
    idx = np.linspace(0, len(poly) - 1, max_vertices).round().astype(int)
    return poly[np.unique(idx)]


def _route_lanes(net, targets_before: list[tuple], current: tuple, route: list, length: float) -> list[tuple]:
    """Lane sequence of the ego's route: the lane it followed before, the lane it follows at
    t = 0 (highway-env's target lane, which does not flicker between overlapping connectors)
    and the lanes its route plan takes next."""
    seq = []
    for index in reversed(targets_before):
        if index[:2] != current[:2]:
            seq.append(index)
            break
    seq.append(current)
    route = list(route)
    total = net.get_lane(current).length
    while total < length and len(seq) < 40:
        last = net.get_lane(seq[-1])
        try:
            nxt = net.next_lane(seq[-1], route=route, position=last.position(last.length, 0.0),
                                np_random=np.random.default_rng(0))
        except (KeyError, IndexError, ValueError):
            break
        if nxt is None or nxt[:2] == seq[-1][:2]:
            break
        turn = net.get_lane(nxt).heading_at(0.0) - last.heading_at(last.length)
        if abs(math.atan2(math.sin(turn), math.cos(turn))) > 2.0:
            break  # the graph continues into the opposite lane at a dead end: the route ends here
        seq.append(nxt)
        total += net.get_lane(nxt).length
    return seq


def _command(route_xy: np.ndarray, family: Family) -> DrivingCommand:
    """Driving command from the route ahead: the heading change over the next stretch."""
    if len(route_xy) < 4:
        return DrivingCommand.UNKNOWN
    d = np.linalg.norm(np.diff(route_xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(d)])
    i0 = int(np.argmin(np.linalg.norm(route_xy, axis=1)))
    look = 100.0 if family in (Family.INTERSECTION, Family.ROUNDABOUT) else 50.0
    i1 = int(np.searchsorted(arc, arc[i0] + look))
    i1 = min(i1, len(route_xy) - 1)
    if i1 - i0 < 3:
        return DrivingCommand.UNKNOWN

    def heading(i):
        j = min(i + 2, len(route_xy) - 1)
        k = max(j - 4, 0)
        v = route_xy[j] - route_xy[k]
        return math.atan2(v[1], v[0])

    dh = math.atan2(math.sin(heading(i1) - heading(i0)), math.cos(heading(i1) - heading(i0)))
    if dh > 0.5:
        return DrivingCommand.LEFT
    if dh < -0.5:
        return DrivingCommand.RIGHT
    return DrivingCommand.STRAIGHT


# ----------------------------------------------------------------------------------------
# the scene
# ----------------------------------------------------------------------------------------
def simulate_scene(seed: int, family: Family, split: Split, cfg: SceneConfig = DEFAULT_CONFIG) -> dict[str, np.ndarray]:
    """Simulate one scene and return its arrays, keyed by dotted contract names."""
    return simulate_scene_with_context(seed, family, split, cfg)[0]


@dataclass
class SceneContext:
    """What a scene was exported from: the highway-env road and the world -> ego transform."""

    road: Road
    layout: RoadLayout
    frame: Frame


class LiveWorld:
    """A populated highway-env world that can be stepped at 10 Hz (the scene generator and
    the closed-loop environment both drive one)."""

    def __init__(self, seed: int, family: Family, split: Split, cfg: SceneConfig = DEFAULT_CONFIG):
        rng = np.random.default_rng(seed)
        self.seed, self.family, self.split, self.cfg = int(seed), Family(family), Split(split), cfg
        self.layout = build_layout(self.family, rng)
        self.road = FastRoad(network=self.layout.network, np_random=np.random.default_rng(rng.integers(2**63)),
                             neighbour_vehicles_connected_lanes=True)
        self.plan = None
        if self.layout.signals:
            self.plan = SignalPlan(num_phases=len({s.phase for s in self.layout.signals}))
            self.plan.offset = float(rng.uniform(0.0, self.plan.cycle))
        self.world = World(self.layout, self.plan)
        self.ego, self.objects = _populate(self.road, self.layout, rng, self.split, cfg)
        for v in self.road.vehicles:
            v.world = self.world
        self.entities = list(self.road.vehicles) + list(self.objects)
        self.k = 0  # simulation steps taken

    @property
    def time(self) -> float:
        return self.k * K.DT

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre positions [n, 2], headings [n] and velocities [n, 2] of every entity (ego first)."""
        pos = np.array([e.position for e in self.entities], dtype=np.float64)
        head = np.array([e.heading for e in self.entities], dtype=np.float64)
        vel = np.array([e.velocity for e in self.entities], dtype=np.float64)
        return pos, head, vel

    def advance(self) -> None:
        """One 0.1 s step of every driver, pedestrian and signal."""
        self.world.time = self.time
        self.road.act()
        self.road.step(K.DT)
        for o in self.objects:
            o.advance(self.world, K.DT)
        self.k += 1


def simulate_scene_with_context(seed: int, family: Family, split: Split, cfg: SceneConfig = DEFAULT_CONFIG
                                ) -> tuple[dict[str, np.ndarray], SceneContext]:
    """:func:`simulate_scene`, also returning the road and frame (tests compare the export
    with highway-env's own lane geometry)."""
    live = LiveWorld(seed, family, split, cfg)
    warm = int(round(cfg.warmup_s / K.DT))
    steps = warm + K.NUM_LOG
    n = len(live.entities)
    pos = np.zeros((n, K.NUM_LOG, 2))
    head = np.zeros((n, K.NUM_LOG))
    vel = np.zeros((n, K.NUM_LOG, 2))
    targets: list[tuple] = []  # the ego's followed lane at every simulation step
    route_at_t0: list = []
    ego_crashed = False
    for k in range(steps):
        if k >= warm:
            j = k - warm
            pos[:, j], head[:, j], vel[:, j] = live.state()
            if j == K.CURRENT_INDEX:
                route_at_t0 = list(live.ego.route or [])
            ego_crashed |= bool(live.ego.crashed)
        if k <= warm + K.CURRENT_INDEX:
            targets.append(live.ego.target_lane_index)
        if k == steps - 1:
            break
        live.advance()
    t0_time = (warm + K.CURRENT_INDEX) * K.DT
    return export_scene(live, pos, head, vel, targets, route_at_t0, t0_time, ego_crashed)


def export_scene(live: LiveWorld, pos: np.ndarray, head: np.ndarray, vel: np.ndarray, targets: list[tuple],
                 route_at_t0: list, t0_time: float, ego_crashed: bool = False
                 ) -> tuple[dict[str, np.ndarray], SceneContext]:
    """The scene arrays of a log (entities x NUM_LOG samples, ego first, t = 0 at
    CURRENT_INDEX) of ``live``'s world, in the ego's rear-axle frame at t = 0."""
    seed, family, split, cfg = live.seed, live.family, live.split, live.cfg
    road, layout, plan, entities = live.road, live.layout, live.plan, live.entities
    dt = K.DT
    n = len(entities)
    # --- ego frame at t = 0 -------------------------------------------------------------
    ego_head = np.unwrap(head[0])
    rear = pos[0] - K.EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(ego_head), np.sin(ego_head)], -1)  # [T, 2]
    c = K.CURRENT_INDEX
    frame = Frame(rear[c], float(ego_head[c]))
    ego_xy = frame.points(rear)
    ego_h = ego_head - ego_head[c]
    v_world = np.gradient(rear, dt, axis=0)  # [T, 2]
    a_world = np.gradient(v_world, dt, axis=0)
    cos, sin = np.cos(ego_head), np.sin(ego_head)

    def body(v):
        return np.stack([cos * v[:, 0] + sin * v[:, 1], -sin * v[:, 0] + cos * v[:, 1]], -1)

    ego_v, ego_a = body(v_world), body(a_world)
    yaw_rate = np.gradient(ego_head, dt)
    speed = ego_v[:, 0]
    steer = np.where(np.abs(speed) > 0.5, np.arctan(yaw_rate * K.EGO_WHEELBASE / np.where(np.abs(speed) > 0.5, speed, 1.0)), 0.0)

    # --- objects -------------------------------------------------------------------------
    others = list(range(1, n))
    ego_centre = pos[0]
    dmin = [float(np.min(np.linalg.norm(pos[e] - ego_centre, axis=-1))) for e in others]
    keep = [others[i] for i in np.argsort(dmin, kind="stable")[: cfg.max_objects]]
    M = cfg.max_objects
    o_pose = np.zeros((M, K.NUM_LOG, 3))
    o_vel = np.zeros((M, K.NUM_LOG, 2))
    o_size = np.zeros((M, 3))
    o_cls = np.zeros(M, np.int64)
    o_agent = np.zeros(M, bool)
    o_valid = np.zeros((M, K.NUM_LOG), bool)
    for m, e in enumerate(keep):
        ent = entities[e]
        o_pose[m, :, :2] = frame.points(pos[e])
        o_pose[m, :, 2] = frame.angles(head[e])
        o_vel[m] = frame.vectors(vel[e])
        o_size[m] = (ent.LENGTH, ent.WIDTH, getattr(ent, "height", 1.6))
        cls = getattr(ent, "object_class", ObjectClass.VEHICLE)
        o_cls[m] = int(cls)
        o_agent[m] = isinstance(ent, Driver) or (isinstance(ent, SceneObject) and ent.is_agent)
        o_valid[m] = True

    # --- route ---------------------------------------------------------------------------
    net = road.network
    seq = _route_lanes(net, targets[:-1], targets[-1], route_at_t0, cfg.route_points * cfg.point_spacing + 100.0)
    pieces, limits = [], []
    for n_piece, index in enumerate(seq):
        lane = net.get_lane(index)
        pts = _lane_points(lane, cfg.point_spacing)[(1 if n_piece else 0):]
        pieces.append(pts)
        limits.append(np.full(len(pts), lane.speed_limit or 20.0))
    route_world = np.concatenate(pieces)
    route_limit = np.concatenate(limits)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route_world, axis=0), axis=1))])
    here = int(np.argmin(np.linalg.norm(route_world - rear[c], axis=1)))
    first = int(np.searchsorted(arc, arc[here] - cfg.route_behind))
    route_world = route_world[first: first + cfg.route_points]
    route_limit = route_limit[first: first + cfg.route_points]
    route_xy = frame.points(route_world)
    R = cfg.route_points
    r_xy = np.zeros((R, 2))
    r_valid = np.zeros(R, bool)
    r_limit = np.zeros(R)
    r_xy[: len(route_xy)] = route_xy
    r_valid[: len(route_xy)] = True
    r_limit[: len(route_xy)] = route_limit
    route_edges = {i[:2] for i in seq}

    # --- lanes ---------------------------------------------------------------------------
    S, P = cfg.max_lane_segments, cfg.segment_points
    seg_xy = np.zeros((S, P, 2))
    seg_pv = np.zeros((S, P), bool)
    seg_w = np.zeros(S)
    seg_id = np.full(S, -1, np.int64)
    seg_kind = np.zeros(S, np.int64)
    seg_route = np.zeros(S, bool)
    seg_limit = np.zeros(S)
    seg_valid = np.zeros(S, bool)
    n_seg = 0
    for lane_id, index in enumerate(lane_indices(net)):
        lane = net.get_lane(index)
        world_pts = _lane_points(lane, cfg.point_spacing)
        # continue one point into the lane's only successor: the joint becomes an interior
        # point (round join), so a kink between two lanes leaves no gap in the corridor
        nexts = [(index[1], n, index[2]) for n, ls in net.graph.get(index[1], {}).items() if index[2] < len(ls)]
        if len(nexts) == 1 and len(world_pts) >= 2:
            succ = net.get_lane(nexts[0])
            extra = succ.position(min(cfg.point_spacing, succ.length), 0.0)
            last_dir = world_pts[-1] - world_pts[-2]
            step = extra - world_pts[-1]
            cos_turn = float(np.dot(last_dir, step) / max(np.linalg.norm(last_dir) * np.linalg.norm(step), 1e-9))
            # only a smooth continuation (< 30 deg): a successor that starts behind or beside
            # the lane's end would make the polyline double back
            if np.linalg.norm(step) > 1e-3 and cos_turn > math.cos(math.radians(30.0)):
                world_pts = np.concatenate([world_pts, extra[None]])
        pts = frame.points(world_pts)
        inside = (pts[:, 0] > -cfg.map_behind) & (pts[:, 0] < cfg.map_ahead) & (np.abs(pts[:, 1]) < cfg.map_side)
        # contiguous runs of points inside the crop
        edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            a, b = max(a - 1, 0), min(b + 1, len(pts))  # keep one point beyond the crop on each side
            if b - a < 2:
                continue
            start = a
            while start < b - 1:
                stop = min(start + P, b)
                if n_seg >= S:
                    raise SceneGenerationError(f"more than max_lane_segments={S} lane segments in the map crop")
                seg_xy[n_seg, : stop - start] = pts[start:stop]
                seg_pv[n_seg, : stop - start] = True
                seg_w[n_seg] = lane.width_at(0.0)
                seg_id[n_seg] = lane_id
                seg_kind[n_seg] = int(LaneKind.CONNECTOR if index[:2] in layout.connector_edges else LaneKind.LANE)
                seg_route[n_seg] = index[:2] in route_edges
                seg_limit[n_seg] = lane.speed_limit or 20.0
                seg_valid[n_seg] = True
                n_seg += 1
                if stop >= b:
                    break
                start = stop - 2  # consecutive pieces share two points (see keys.py)

    # --- areas ---------------------------------------------------------------------------
    G, V = cfg.max_areas, cfg.area_vertices
    area_xy = np.zeros((G, V, 2))
    area_vv = np.zeros((G, V), bool)
    area_kind = np.zeros(G, np.int64)
    area_valid = np.zeros(G, bool)
    g = 0
    for poly, kind in layout.areas:
        p = frame.points(_resample_polygon(_ccw(poly), V))
        if g >= G:
            raise SceneGenerationError(f"more than max_areas={G} area polygons")
        area_xy[g, : len(p)] = p
        area_vv[g, : len(p)] = True
        area_kind[g] = int(kind)
        area_valid[g] = True
        g += 1

    # --- lights --------------------------------------------------------------------------
    C = cfg.max_lights
    l_xy = np.zeros((C, V, 2))
    l_vv = np.zeros((C, V), bool)
    l_red = np.zeros((C, K.NUM_LIGHT_STEPS), bool)
    l_route = np.zeros(C, bool)
    l_valid = np.zeros(C, bool)
    q = 0
    for sig in layout.signals:
        for conn in sig.connectors:
            if q >= C:
                raise SceneGenerationError(f"more than max_lights={C} signalised connectors")
            p = frame.points(_resample_polygon(_corridor_polygon(net.get_lane(conn)), V))
            p = _ccw(p)
            l_xy[q, : len(p)] = p
            l_vv[q, : len(p)] = True
            for i in range(K.NUM_LIGHT_STEPS):
                l_red[q, i] = plan.state(sig.phase, t0_time + i / K.LIGHT_HZ) == RED
            l_route[q] = conn[:2] in route_edges
            l_valid[q] = True
            q += 1

    command = _command(r_xy[r_valid], family)
    status = np.zeros(K.EGO_STATUS_DIM)
    status[int(command)] = 1.0
    status[4:6] = ego_v[c]
    status[6:8] = ego_a[c]
    ego_pose = np.concatenate([ego_xy, ego_h[:, None]], -1)
    plan_idx = c + K.PLAN_STRIDE * np.arange(1, K.PLAN_STEPS + 1)
    hist_idx = c - K.PLAN_STRIDE * np.arange(K.HISTORY_STEPS - 1, -1, -1)
    f32 = np.float32
    arrays = {
        "meta.seed": np.int64(seed),
        "meta.family": np.int64(family),
        "meta.split": np.int64(split),
        "world.ego.pose": ego_pose.astype(f32),
        "world.ego.velocity": ego_v.astype(f32),
        "world.ego.acceleration": ego_a.astype(f32),
        "world.ego.yaw_rate": yaw_rate.astype(f32),
        "world.ego.steering_angle": steer.astype(f32),
        "world.objects.pose": o_pose.astype(f32),
        "world.objects.velocity": o_vel.astype(f32),
        "world.objects.size": o_size.astype(f32),
        "world.objects.class": o_cls,
        "world.objects.is_agent": o_agent,
        "world.objects.valid": o_valid,
        "world.map.lane_centerline": seg_xy.astype(f32),
        "world.map.lane_point_valid": seg_pv,
        "world.map.lane_width": seg_w.astype(f32),
        "world.map.lane_id": seg_id,
        "world.map.lane_kind": seg_kind,
        "world.map.lane_on_route": seg_route,
        "world.map.lane_speed_limit": seg_limit.astype(f32),
        "world.map.lane_valid": seg_valid,
        "world.map.area_polygon": area_xy.astype(f32),
        "world.map.area_vertex_valid": area_vv,
        "world.map.area_kind": area_kind,
        "world.map.area_valid": area_valid,
        "world.route.centerline": r_xy.astype(f32),
        "world.route.valid": r_valid,
        "world.route.speed_limit": r_limit.astype(f32),
        "world.route.command": np.int64(command),
        "world.lights.polygon": l_xy.astype(f32),
        "world.lights.vertex_valid": l_vv,
        "world.lights.red": l_red,
        "world.lights.on_route": l_route,
        "world.lights.valid": l_valid,
        "expert.trajectory": ego_pose[plan_idx].astype(f32),
        "obs.ego_status": status.astype(f32),
        "obs.history": ego_pose[hist_idx].astype(f32),
        "diag.ego_crashed": np.bool_(ego_crashed),
        "diag.num_entities": np.int64(n),
    }
    return arrays, SceneContext(road, layout, frame)
