"""Shapely view of one scene for the reference scorer (map semantics of idol_rl/data/keys.py).

Every geometric test of the reference is a shapely predicate on polygons built here:
lane corridors are ``LineString(valid points).buffer(width / 2, cap_style="flat",
join_style="round")`` with a fine circle approximation, lane polygons are grouped by
``lane_id``, the drivable area is LANE corridors + area polygons, intersections are area
polygons of kind INTERSECTION / ROUNDABOUT, red lights are per log step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
import torch
from shapely.geometry import LineString, Polygon

from idol_rl.data import keys

#: Circle approximation of the round joins: fine enough that it never decides a test that the
#: exact corridor (a distance test) would decide differently, except within ~1e-4 m.
QUAD_SEGS = 64


def _np(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        if value.is_floating_point():
            return value.double().numpy()
        return value.numpy()
    return np.asarray(value)


def scene_arrays(scene) -> dict:
    """The scene TensorDict (batch size []) as a nested dict of numpy arrays (floats in float64)."""
    if tuple(getattr(scene, "batch_size", ())) != ():
        raise ValueError(f"score_reference scores one scene: expected batch size [], got {list(scene.batch_size)}")
    out: dict = {}
    for spec in keys.SCENE_KEYS:
        if spec.key not in scene.keys(include_nested=True, leaves_only=True):
            raise KeyError(f"scene is missing key '{spec.name}'")
        node = out
        for part in spec.key[:-1]:
            node = node.setdefault(part, {})
        node[spec.key[-1]] = _np(scene.get(spec.key))
    return out


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners of oriented boxes centred at (x, y): [..., 4, 2] in the order FL, RL, RR, FR."""
    x, y, heading = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(heading, float))
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = np.asarray(length, float) / 2.0, np.asarray(width, float) / 2.0
    local = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
    pts = [np.stack([x + c * lx - s * ly, y + s * lx + c * ly], axis=-1) for lx, ly in local]
    return np.stack(pts, axis=-2)


def ego_geometry(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego box corners [T, 4, 2] (FL, RL, RR, FR) and box centres [T, 2] from rear-axle states."""
    h = states[:, 2]
    cx = states[:, 0] + keys.EGO_REAR_AXLE_TO_CENTER * np.cos(h)
    cy = states[:, 1] + keys.EGO_REAR_AXLE_TO_CENTER * np.sin(h)
    return box_corners(cx, cy, h, keys.EGO_LENGTH, keys.EGO_WIDTH), np.stack([cx, cy], axis=-1)


@dataclass
class SceneGeometry:
    """Map and object polygons of one scene."""

    lanes_by_id: dict[int, list[Polygon]]  # lane polygons (for multiple_lanes), any kind
    drivable: list[Polygon]  # LANE corridors + area polygons
    on_route: list[Polygon]  # corridors of on-route segments
    intersections: list[Polygon]  # INTERSECTION / ROUNDABOUT area polygons
    route: LineString | None
    lights: list[tuple[Polygon, np.ndarray]]  # (polygon, red [11]) of valid on-route lights
    obj_pose: np.ndarray  # [M, T_log, 3]
    obj_velocity: np.ndarray  # [M, T_log, 2]
    obj_size: np.ndarray  # [M, 3]
    obj_class: np.ndarray  # [M]
    obj_is_agent: np.ndarray  # [M]
    obj_valid: np.ndarray  # [M, T_log]
    _obj_polys: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def objects_at(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the objects present at ``step`` (relative to t = 0) and their box polygons."""
        if step not in self._obj_polys:
            log = keys.CURRENT_INDEX + step
            if log >= self.obj_valid.shape[1]:
                idx = np.zeros(0, dtype=int)
            else:
                idx = np.flatnonzero(self.obj_valid[:, log])
            pose = self.obj_pose[idx, log] if len(idx) else np.zeros((0, 3))
            corners = box_corners(pose[:, 0], pose[:, 1], pose[:, 2], self.obj_size[idx, 0], self.obj_size[idx, 1])
            self._obj_polys[step] = (idx, shapely.polygons(corners))
        return self._obj_polys[step]

    def red_lights_at(self, step: int) -> list[Polygon]:
        return [poly for poly, red in self.lights if red[step // 5]]


def _corridor(points: np.ndarray, width: float) -> Polygon:
    return LineString(points).buffer(width / 2.0, quad_segs=QUAD_SEGS, cap_style="flat", join_style="round")


def _prefix_polygon(vertices: np.ndarray, valid: np.ndarray) -> Polygon | None:
    pts = vertices[valid]
    if len(pts) < 3:
        return None
    poly = Polygon(pts)
    return poly if poly.is_valid else poly.buffer(0)


def build_geometry(arrays: dict) -> SceneGeometry:
    """Shapely geometry of one scene from :func:`scene_arrays`."""
    m = arrays["world"]["map"]
    lanes_by_id: dict[int, list[Polygon]] = {}
    drivable: list[Polygon] = []
    on_route: list[Polygon] = []
    for s in np.flatnonzero(m["lane_valid"]):
        pts = m["lane_centerline"][s][m["lane_point_valid"][s]]
        if len(pts) < 2:
            continue
        corridor = _corridor(pts, float(m["lane_width"][s]))
        lanes_by_id.setdefault(int(m["lane_id"][s]), []).append(corridor)
        if int(m["lane_kind"][s]) == keys.LaneKind.LANE:
            drivable.append(corridor)
        if m["lane_on_route"][s]:
            on_route.append(corridor)
    intersections: list[Polygon] = []
    for g in np.flatnonzero(m["area_valid"]):
        poly = _prefix_polygon(m["area_polygon"][g], m["area_vertex_valid"][g])
        if poly is None:
            continue
        drivable.append(poly)
        if int(m["area_kind"][g]) in (keys.AreaKind.INTERSECTION, keys.AreaKind.ROUNDABOUT):
            intersections.append(poly)

    r = arrays["world"]["route"]
    route_pts = r["centerline"][r["valid"]]
    route = LineString(route_pts) if len(route_pts) >= 2 else None

    li = arrays["world"]["lights"]
    lights = []
    for c in np.flatnonzero(li["valid"] & li["on_route"]):
        poly = _prefix_polygon(li["polygon"][c], li["vertex_valid"][c])
        if poly is not None:
            lights.append((poly, li["red"][c].astype(bool)))

    o = arrays["world"]["objects"]
    for polys in (lanes_by_id.values(), [drivable, on_route, intersections]):
        for group in polys:
            for p in group:
                shapely.prepare(p)
    return SceneGeometry(
        lanes_by_id=lanes_by_id,
        drivable=drivable,
        on_route=on_route,
        intersections=intersections,
        route=route,
        lights=lights,
        obj_pose=o["pose"],
        obj_velocity=o["velocity"],
        obj_size=o["size"],
        obj_class=o["class"],
        obj_is_agent=o["is_agent"].astype(bool),
        obj_valid=o["valid"].astype(bool),
    )


def points_in_any(polys: list[Polygon], xy: np.ndarray) -> np.ndarray:
    """Whether each point of ``xy`` [..., 2] lies strictly inside at least one polygon."""
    inside = np.zeros(xy.shape[:-1], dtype=bool)
    for p in polys:
        inside |= shapely.contains_xy(p, xy[..., 0], xy[..., 1])
    return inside
