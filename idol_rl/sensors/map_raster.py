"""Rasterised map layers of a scene (drivable area, walkway band, centrelines, lane-edge
markings) and the kerb outline the LiDAR sees, drawn with OpenCV.

The drivable area follows the map contract of idol_rl.data.keys exactly: the union of the
corridors of LANE segments (each centreline piece buffered by half its width with flat ends
and round joins: one quad per line segment plus one disc per interior point) and of the
valid area polygons. A pixel belongs to a shape when its centre does (OpenCV's fill rule).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import LaneKind
from idol_rl.sensors.grid import CV_SHIFT, Grid, _get


@dataclass(frozen=True)
class SceneMap:
    """The valid map pieces of one scene as numpy arrays (current rear-axle frame, metres)."""

    lanes: list[np.ndarray]  #: centreline pieces [P_i, 2]
    widths: np.ndarray  #: [S'] corridor width of each piece
    kinds: np.ndarray  #: [S'] idol_rl.data.LaneKind of each piece
    areas: list[np.ndarray]  #: area polygons [V_i, 2]
    arc_start: np.ndarray  #: [S'] arc length (m) along its lane at the first point of each piece

    @staticmethod
    def _arc_starts(lanes: list[np.ndarray], ids: np.ndarray) -> np.ndarray:
        # consecutive pieces of one lane share their last / first two points (keys.py), so a
        # piece starts where the previous one's second-to-last point lies
        out = np.zeros(len(lanes))
        last: dict[int, tuple[float, np.ndarray]] = {}
        for i, (pts, lane) in enumerate(zip(lanes, ids, strict=True)):
            prev = last.get(int(lane))
            if prev is not None and np.allclose(prev[1], pts[:2], atol=1e-3):
                out[i] = prev[0]
            arc = out[i] + np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            last[int(lane)] = (float(arc[-2]), pts[-2:])
        return out

    @staticmethod
    def of(scene: TensorDictBase) -> SceneMap:
        xy = _get(scene, ("world", "map", "lane_centerline"), (None, None, 2))
        s, p = xy.shape[:2]
        pv = _get(scene, ("world", "map", "lane_point_valid"), (s, p)).numpy()
        valid = _get(scene, ("world", "map", "lane_valid"), (s,)).numpy()
        width = _get(scene, ("world", "map", "lane_width"), (s,)).numpy()
        kind = _get(scene, ("world", "map", "lane_kind"), (s,)).numpy()
        poly = _get(scene, ("world", "map", "area_polygon"), (None, None, 2))
        g, v = poly.shape[:2]
        vv = _get(scene, ("world", "map", "area_vertex_valid"), (g, v)).numpy()
        av = _get(scene, ("world", "map", "area_valid"), (g,)).numpy()
        xy, poly = xy.double().numpy(), poly.double().numpy()
        lane_id = _get(scene, ("world", "map", "lane_id"), (s,)).numpy()
        keep = [i for i in range(s) if valid[i] and pv[i].sum() >= 2]
        lanes = [xy[i, pv[i]] for i in keep]
        return SceneMap(
            lanes=lanes, widths=width[keep].astype(np.float64), kinds=kind[keep],
            areas=[poly[i, vv[i]] for i in range(g) if av[i] and vv[i].sum() >= 3],
            arc_start=SceneMap._arc_starts(lanes, lane_id[keep]),
        )


def _near(pts: np.ndarray, grid: Grid, margin: float) -> bool:
    lo, hi = pts.min(0), pts.max(0)
    return bool(hi[0] >= grid.x_min - margin and lo[0] <= grid.x_max + margin
                and hi[1] >= grid.y_min - margin and lo[1] <= grid.y_max + margin)


def drivable_mask(m: SceneMap, grid: Grid, *, areas: bool = True) -> np.ndarray:
    """[H, W] uint8, 1 on the drivable area (LANE corridors and, with ``areas``, the area polygons)."""
    out = np.zeros(grid.shape, np.uint8)
    for pts, w, kind in zip(m.lanes, m.widths, m.kinds, strict=True):
        if kind != LaneKind.LANE or not _near(pts, grid, w):
            continue
        d = np.diff(pts, axis=0)  # [P-1, 2]
        length = np.linalg.norm(d, axis=1, keepdims=True)
        n = np.stack([-d[:, 1], d[:, 0]], -1) / np.maximum(length, 1e-9) * (w / 2)  # left normal, half width
        quads = np.stack([pts[:-1] + n, pts[1:] + n, pts[1:] - n, pts[:-1] - n], 1)  # [P-1, 4, 2]
        quads = grid.cv_points(quads[length[:, 0] > 1e-9])
        for q in quads:  # fillPoly would XOR overlapping quads; convex fills take the union
            cv2.fillConvexPoly(out, q, 1, cv2.LINE_8, CV_SHIFT)
        radius = grid.cv_length(w / 2)
        for c in grid.cv_points(pts[1:-1]):  # round joins
            cv2.circle(out, (int(c[0]), int(c[1])), radius, 1, -1, cv2.LINE_8, CV_SHIFT)
    return add_areas(out, m, grid) if areas else out


def add_areas(mask: np.ndarray, m: SceneMap, grid: Grid) -> np.ndarray:
    """Fill the scene's area polygons into ``mask`` (in place) and return it."""
    for poly in m.areas:
        if _near(poly, grid, 0.0):
            cv2.fillPoly(mask, [grid.cv_points(poly)], 1, cv2.LINE_8, CV_SHIFT)
    return mask


