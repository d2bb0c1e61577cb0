"""Hand-made scenes for scorer tests: every key of ``idol_rl.data.keys.SCENE_KEYS``, valid.

Small builders (straight lanes, constant-velocity objects, boxes for areas and lights) and
:func:`make_scene`, which pads everything into one scene TensorDict with batch size [].
Poses are in the current rear-axle frame; the default ego drives along +x at constant speed
through the origin at t = 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from idol_rl.data import keys

LOG_T = (np.arange(keys.NUM_LOG) - keys.CURRENT_INDEX) * keys.DT  # [66] s


@dataclass
class Lane:
    points: np.ndarray  # [P, 2] centreline along the driving direction, <= 0.5 m apart
    width: float = 3.5
    lane_id: int = 0
    kind: int = keys.LaneKind.LANE
    on_route: bool = True
    speed_limit: float = 15.0


@dataclass
class Obj:
    pose: np.ndarray  # [66, 3] box centre and heading per log step
    velocity: np.ndarray  # [66, 2]
    size: tuple[float, float, float] = (4.5, 2.0, 1.6)
    cls: int = keys.ObjectClass.VEHICLE
    is_agent: bool = True
    valid: np.ndarray | None = None  # [66]; all True by default


@dataclass
class Area:
    vertices: np.ndarray  # [V, 2] counter-clockwise
    kind: int = keys.AreaKind.INTERSECTION


@dataclass
class Light:
    vertices: np.ndarray  # [V, 2]
    red: Sequence[bool] = field(default_factory=lambda: [True] * keys.NUM_LIGHT_STEPS)
    on_route: bool = True


def polyline(x0: float, y0: float, x1: float, y1: float, spacing: float = 0.5) -> np.ndarray:
    """Straight polyline from (x0, y0) to (x1, y1) with points at most ``spacing`` apart."""
    n = int(np.ceil(np.hypot(x1 - x0, y1 - y0) / spacing)) + 1
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=-1)


def straight_lane(y: float, x0: float = -60.0, x1: float = 120.0, reverse: bool = False, **kw) -> Lane:
    """A straight lane along x at lateral position ``y`` (driving towards -x if ``reverse``)."""
    pts = polyline(x1, y, x0, y) if reverse else polyline(x0, y, x1, y)
    return Lane(points=pts, **kw)


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Axis-aligned rectangle, counter-clockwise vertices."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def moving_object(x: float, y: float, heading: float = 0.0, speed: float = 0.0, **kw) -> Obj:
    """An object at (x, y) at t = 0 moving at constant ``speed`` along ``heading``."""
    d = np.array([np.cos(heading), np.sin(heading)])
    xy = np.array([x, y]) + LOG_T[:, None] * speed * d
    pose = np.concatenate([xy, np.full((keys.NUM_LOG, 1), heading)], axis=-1)
    vel = np.tile(speed * d, (keys.NUM_LOG, 1))
    return Obj(pose=pose, velocity=vel, **kw)


def static_object(x: float, y: float, cls: int = keys.ObjectClass.TRAFFIC_CONE, size=(0.5, 0.5, 1.0)) -> Obj:
    return moving_object(x, y, 0.0, 0.0, cls=cls, is_agent=False, size=size)


def constant_speed_plan(speed: float, heading: float = 0.0, y: float = 0.0) -> np.ndarray:
    """[8, 3] plan along ``heading`` from (0, y) at constant ``speed``."""
    t = np.arange(1, keys.PLAN_STEPS + 1) * keys.PLAN_DT
    return np.stack([speed * t * np.cos(heading), y + speed * t * np.sin(heading), np.full_like(t, heading)], -1)


def _pad(items: list[np.ndarray], width: int, fill_shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Stack variable-length arrays [n_i, *fill_shape] into [N, width, *fill_shape] + prefix mask."""
    n = max(1, len(items))
    out = np.zeros((n, width, *fill_shape))
    mask = np.zeros((n, width), dtype=bool)
    for i, a in enumerate(items):
        out[i, : len(a)] = a
        mask[i, : len(a)] = True
    return out, mask


