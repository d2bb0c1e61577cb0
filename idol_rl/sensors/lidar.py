"""Simulated roof LiDAR and the TransFuser BEV histogram ("obs", "lidar")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX
from idol_rl.sensors.config import LidarConfig
from idol_rl.sensors.grid import Grid, SensorInputError, check_single_scene, objects_at
from idol_rl.sensors.map_raster import SceneMap, drivable_mask, kerb_segments
from idol_rl.sensors.raycast import cast_boxes, cast_segments_2d

#: what a LiDAR ray hit
HIT_NONE, HIT_GROUND, HIT_KERB, HIT_OBJECT = 0, 1, 2, 3

#: resolution of the drivable-area raster whose outline gives the kerbs
KERB_RASTER_M = 0.25


@dataclass(frozen=True)
class LidarScan:
    """One sweep, one ray per (beam, azimuth).

    points [E, A, 3] (x, y, z in the rear-axle frame, metres; z is height above the ground;
    rays without a return hold NaN), kind [E, A] (HIT_* values), object [E, A] (index into
    the valid objects of :func:`idol_rl.sensors.grid.objects_at`, -1 otherwise).
    """

    points: torch.Tensor
    kind: torch.Tensor
    object: torch.Tensor

    def returns(self) -> torch.Tensor:
        """[N, 3] the points of the rays that returned."""
        return self.points[self.kind != HIT_NONE]


def beam_directions(cfg: LidarConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Elevations [E] and azimuths [A] in radians (azimuth 0 along +x, counter-clockwise).

    The elevations are ``cfg.elevation_angles_deg`` when given (sorted), else ``num_beams``
    evenly spaced from ``elevation_min_deg`` to ``elevation_max_deg``."""
    if cfg.elevation_angles_deg is not None:
        elev = torch.tensor(sorted(math.radians(e) for e in cfg.elevation_angles_deg), dtype=torch.float64)
    elif cfg.num_beams == 1:
        elev = torch.tensor([math.radians(cfg.elevation_min_deg)], dtype=torch.float64)
    else:
        elev = torch.linspace(math.radians(cfg.elevation_min_deg), math.radians(cfg.elevation_max_deg), cfg.num_beams, dtype=torch.float64)
    az = torch.arange(cfg.num_azimuths, dtype=torch.float64) * (2 * math.pi / cfg.num_azimuths)
    return elev, az


