"""Hand-built scenes for the scorer tests (they pass :func:`idol_rl.data.validate`).

``SceneBuilder`` assembles one scene from lanes, areas, lights, objects and an ego log;
``stack_scenes`` pads several to common sizes and stacks them into a TensorDict [B].
Frames and units follow idol_rl/data/keys.py: the ego rear axle is at the origin at t = 0,
heading +x.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict

from idol_rl.data.keys import (
    CURRENT_INDEX,
    DT,
    NUM_LIGHT_STEPS,
    NUM_LOG,
    PLAN_STEPS,
    PLAN_STRIDE,
    AreaKind,
    DrivingCommand,
    LaneKind,
    ObjectClass,
)
from idol_rl.data.validate import validate

LOG_T = (np.arange(NUM_LOG) - CURRENT_INDEX) * DT  # [66] seconds


def polyline(start, end, spacing: float = 0.5) -> np.ndarray:
    """Straight polyline from start to end with points at most ``spacing`` apart."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    n = max(int(math.ceil(np.linalg.norm(end - start) / spacing)), 1)
    return start + (end - start) * np.linspace(0, 1, n + 1)[:, None]


def arc(centre, radius: float, a0: float, a1: float, spacing: float = 0.5) -> np.ndarray:
    """Circular arc polyline from angle a0 to a1 (rad, counter-clockwise if a1 > a0)."""
    n = max(int(math.ceil(abs(a1 - a0) * radius / spacing)), 1)
    a = np.linspace(a0, a1, n + 1)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], -1)


