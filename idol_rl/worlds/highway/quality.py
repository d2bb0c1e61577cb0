"""Sanity figures of the expert log: does the logged ego leave the drivable area or touch
an object? Geometry follows the map semantics of :mod:`idol_rl.data.keys`.

These checks read the *log* (what the expert did), not a tracked plan, so they measure
the world generator itself; the scorer's DAC / NC measure plans.
"""

from __future__ import annotations

import numpy as np

from idol_rl.data import keys as K


def ego_corners(pose: np.ndarray) -> np.ndarray:
    """Corners [..., 4, 2] of the ego box for rear-axle poses [..., 3]."""
    x, y, h = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = np.cos(h), np.sin(h)
    lon = np.array([K.EGO_FRONT_LENGTH, K.EGO_FRONT_LENGTH, -K.EGO_REAR_LENGTH, -K.EGO_REAR_LENGTH])
    lat = np.array([K.EGO_WIDTH / 2, -K.EGO_WIDTH / 2, -K.EGO_WIDTH / 2, K.EGO_WIDTH / 2])
    cx = x[..., None] + c[..., None] * lon - s[..., None] * lat
    cy = y[..., None] + s[..., None] * lon + c[..., None] * lat
    return np.stack([cx, cy], -1)


def box_corners(centre: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    lon = np.array([0.5, 0.5, -0.5, -0.5]) * length[..., None]
    lat = np.array([0.5, -0.5, -0.5, 0.5]) * width[..., None]
    cx = centre[..., 0:1] + c * lon - s * lat
    cy = centre[..., 1:2] + s * lon + c * lat
    return np.stack([cx, cy], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for rectangles a [..., 4, 2] and b [..., 4, 2] (broadcast)."""
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], bool)
    for poly in (a, b):
        for i in range(2):
            edge = poly[..., i + 1, :] - poly[..., i, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], -1)[..., None, :]  # [..., 1, 2]
            pa = np.sum(a * axis, -1)
            pb = np.sum(b * axis, -1)
            sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
            overlap &= ~sep
    return overlap


def points_in_corridors(points: np.ndarray, centerline: np.ndarray, point_valid: np.ndarray,
                        width: np.ndarray, seg_mask: np.ndarray) -> np.ndarray:
    """[Q] points inside any masked segment corridor (flat ends, round interior joins)."""
    q = points[:, None, None, :]  # [Q, 1, 1, 2]
    a, b = centerline[None, :, :-1], centerline[None, :, 1:]  # [1, S, P-1, 2]
    piece_valid = point_valid[:, :-1] & point_valid[:, 1:]
    ab = b - a
    t = np.sum((q - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-9)
    foot = a + np.clip(t, 0, 1)[..., None] * ab
    dist = np.linalg.norm(q - foot, axis=-1)  # [Q, S, P-1]
    half = (width / 2)[None, :, None]
    inside = (dist <= half) & (t >= 0) & (t <= 1) & piece_valid[None]
    # round joins at interior vertices
    interior = point_valid.copy()
    first = np.argmax(point_valid, axis=1)
    last = point_valid.shape[1] - 1 - np.argmax(point_valid[:, ::-1], axis=1)
    interior[np.arange(len(interior)), first] = False
    interior[np.arange(len(interior)), last] = False
    dv = np.linalg.norm(points[:, None, None, :] - centerline[None], axis=-1)  # [Q, S, P]
    inside_v = (dv <= (width / 2)[None, :, None]) & interior[None]
    hit = inside.any(-1) | inside_v.any(-1)  # [Q, S]
    return (hit & seg_mask[None]).any(-1)


def points_in_polygons(points: np.ndarray, polygons: np.ndarray, vertex_valid: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[Q] points inside any masked polygon (even-odd rule over valid vertices)."""
    out = np.zeros(len(points), bool)
    for poly, vv, m in zip(polygons, vertex_valid, mask, strict=True):
        if not m:
            continue
        p = poly[vv]
        x0, y0 = p[:, 0], p[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        px, py = points[:, 0:1], points[:, 1:2]
        cond = (y0 > py) != (y1 > py)
        xint = x0 + (py - y0) * (x1 - x0) / np.where(y1 - y0 == 0, 1e-12, y1 - y0)
        out |= (cond & (px < xint)).sum(-1) % 2 == 1
    return out


def expert_quality(scene: dict[str, np.ndarray], horizon_steps: int = 40) -> dict[str, bool]:
    """Off-road and contact flags of the logged ego over t = 0 .. horizon (10 Hz steps)."""
    c = K.CURRENT_INDEX
    idx = np.arange(c, c + horizon_steps + 1)
    pose = scene["world.ego.pose"][idx].astype(np.float64)
    corners = ego_corners(pose)  # [T, 4, 2]
    pts = corners.reshape(-1, 2)
    lane_mask = scene["world.map.lane_valid"] & (scene["world.map.lane_kind"] == int(K.LaneKind.LANE))
    on = points_in_corridors(pts, scene["world.map.lane_centerline"].astype(np.float64), scene["world.map.lane_point_valid"],
                             scene["world.map.lane_width"].astype(np.float64), lane_mask)
    on |= points_in_polygons(pts, scene["world.map.area_polygon"].astype(np.float64), scene["world.map.area_vertex_valid"],
                             scene["world.map.area_valid"])
    offroad = not bool(on.all())
    o_pose = scene["world.objects.pose"][:, idx].astype(np.float64)  # [M, T, 3]
    size = scene["world.objects.size"].astype(np.float64)
    obox = box_corners(o_pose[..., :2], o_pose[..., 2], size[:, None, 0], size[:, None, 1])  # [M, T, 4, 2]
    valid = scene["world.objects.valid"][:, idx]
    hit = boxes_overlap(corners[None], obox) & valid
    return {"offroad": offroad, "collision": bool(hit.any())}
