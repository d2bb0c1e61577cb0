"""Batched ray casting against the scene: object boxes (extruded from the ground to their
height) and vertical kerb walls, in torch. Shared by the LiDAR and the camera."""

from __future__ import annotations

import math

import torch

from idol_rl.sensors.grid import Boxes
from idol_rl.sim.geometry import box_corners

_EPS = 1e-9

#: faces reported by :func:`cast_boxes`
FACE_END, FACE_SIDE, FACE_TOP = 0, 1, 2


def _safe(d: torch.Tensor) -> torch.Tensor:
    # slab divisions by an axis-parallel direction go to +/- a huge number, which the
    # min / max of the slab test then treats as "never leaves / never enters"
    return torch.where(d >= 0, d.clamp_min(_EPS), d.clamp_max(-_EPS))


def cast_boxes(origin: torch.Tensor, directions: torch.Tensor, boxes: Boxes, max_distance: float = float("inf")
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest box hit along each ray (slab test in each box's own frame, a z-buffer over boxes).

    Each box is tested only against the rays whose azimuth falls in the wedge its footprint
    spans as seen from the origin, so the cost grows with the pixels a box covers, not with
    rays x boxes.

    Args:
        origin: [3] ray origin (x, y, z), rear-axle frame, metres.
        directions: [R, 3] unit directions.
        boxes: N boxes standing on the ground (z from 0 to their height).
        max_distance: boxes wholly farther than this are skipped (hits beyond it may then be
            missing: callers drop them anyway).

    Returns:
        distance [R] (inf where no box is hit), box index [R] (-1 where none) and the face hit
        [R] (FACE_END: front / rear, FACE_SIDE: left / right, FACE_TOP: roof).
    """
    r, dt = directions.shape[0], directions.dtype
    dist = torch.full((r,), float("inf"), dtype=dt)
    index = torch.full((r,), -1, dtype=torch.long)
    face = torch.zeros(r, dtype=torch.long)
    if len(boxes) == 0 or r == 0:
        return dist, index, face
    origin = origin.to(dt)
    centre, heading, size = boxes.centre.to(dt), boxes.heading.to(dt), boxes.size.to(dt)
    reach = (centre - origin[:2]).norm(dim=-1) - size[:, :2].norm(dim=-1) / 2  # [N]
    azimuth = torch.atan2(directions[:, 1], directions[:, 0])  # [R]
    vertical = directions[:, :2].norm(dim=-1) < 1e-6  # [R] no azimuth: never culled
    corners = box_corners(centre, heading, size[:, 0], size[:, 1]) - origin[:2]  # [N, 4, 2]
    for n in torch.nonzero(reach <= max_distance)[:, 0].tolist():
        a0 = torch.atan2(centre[n, 1] - origin[1], centre[n, 0] - origin[0])
        wedge = _wrap(torch.atan2(corners[n, :, 1], corners[n, :, 0]) - a0)  # [4]
        rel = _wrap(azimuth - a0)
        if reach[n] <= 0:  # the origin may be over the footprint: every azimuth can hit it
            sel = torch.arange(r)
        else:
            sel = torch.nonzero(((rel >= wedge.min() - 1e-6) & (rel <= wedge.max() + 1e-6)) | vertical)[:, 0]
        if sel.numel() == 0:
            continue
        t, f = _slab(origin, directions[sel], centre[n], heading[n], size[n])
        better = t < dist[sel]
        sel = sel[better]
        dist[sel], index[sel], face[sel] = t[better], n, f[better]
    return dist, index, face


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _slab(origin: torch.Tensor, d: torch.Tensor, centre: torch.Tensor, heading: torch.Tensor, size: torch.Tensor
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry distance [r] (inf on a miss) and entry face [r] of rays d [r, 3] into one box."""
    c, s = torch.cos(heading), torch.sin(heading)
    rx, ry = origin[0] - centre[0], origin[1] - centre[1]
    ox, oy, oz = c * rx + s * ry, -s * rx + c * ry, origin[2]  # origin in the box frame
    dx = _safe(c * d[:, 0] + s * d[:, 1])  # [r]
    dy = _safe(-s * d[:, 0] + c * d[:, 1])
    dz = _safe(d[:, 2])
    hl, hw, top = size[0] / 2, size[1] / 2, size[2]
    tx1, tx2 = (-hl - ox) / dx, (hl - ox) / dx
    ty1, ty2 = (-hw - oy) / dy, (hw - oy) / dy
    tz1, tz2 = (0.0 - oz) / dz, (top - oz) / dz
    near = torch.stack([torch.minimum(tx1, tx2), torch.minimum(ty1, ty2), torch.minimum(tz1, tz2)], -1)  # [r, 3]
    far = torch.minimum(torch.minimum(torch.maximum(tx1, tx2), torch.maximum(ty1, ty2)), torch.maximum(tz1, tz2))
    t_near, which = near.max(-1)
    hit = (t_near <= far) & (t_near > 0)  # an origin inside the box sees nothing of it
    return torch.where(hit, t_near, torch.full_like(t_near, float("inf"))), which


def cast_segments_2d(origin: torch.Tensor, directions: torch.Tensor, segments: torch.Tensor) -> torch.Tensor:
    """Horizontal distance from ``origin`` [2] along unit 2-D ``directions`` [A, 2] to each
    segment [N, 2, 2]; [A, N], inf where the ray misses the segment."""
    if segments.shape[0] == 0:
        return torch.full((directions.shape[0], 0), float("inf"), dtype=directions.dtype)
    a, b = segments[:, 0].to(directions.dtype), segments[:, 1].to(directions.dtype)  # [N, 2]
    e = b - a
    ao = a - origin  # [N, 2]
    ux, uy = directions[:, :1], directions[:, 1:]  # [A, 1]
    denom = ux * e[:, 1] - uy * e[:, 0]  # [A, N] cross(u, e)
    safe = torch.where(denom.abs() < _EPS, torch.ones_like(denom), denom)
    t = (ao[:, 0] * e[:, 1] - ao[:, 1] * e[:, 0]) / safe  # cross(ao, e) / cross(u, e)
    s = (ao[:, 0] * uy - ao[:, 1] * ux) / safe  # cross(ao, u) / cross(u, e)
    hit = (denom.abs() >= _EPS) & (t > 0) & (s >= 0) & (s <= 1)
    return torch.where(hit, t, torch.full_like(t, float("inf")))