def simulate_lidar(scene: TensorDictBase, cfg: LidarConfig | None = None, index: int = CURRENT_INDEX) -> LidarScan:
    """Cast every beam against the boxes of the valid objects at log ``index``, the ground
    plane and a kerb wall along the drivable-area outline; keep the nearest hit (occlusion)
    within ``cfg.max_range_m``. The ego's own body is not in the scene (its returns are
    what a real sensor's self-filter removes). Deterministic: no noise."""
    cfg = (cfg or LidarConfig()).validate()
    check_single_scene(scene, "simulate_lidar")
    origin = torch.tensor(cfg.position, dtype=torch.float64)
    height = float(origin[2])
    elev, az = beam_directions(cfg)  # [E], [A]
    e, a = elev.numel(), az.numel()
    ce, se = torch.cos(elev)[:, None], torch.sin(elev)[:, None]  # [E, 1]
    dirs = torch.stack([ce * torch.cos(az), ce * torch.sin(az), se.expand(e, a)], -1)  # [E, A, 3]

    t_box, i_box, _ = cast_boxes(origin, dirs.reshape(-1, 3), objects_at(scene, index), max_distance=cfg.max_range_m)
    t_box, i_box = t_box.reshape(e, a), i_box.reshape(e, a)

    # ground plane: beams below the horizon
    down = elev < 0
    t_ground = torch.where(down, height / (-se[:, 0]).clamp_min(1e-12), torch.full_like(elev, float("inf")))[:, None].expand(e, a)

    # kerb wall of height h along the drivable outline: a beam of elevation e < 0 meets it at
    # height height + d tan(e) in [0, h], i.e. at horizontal distance d >= (height - h) / tan(-e)
    t_kerb = torch.full((e, a), float("inf"), dtype=torch.float64)
    if cfg.kerb_height_m > 0 and down.any():
        r = cfg.max_range_m + 2.0
        grid = Grid(float(origin[0]) - r, float(origin[0]) + r, float(origin[1]) - r, float(origin[1]) + r, KERB_RASTER_M)
        segs = kerb_segments(drivable_mask(SceneMap.of(scene), grid), grid).double()  # [N, 2, 2]
        u = torch.stack([torch.cos(az), torch.sin(az)], -1)  # [A, 2]
        d = cast_segments_2d(origin[:2], u, segs).sort(dim=1).values  # [A, N] ascending
        d = torch.cat([d, torch.full((a, 1), float("inf"), dtype=d.dtype)], 1)
        tan = torch.tan(elev)
        d_lo = torch.where(down, (height - cfg.kerb_height_m) / (-tan).clamp_min(1e-12), torch.full_like(elev, float("inf")))  # [E]
        first = torch.searchsorted(d[:, :-1].contiguous(), d_lo[None, :].expand(a, e).contiguous())  # [A, E]
        d_hit = d.gather(1, first).T  # [E, A] horizontal distance to the first reachable kerb
        t_kerb = torch.where(down[:, None], d_hit / ce, t_kerb)

    t = torch.stack([torch.full_like(t_box, float("inf")), t_ground, t_kerb, t_box], 0)  # [4, E, A] by HIT_* value
    best, kind = t.min(0)
    kind = torch.where(torch.isfinite(best) & (best <= cfg.max_range_m), kind, HIT_NONE)
    pts = origin + best[..., None] * dirs  # [E, A, 3]
    pts = torch.where((kind != HIT_NONE)[..., None], pts, torch.full_like(pts, float("nan")))
    pts[..., 2] = torch.where(kind == HIT_GROUND, torch.zeros_like(pts[..., 2]), pts[..., 2])  # exactly on the plane
    obj = torch.where(kind == HIT_OBJECT, i_box, -1)
    return LidarScan(pts.float(), kind, obj)


def lidar_histogram(points: torch.Tensor, cfg: LidarConfig | None = None) -> torch.Tensor:
    """TransFuser's LiDAR BEV feature: counts of the points above ``cfg.min_height_m`` per
    pixel of x in [center_x_m - range_m, center_x_m + range_m), y in [-range_m, range_m) at
    ``pixels_per_m``, clipped at ``max_count`` and
    divided by it.

    Args:
        points: [N, 3] (x, y, z) in the rear-axle frame, z above the ground; NaN rows are ignored.

    Returns:
        [1, H, W] float32 in [0, 1]; rows along x ascending from center_x_m - range_m,
        columns along y ascending from -range_m (see idol_rl.sensors.config).
    """
    cfg = cfg or LidarConfig()
    if points.ndim != 2 or points.shape[-1] != 3:
        raise SensorInputError(f"lidar_histogram: points must have shape [N, 3], got {list(points.shape)}")
    h, w = cfg.size
    c = cfg.center_x_m
    grid = Grid(c - cfg.range_m, c + cfg.range_m, -cfg.range_m, cfg.range_m, 1.0 / cfg.pixels_per_m)
    p = points[torch.isfinite(points).all(-1) & (points[:, 2] > cfg.min_height_m)]
    row, col = grid.pixel_of(p)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    counts = torch.bincount(row[inside] * w + col[inside], minlength=h * w).reshape(1, h, w)  # [1, H, W]
    return (counts.clamp_max(cfg.max_count).float() / cfg.max_count)


def render_lidar(scene: TensorDictBase, cfg: LidarConfig | None = None, index: int = CURRENT_INDEX) -> torch.Tensor:
    """("obs", "lidar") of a scene: [1, H, W] float32 (see :func:`lidar_histogram`)."""
    cfg = (cfg or LidarConfig()).validate()
    return lidar_histogram(simulate_lidar(scene, cfg, index).returns(), cfg)