class SceneBuilder:
    """Collects the parts of one scene; :meth:`build` returns a TensorDict with batch []."""

    def __init__(self, speed: float = 10.0, seed: int = 0, scene_id: int = 0):
        self.lanes: list[dict] = []
        self.areas: list[dict] = []
        self.lights: list[dict] = []
        self.objects: list[dict] = []
        self.route: np.ndarray | None = None
        self.route_limit = 15.0
        self.seed, self.scene_id = seed, scene_id
        self.set_ego_constant(speed)
        self.expert: np.ndarray | None = None

    # ---------------- ego ---------------------------------------------------------
    def set_ego_constant(self, speed: float, accel: float = 0.0) -> SceneBuilder:
        """Ego on the x axis through the origin, speed(t) = speed + accel t (>= 0)."""
        t = LOG_T
        v = np.maximum(speed + accel * t, 0.0)
        x = speed * t + 0.5 * accel * t**2
        if accel < 0 and speed > 0:  # stop and stay
            t_stop = speed / -accel
            x = np.where(t > t_stop, speed * t_stop + 0.5 * accel * t_stop**2, x)
        pose = np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1)
        acc = np.where(v > 0, accel, 0.0)
        self.set_ego_log(pose, np.stack([v, np.zeros_like(v)], -1), np.stack([acc, np.zeros_like(acc)], -1))
        return self

    def set_ego_log(self, pose, velocity, acceleration, yaw_rate=None, steering=None) -> SceneBuilder:
        self.ego_pose = np.asarray(pose, float)
        self.ego_vel = np.asarray(velocity, float)
        self.ego_acc = np.asarray(acceleration, float)
        self.ego_yaw = np.zeros(NUM_LOG) if yaw_rate is None else np.asarray(yaw_rate, float)
        self.ego_steer = np.zeros(NUM_LOG) if steering is None else np.asarray(steering, float)
        return self

    # ---------------- map ---------------------------------------------------------
    def add_lane(self, points, width: float = 3.5, *, lane_id: int | None = None, kind=LaneKind.LANE, on_route: bool = True, speed_limit: float = 15.0) -> int:
        lane_id = len({ln["id"] for ln in self.lanes}) if lane_id is None else lane_id
        self.lanes.append(dict(points=np.asarray(points, float), width=width, id=lane_id, kind=int(kind), on_route=on_route, limit=speed_limit))
        return lane_id

    def add_area(self, vertices, kind=AreaKind.INTERSECTION) -> None:
        v = np.asarray(vertices, float)
        area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if area < 0:
            v = v[::-1]
        self.areas.append(dict(vertices=v, kind=int(kind)))

    def add_light(self, vertices, red, *, on_route: bool = True) -> None:
        red = np.asarray(red, bool)
        if red.shape != (NUM_LIGHT_STEPS,):
            red = np.full(NUM_LIGHT_STEPS, bool(red.any()) if red.size else False)
        self.lights.append(dict(vertices=np.asarray(vertices, float), red=red, on_route=on_route))

    def set_route(self, points, speed_limit: float = 15.0) -> None:
        self.route = np.asarray(points, float)
        self.route_limit = speed_limit

    # ---------------- objects -----------------------------------------------------
    def add_object(self, x0, y0, heading=0.0, speed=0.0, *, size=(4.5, 2.0, 1.6), cls=ObjectClass.VEHICLE, is_agent=None, valid=None, accel: float = 0.0) -> None:
        """Object moving at constant speed / acceleration along its heading; (x0, y0) is
        its box centre at t = 0."""
        t = LOG_T
        v = np.maximum(speed + accel * t, 0.0)
        dist = speed * t + 0.5 * accel * t**2
        if accel < 0 and speed > 0:
            ts = speed / -accel
            dist = np.where(t > ts, speed * ts + 0.5 * accel * ts**2, dist)
        c, s = math.cos(heading), math.sin(heading)
        pose = np.stack([x0 + c * dist, y0 + s * dist, np.full_like(t, heading)], -1)
        vel = np.stack([c * v, s * v], -1)
        self.add_object_log(pose, vel, size=size, cls=cls, is_agent=is_agent, valid=valid)

    def add_object_log(self, pose, velocity, *, size=(4.5, 2.0, 1.6), cls=ObjectClass.VEHICLE, is_agent=None, valid=None) -> None:
        is_agent = int(cls) in (0, 1, 2) if is_agent is None else is_agent
        valid = np.ones(NUM_LOG, bool) if valid is None else np.asarray(valid, bool)
        self.objects.append(dict(pose=np.asarray(pose, float), vel=np.asarray(velocity, float), size=np.asarray(size, float), cls=int(cls), agent=bool(is_agent), valid=valid))

    # ---------------- assembly ----------------------------------------------------
    def sizes(self) -> dict[str, int]:
        return dict(
            M=len(self.objects),
            S=max(len(self.lanes), 1),
            P=max([len(ln["points"]) for ln in self.lanes] + [2]),
            G=len(self.areas),
            V=max([len(a["vertices"]) for a in self.areas] + [len(li["vertices"]) for li in self.lights] + [3]),
            R=len(self.route) if self.route is not None else 2,
            C=len(self.lights),
        )

    def build(self, sizes: dict[str, int] | None = None) -> TensorDict:
        sz = self.sizes()
        if sizes:
            for key, val in sizes.items():
                if val < sz[key]:
                    raise ValueError(f"size {key}={val} smaller than needed {sz[key]}")
            sz = dict(sz, **sizes)
        f32 = torch.float32
        m, s, p, g, v, r, c = (sz[k] for k in "MSPGVRC")
        lane_c = np.zeros((s, p, 2))
        lane_pv = np.zeros((s, p), bool)
        lane_w = np.zeros(s)
        lane_id = -np.ones(s, np.int64)
        lane_k = np.zeros(s, np.int64)
        lane_r = np.zeros(s, bool)
        lane_l = np.zeros(s)
        lane_v = np.zeros(s, bool)
        for i, ln in enumerate(self.lanes):
            n = len(ln["points"])
            lane_c[i, :n] = ln["points"]
            lane_pv[i, :n] = True
            lane_w[i], lane_id[i], lane_k[i], lane_r[i], lane_l[i], lane_v[i] = ln["width"], ln["id"], ln["kind"], ln["on_route"], ln["limit"], True
        area = np.zeros((g, v, 2))
        area_vv = np.zeros((g, v), bool)
        area_k = np.zeros(g, np.int64)
        for i, a in enumerate(self.areas):
            n = len(a["vertices"])
            area[i, :n], area_vv[i, :n], area_k[i] = a["vertices"], True, a["kind"]
        lights = np.zeros((c, v, 2))
        light_vv = np.zeros((c, v), bool)
        light_red = np.zeros((c, NUM_LIGHT_STEPS), bool)
        light_r = np.zeros(c, bool)
        for i, li in enumerate(self.lights):
            n = len(li["vertices"])
            lights[i, :n], light_vv[i, :n], light_red[i], light_r[i] = li["vertices"], True, li["red"], li["on_route"]
        route = self.route if self.route is not None else np.array([[-50.0, 0.0], [-49.5, 0.0]])
        rt = np.zeros((r, 2))
        rv = np.zeros(r, bool)
        rt[: len(route)], rv[: len(route)] = route, True
        o_pose = np.zeros((m, NUM_LOG, 3))
        o_vel = np.zeros((m, NUM_LOG, 2))
        o_size = np.zeros((m, 3))
        o_cls = np.zeros(m, np.int64)
        o_ag = np.zeros(m, bool)
        o_val = np.zeros((m, NUM_LOG), bool)
        for i, o in enumerate(self.objects):
            o_pose[i], o_vel[i], o_size[i], o_cls[i], o_ag[i], o_val[i] = o["pose"], o["vel"], o["size"], o["cls"], o["agent"], o["valid"]
            o_pose[i][~o["valid"]] = 0.0
            o_vel[i][~o["valid"]] = 0.0
        expert = self.expert if self.expert is not None else self.ego_pose[CURRENT_INDEX + PLAN_STRIDE :: PLAN_STRIDE][:PLAN_STEPS]
        command = np.zeros(4)
        command[int(DrivingCommand.STRAIGHT)] = 1
        status = np.concatenate([command, self.ego_vel[CURRENT_INDEX], self.ego_acc[CURRENT_INDEX]])
        history = self.ego_pose[[0, 5, 10, 15]]
        T = lambda x, dt=f32: torch.as_tensor(np.asarray(x), dtype=dt)  # noqa: E731
        td = TensorDict(
            {
                "meta": {"scene_id": T(self.scene_id, torch.int64), "seed": T(self.seed, torch.int64), "family": T(0, torch.int64), "split": T(0, torch.int64)},
                "world": {
                    "ego": {"pose": T(self.ego_pose), "velocity": T(self.ego_vel), "acceleration": T(self.ego_acc), "yaw_rate": T(self.ego_yaw), "steering_angle": T(self.ego_steer)},
                    "objects": {"pose": T(o_pose), "velocity": T(o_vel), "size": T(o_size), "class": T(o_cls, torch.int64), "is_agent": T(o_ag, torch.bool), "valid": T(o_val, torch.bool)},
                    "map": {
                        "lane_centerline": T(lane_c), "lane_point_valid": T(lane_pv, torch.bool), "lane_width": T(lane_w), "lane_id": T(lane_id, torch.int64),
                        "lane_kind": T(lane_k, torch.int64), "lane_on_route": T(lane_r, torch.bool), "lane_speed_limit": T(lane_l), "lane_valid": T(lane_v, torch.bool),
                        "area_polygon": T(area), "area_vertex_valid": T(area_vv, torch.bool), "area_kind": T(area_k, torch.int64), "area_valid": T(np.ones(g, bool), torch.bool),
                    },
                    "route": {"centerline": T(rt), "valid": T(rv, torch.bool), "speed_limit": T(np.full(r, self.route_limit)), "command": T(int(DrivingCommand.STRAIGHT), torch.int64)},
                    "lights": {"polygon": T(lights), "vertex_valid": T(light_vv, torch.bool), "red": T(light_red, torch.bool), "on_route": T(light_r, torch.bool), "valid": T(np.ones(c, bool), torch.bool)},
                },
                "expert": {"trajectory": T(expert)},
                "obs": {"ego_status": T(status), "history": T(history)},
            },
            batch_size=[],
        )
        return validate(td)