def make_scene(
    lanes: Sequence[Lane] = (),
    route: np.ndarray | None = None,
    objects: Sequence[Obj] = (),
    areas: Sequence[Area] = (),
    lights: Sequence[Light] = (),
    ego_speed: float = 10.0,
    ego_pose: np.ndarray | None = None,
    ego_velocity: np.ndarray | None = None,
    ego_acceleration: np.ndarray | None = None,
    ego_yaw_rate: np.ndarray | None = None,
    ego_steering: np.ndarray | None = None,
    expert: np.ndarray | None = None,
    family: int = keys.Family.HIGHWAY_SPARSE,
) -> TensorDict:
    """One scene TensorDict (batch size []) that :func:`idol_rl.data.validate` accepts.

    Defaults: one on-route 3.5 m lane along x (y = 0, x from -60 to 120 m), the route on its
    centreline, the ego at constant ``ego_speed`` along +x, the expert continuing so.
    """
    if not lanes:
        lanes = [straight_lane(0.0)]
    if route is None:
        route = polyline(-60.0, 0.0, 120.0, 0.0)
    if ego_pose is None:
        ego_pose = np.stack([ego_speed * LOG_T, np.zeros_like(LOG_T), np.zeros_like(LOG_T)], axis=-1)
    if ego_velocity is None:
        ego_velocity = np.tile([ego_speed, 0.0], (keys.NUM_LOG, 1))
    if ego_acceleration is None:
        ego_acceleration = np.zeros((keys.NUM_LOG, 2))
    if expert is None:
        expert = constant_speed_plan(ego_speed)

    p_max = max(len(lane.points) for lane in lanes)
    centre, point_valid = _pad([lane.points for lane in lanes], p_max, (2,))
    # Area and light polygons share the vertex-count symbol "V" of the contract.
    n_vertices = max([len(a.vertices) for a in areas] + [len(li.vertices) for li in lights] + [3])
    area_poly, area_vv = _pad([a.vertices for a in areas], n_vertices, (2,))
    light_poly, light_vv = _pad([li.vertices for li in lights], n_vertices, (2,))
    n_obj = max(1, len(objects))
    obj_pose = np.zeros((n_obj, keys.NUM_LOG, 3))
    obj_vel = np.zeros((n_obj, keys.NUM_LOG, 2))
    obj_size = np.zeros((n_obj, 3))
    obj_cls = np.zeros(n_obj, dtype=np.int64)
    obj_agent = np.zeros(n_obj, dtype=bool)
    obj_valid = np.zeros((n_obj, keys.NUM_LOG), dtype=bool)
    for i, o in enumerate(objects):
        valid = np.ones(keys.NUM_LOG, dtype=bool) if o.valid is None else np.asarray(o.valid, bool)
        obj_pose[i] = np.where(valid[:, None], o.pose, 0.0)
        obj_vel[i] = np.where(valid[:, None], o.velocity, 0.0)
        obj_size[i] = o.size
        obj_cls[i] = int(o.cls)
        obj_agent[i] = o.is_agent
        obj_valid[i] = valid

    def f(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.float32)

    def b(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.bool)

    def i64(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.int64)

    n_lane = len(lanes)
    command = torch.zeros(4)
    command[keys.DrivingCommand.STRAIGHT] = 1.0
    history = ego_pose[keys.CURRENT_INDEX - 15 : keys.CURRENT_INDEX + 1 : 5]
    data = {
        "meta": {"scene_id": i64(0), "seed": i64(0), "family": i64(int(family)), "split": i64(int(keys.Split.TEST))},
        "world": {
            "ego": {
                "pose": f(ego_pose),
                "velocity": f(ego_velocity),
                "acceleration": f(ego_acceleration),
                "yaw_rate": f(np.zeros(keys.NUM_LOG) if ego_yaw_rate is None else ego_yaw_rate),
                "steering_angle": f(np.zeros(keys.NUM_LOG) if ego_steering is None else ego_steering),
            },
            "objects": {
                "pose": f(obj_pose),
                "velocity": f(obj_vel),
                "size": f(obj_size),
                "class": i64(obj_cls),
                "is_agent": b(obj_agent),
                "valid": b(obj_valid),
            },
            "map": {
                "lane_centerline": f(centre),
                "lane_point_valid": b(point_valid),
                "lane_width": f([lane.width for lane in lanes]),
                "lane_id": i64([lane.lane_id for lane in lanes]),
                "lane_kind": i64([int(lane.kind) for lane in lanes]),
                "lane_on_route": b([lane.on_route for lane in lanes]),
                "lane_speed_limit": f([lane.speed_limit for lane in lanes]),
                "lane_valid": b(np.ones(n_lane, dtype=bool)),
                "area_polygon": f(area_poly),
                "area_vertex_valid": b(area_vv),
                "area_kind": i64([int(a.kind) for a in areas] or [0]),
                "area_valid": b([True] * len(areas) or [False]),
            },
            "route": {
                "centerline": f(route),
                "valid": b(np.ones(len(route), dtype=bool)),
                "speed_limit": f(np.full(len(route), 15.0)),
                "command": i64(int(keys.DrivingCommand.STRAIGHT)),
            },
            "lights": {
                "polygon": f(light_poly),
                "vertex_valid": b(light_vv),
                "red": b([list(li.red) for li in lights] or [[False] * keys.NUM_LIGHT_STEPS]),
                "on_route": b([li.on_route for li in lights] or [False]),
                "valid": b([True] * len(lights) or [False]),
            },
        },
        "expert": {"trajectory": f(expert)},
        "obs": {
            "ego_status": torch.cat([command, f(ego_velocity[keys.CURRENT_INDEX]), f(ego_acceleration[keys.CURRENT_INDEX])]),
            "history": f(history),
        },
    }
    return TensorDict(data, batch_size=[])
