"""Sanity figures of the expert log: does the logged ego leave the drivable area or touch
an object?

These checks read the *log* (what the expert did), not a tracked plan, so they measure
the world generator itself; the scorer's DAC / NC measure plans. "Drivable" is the
scorer's own definition: the corners are looked up in its map index
(:class:`idol_rl.sim.map_index.MapIndex`), so the generator and DAC can never disagree on
what the road is.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from idol_rl.data import keys as K
from idol_rl.sim.map_index import MapIndex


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


def points_drivable(points: np.ndarray, scene: dict[str, np.ndarray]) -> np.ndarray:
    """[Q] points (current rear-axle frame) inside the scene's drivable area (LANE corridors
    or area polygons), as the scorer's DAC sees it."""
    maps = {tuple(name.split(".")): torch.as_tensor(np.asarray(v)) for name, v in scene.items()
            if name.startswith(("world.map.", "world.route."))}
    td = TensorDict(maps, batch_size=[]).unsqueeze(0)
    pts = torch.as_tensor(points, dtype=torch.float64)
    region = (pts.amin(0, keepdim=True) - 1.0, pts.amax(0, keepdim=True) + 1.0)
    index = MapIndex(td, region=region)
    return index.query(pts, torch.zeros(len(pts), dtype=torch.long)).drivable.numpy()


def expert_quality(scene: dict[str, np.ndarray], horizon_steps: int = 40) -> dict[str, bool]:
    """Off-road and contact flags of the logged ego over t = 0 .. horizon (10 Hz steps)."""
    c = K.CURRENT_INDEX
    idx = np.arange(c, c + horizon_steps + 1)
    pose = scene["world.ego.pose"][idx].astype(np.float64)
    corners = ego_corners(pose)  # [T, 4, 2]
    pts = corners.reshape(-1, 2)
    offroad = not bool(points_drivable(pts, scene).all())
    o_pose = scene["world.objects.pose"][:, idx].astype(np.float64)  # [M, T, 3]
    size = scene["world.objects.size"].astype(np.float64)
    obox = box_corners(o_pose[..., :2], o_pose[..., 2], size[:, None, 0], size[:, None, 1])  # [M, T, 4, 2]
    valid = scene["world.objects.valid"][:, idx]
    hit = boxes_overlap(corners[None], obox) & valid
    return {"offroad": offroad, "collision": bool(hit.any())}