def walkway_mask(drivable: np.ndarray, grid: Grid, width_m: float) -> np.ndarray:
    """[H, W] uint8: our maps have no sidewalks, so the walkway is the band of ``width_m``
    just outside the drivable area (pixel centres within ``width_m`` of a drivable pixel
    centre; an exact Euclidean distance transform, whose cost does not grow with the width)."""
    if width_m <= 0 or not drivable.any():
        return np.zeros_like(drivable)
    dist = cv2.distanceTransform((drivable == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # [H, W] px
    return ((dist <= width_m / grid.resolution) & (drivable == 0)).astype(np.uint8)


def polylines_mask(lines: list[np.ndarray], grid: Grid, width_m: float) -> np.ndarray:
    """[H, W] uint8, 1 within ``width_m`` / 2 of the polylines (round caps), at least 1 px wide."""
    out = np.zeros(grid.shape, np.uint8)
    thickness = max(1, int(round(width_m / grid.resolution)))
    pts = [grid.cv_points(p) for p in lines if len(p) >= 2 and _near(p, grid, width_m)]
    if pts:
        cv2.polylines(out, pts, False, 1, thickness, cv2.LINE_8, CV_SHIFT)
    return out


def centerlines(m: SceneMap) -> list[np.ndarray]:
    """Centreline pieces of lanes and connectors (NAVSIM draws both as class 3)."""
    return list(m.lanes)


def lane_markings(m: SceneMap, lanes: np.ndarray, grid: Grid, dash_m: float = 3.0, period_m: float = 12.0) -> list[np.ndarray]:
    """The painted lines of the road: the edges (offset by half the width) of every LANE piece,
    dashed (``dash_m`` of paint every ``period_m`` along the lane) between two lanes, solid
    where no lane lies beyond them (a shoulder, a junction, the road's end). Connectors
    (inside junctions) carry none.

    ``lanes`` is the scene's LANE-corridor mask on ``grid`` (:func:`drivable_mask` with
    ``areas=False``); returns polylines [n, 2]."""
    out = []
    h, w = grid.shape
    for pts, width, kind, s0 in zip(m.lanes, m.widths, m.kinds, m.arc_start, strict=True):
        if kind != LaneKind.LANE or not _near(pts, grid, width):
            continue
        t = np.gradient(pts, axis=0)
        t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        n = np.stack([-t[:, 1], t[:, 0]], -1)  # left normal [P, 2]
        arc = s0 + np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        dash = np.remainder(arc, period_m) < dash_m
        for side in (1.0, -1.0):
            edge = pts + side * n * (width / 2)
            probe = pts + side * n * (width / 2 + 0.5)  # half a metre beyond the edge
            row = np.floor((probe[:, 0] - grid.x_min) / grid.resolution).astype(np.int64)
            col = np.floor((probe[:, 1] - grid.y_min) / grid.resolution).astype(np.int64)
            on = (row >= 0) & (row < h) & (col >= 0) & (col < w)
            interior = np.zeros(len(pts), bool)
            interior[on] = lanes[row[on], col[on]] > 0
            paint = ~interior | dash
            # runs of painted points become polylines
            edges = np.flatnonzero(np.diff(np.concatenate([[0], paint.astype(np.int8), [0]])))
            out += [edge[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= 2]
    return out


def kerb_segments(drivable: np.ndarray, grid: Grid) -> torch.Tensor:
    """Outline of the drivable area as segments [N, 2, 2] (metres): where the LiDAR sees a kerb.

    Contours of the raster are simplified to within one pixel; pieces that run along the
    raster's own border are not kerbs and are dropped."""
    contours, _ = cv2.findContours(drivable, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    h, w = grid.shape
    segs = []
    for c in contours:
        c = cv2.approxPolyDP(c, 1.0, True)[:, 0, :].astype(np.float64)  # [n, 2] (u, v)
        if len(c) < 2:
            continue
        a, b = c, np.roll(c, -1, axis=0)
        on_border = ((a[:, 0] <= 0) & (b[:, 0] <= 0)) | ((a[:, 0] >= w - 1) & (b[:, 0] >= w - 1)) \
            | ((a[:, 1] <= 0) & (b[:, 1] <= 0)) | ((a[:, 1] >= h - 1) & (b[:, 1] >= h - 1))
        seg = np.stack([a, b], 1)[~on_border]  # [n', 2, (u, v)]
        segs.append(seg)
    if not segs:
        return torch.zeros(0, 2, 2)
    uv = np.concatenate(segs)
    xy = np.stack([grid.x_min + (uv[..., 1] + 0.5) * grid.resolution, grid.y_min + (uv[..., 0] + 0.5) * grid.resolution], -1)
    return torch.from_numpy(xy).float()  # [N, 2, 2]
