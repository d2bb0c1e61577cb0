"""Polylines and polygons cut to the scene contract's fixed-size arrays (current rear-axle frame).

The rules are the highway world's (idol_rl/worlds/highway/scene.py ``export_scene``), so a
map written by ``idol-rl export`` reads back into the same pieces: a centreline keeps its runs
of points inside the crop box (-map_behind < x < map_ahead, |y| < map_side), each run with one
point beyond the box on either side, cut into pieces of at most ``segment_points`` points that
share their two end points (keys.py: the union of a lane's piece corridors is the corridor of
the whole lane).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """The crop box in the current rear-axle frame (m)."""

    behind: float
    ahead: float
    side: float

    def inside(self, pts: np.ndarray) -> np.ndarray:
        return (pts[:, 0] > -self.behind) & (pts[:, 0] < self.ahead) & (np.abs(pts[:, 1]) < self.side)

    def corners(self) -> np.ndarray:
        return np.array([[-self.behind, -self.side], [self.ahead, -self.side], [self.ahead, self.side], [-self.behind, self.side]])


def densify(pts: np.ndarray, spacing: float) -> np.ndarray:
    """The polyline ``pts`` [N, 2] with points inserted evenly on every edge longer than
    ``spacing`` (m); the given points are kept as they are."""
    if len(pts) < 2:
        return pts
    a, b = pts[:-1], pts[1:]
    # 1e-3: float32 points of a 0.5 m polyline lie up to a few ulp beyond 0.5 m apart
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / spacing - 1e-3), 1).astype(np.int64)  # [E] sub-edges
    if (n == 1).all():
        return pts
    edge = np.repeat(np.arange(len(n)), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + 1  # 1 .. n of each edge
    t = (k / n[edge])[:, None]
    return np.concatenate([pts[:1], a[edge] + t * (b - a)[edge]])


def pieces(pts: np.ndarray, box: Box, size: int) -> list[np.ndarray]:
    """The pieces (each [<= size, 2]) of the polyline ``pts`` inside ``box``."""
    inside = box.inside(pts)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        a, b = max(a - 1, 0), min(b + 1, len(pts))
        if b - a < 2:
            continue
        start = a
        while start < b - 1:
            stop = min(start + size, b)
            out.append(pts[start:stop])
            if stop >= b:
                break
            start = stop - 2
    return out


def ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return poly if area >= 0 else poly[::-1].copy()


def ring(polygon, max_vertices: int) -> np.ndarray:
    """The exterior of a shapely polygon as [<= max_vertices, 2] vertices, counter-clockwise,
    without the closing vertex; a longer ring keeps ``max_vertices`` vertices evenly spaced by
    index (holes are dropped: the contract's polygons are simple)."""
    pts = np.asarray(polygon.exterior.coords, np.float64)[:-1]
    pts = ccw(pts)
    if len(pts) > max_vertices:
        idx = np.unique(np.linspace(0, len(pts) - 1, max_vertices).round().astype(int))
        pts = pts[idx]
    return pts


def parts(geometry) -> list:
    """The polygons of a Polygon or MultiPolygon (empty for None / empty geometries)."""
    if geometry is None or geometry.is_empty:
        return []
    return list(getattr(geometry, "geoms", [geometry]))