def stack_scenes(builders: list[SceneBuilder]) -> TensorDict:
    """Build and stack scenes into a TensorDict [B], padding every set to the largest."""
    sizes = [bd.sizes() for bd in builders]
    common = {k: max(sz[k] for sz in sizes) for k in sizes[0]}
    return validate(torch.stack([bd.build(common) for bd in builders]))


# ---------------------------------------------------------------------------------------
# Ready-made layouts
# ---------------------------------------------------------------------------------------
LANE_WIDTH = 3.5


def straight_road(speed: float = 10.0, *, lanes: int = 2, oncoming: int = 0, x0: float = -40.0, x1: float = 160.0, seed: int = 0) -> SceneBuilder:
    """Straight road along +x: ``lanes`` same-direction lanes (lane 0 at y = 0 is the route,
    the others to the left at y = 3.5 k) and ``oncoming`` opposite-direction lanes further left
    (not on route)."""
    bd = SceneBuilder(speed, seed=seed)
    for k in range(lanes):
        bd.add_lane(polyline((x0, k * LANE_WIDTH), (x1, k * LANE_WIDTH)), LANE_WIDTH, on_route=True)
    for k in range(oncoming):
        y = (lanes + k) * LANE_WIDTH
        bd.add_lane(polyline((x1, y), (x0, y)), LANE_WIDTH, on_route=False)
    bd.set_route(polyline((x0, 0.0), (x1, 0.0)))
    return bd


def curved_road(speed: float = 10.0, *, radius: float = 30.0, turn: float = math.pi / 2, x0: float = -20.0, y_end: float = 60.0,
                lanes: int = 2) -> SceneBuilder:
    """A left curve: a straight from (x0, 0) to the ego at the origin (heading +x), then an arc
    of ``radius`` turning by ``turn`` about (0, radius), then a straight reaching ``y_end``
    past the arc's end (lane 0 is the route, the others to the left, 3.5 m apart)."""
    bd = SceneBuilder(speed)
    for k in range(lanes):
        r = radius - k * LANE_WIDTH
        bend = arc((0.0, radius), r, -math.pi / 2, -math.pi / 2 + turn)
        out = np.array([math.cos(turn), math.sin(turn)])  # the arc's end tangent
        line = np.concatenate([polyline((x0, k * LANE_WIDTH), (0.0, k * LANE_WIDTH))[:-1], bend, polyline(bend[-1], bend[-1] + y_end * out)[1:]])
        bd.add_lane(line, LANE_WIDTH, on_route=True)
        if k == 0:
            bd.set_route(line)
    return bd


def curve_point(radius: float, angle: float, lateral: float = 0.0) -> tuple[float, float, float]:
    """(x, y, heading) on :func:`curved_road`'s arc, ``angle`` (rad) past the ego, ``lateral`` m
    to the left of the route."""
    r = radius - lateral
    return r * math.sin(angle), radius - r * math.cos(angle), angle


def junction(speed: float = 8.0, *, red: bool = True, seed: int = 0) -> SceneBuilder:
    """A four-way junction at x in [20, 34], y in [-7, 7]; the ego approaches from the west in
    the lane y = 0 and goes straight through a lane connector behind a light."""
    bd = SceneBuilder(speed, seed=seed)
    bd.add_lane(polyline((-40.0, 0.0), (20.5, 0.0)), LANE_WIDTH, on_route=True)
    bd.add_lane(polyline((20.0, 0.0), (34.0, 0.0)), LANE_WIDTH, kind=LaneKind.CONNECTOR, on_route=True)
    bd.add_lane(polyline((33.5, 0.0), (120.0, 0.0)), LANE_WIDTH, on_route=True)
    bd.add_lane(polyline((27.0, -40.0), (27.0, -6.5)), LANE_WIDTH, on_route=False)
    bd.add_lane(polyline((27.0, -7.0), (27.0, 7.0)), LANE_WIDTH, kind=LaneKind.CONNECTOR, on_route=False)
    bd.add_lane(polyline((27.0, 6.5), (27.0, 40.0)), LANE_WIDTH, on_route=False)
    bd.add_area([(20.0, -7.0), (34.0, -7.0), (34.0, 7.0), (20.0, 7.0)], AreaKind.INTERSECTION)
    hw = LANE_WIDTH / 2
    bd.add_light([(20.0, -hw), (34.0, -hw), (34.0, hw), (20.0, hw)], np.full(NUM_LIGHT_STEPS, red))
    bd.set_route(polyline((-40.0, 0.0), (120.0, 0.0)))
    return bd


def constant_plan(speed: float, accel: float = 0.0, *, y: float = 0.0, heading: float = 0.0) -> torch.Tensor:
    """[8, 3] plan driving straight along heading from (0, y) (the first pose at 0.5 s)."""
    t = np.arange(1, PLAN_STEPS + 1) * 0.5
    d = np.maximum(speed * t + 0.5 * accel * t**2, 0.0)
    if accel < 0:
        ts = speed / -accel
        d = np.where(t > ts, speed * ts + 0.5 * accel * ts**2, d)
    c, s = math.cos(heading), math.sin(heading)
    return torch.tensor(np.stack([c * d, y + s * d, np.full_like(t, heading)], -1), dtype=torch.float32)


# ---------------------------------------------------------------------------------------
# Randomised scenes and plans (property and agreement tests)
# ---------------------------------------------------------------------------------------
def random_plans(rng: np.random.Generator, k: int, speed: float) -> torch.Tensor:
    """[k, 8, 3] plausible random plans: speed and yaw rate drawn per plan, integrated."""
    t = np.arange(1, 41) * 0.1
    v0 = np.clip(speed + rng.normal(0, 3, size=(k, 1)), 0, None)
    acc = rng.uniform(-4, 3, size=(k, 1))
    yaw = rng.normal(0, 0.12, size=(k, 1)) + rng.normal(0, 0.05, size=(k, 1)) * t
    v = np.clip(v0 + acc * t, 0, None)
    h = np.cumsum(yaw * 0.1, axis=1)
    x = np.cumsum(v * np.cos(h) * 0.1, axis=1)
    y = np.cumsum(v * np.sin(h) * 0.1, axis=1)
    plans = np.stack([x, y, h], -1)[:, 4::5]
    return torch.tensor(plans, dtype=torch.float32)


def random_scene(rng: np.random.Generator, scene_id: int = 0) -> SceneBuilder:
    """A straight road (1-3 lanes, maybe an oncoming lane, maybe a car park strip) or a
    junction with a light, with random vehicles, pedestrians and static objects."""
    speed = float(rng.uniform(0, 14))
    if rng.random() < 0.3:
        bd = junction(speed, red=bool(rng.random() < 0.5), seed=scene_id)
        bd.set_ego_constant(speed)
    else:
        bd = straight_road(speed, lanes=int(rng.integers(1, 4)), oncoming=int(rng.integers(0, 2)), seed=scene_id)
        if rng.random() < 0.3:
            bd.add_area([(-40.0, -1.75), (160.0, -1.75), (160.0, -5.0), (-40.0, -5.0)], AreaKind.CARPARK)
    bd.scene_id = scene_id
    for _ in range(int(rng.integers(0, 12))):
        kind = rng.random()
        x, y = rng.uniform(-30, 70), rng.choice([0.0, 3.5, 7.0, -3.0]) + rng.normal(0, 0.5)
        if kind < 0.6:
            bd.add_object(x, y, float(rng.choice([0.0, math.pi])) + rng.normal(0, 0.05), float(rng.uniform(0, 14)))
        elif kind < 0.8:
            bd.add_object(x, y, float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0, 2)), size=(0.6, 0.6, 1.8), cls=ObjectClass.PEDESTRIAN)
        else:
            bd.add_object(x, y, 0.0, 0.0, size=(0.5, 0.5, 0.8), cls=ObjectClass.TRAFFIC_CONE, is_agent=False)
    return bd
