"""Front camera ("obs", "camera"): stitched pinhole views rendered by ray casting.

Every pixel casts one ray; the nearest of the object boxes (z-buffer over box faces) and
the ground plane wins. Ground points take the colour of the map raster under them (road,
walkway band, lane-edge markings, off-road); boxes take their class colour, shaded by the
face they show (roof, sides, ends). Everything fades toward a haze colour with distance,
and rays that hit nothing within ``max_distance_m`` show the sky.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX, ObjectClass
from idol_rl.sensors.config import CameraConfig
from idol_rl.sensors.grid import Grid, check_single_scene, objects_at
from idol_rl.sensors.map_raster import SceneMap, add_areas, drivable_mask, lane_markings, polylines_mask, walkway_mask
from idol_rl.sensors.raycast import cast_boxes

#: walkway band drawn beside the road in the camera (the BEV target's definition)
WALKWAY_WIDTH_M = 3.0

#: RGB colours of the ground layers: off-road, road, walkway, marking
GROUND_COLOURS = torch.tensor([[88, 110, 70], [72, 72, 78], [150, 146, 140], [235, 235, 225]], dtype=torch.float32)
GROUND_OFFROAD, GROUND_ROAD, GROUND_WALKWAY, GROUND_MARKING = 0, 1, 2, 3

#: RGB colour of each idol_rl.data.ObjectClass
OBJECT_COLOURS = torch.tensor([
    [40, 90, 200],  # vehicle
    [220, 40, 40],  # pedestrian
    [240, 150, 20],  # bicycle
    [255, 110, 0],  # traffic cone
    [230, 210, 40],  # barrier
    [250, 190, 60],  # construction-zone sign
    [170, 80, 190],  # generic object
], dtype=torch.float32)
assert OBJECT_COLOURS.shape[0] == len(ObjectClass)

#: brightness of each face kind (FACE_END, FACE_SIDE, FACE_TOP): light from above and ahead
FACE_SHADE = torch.tensor([0.70, 0.85, 1.0])
HAZE = torch.tensor([200, 205, 210], dtype=torch.float32)
SKY_ZENITH = torch.tensor([90, 140, 210], dtype=torch.float32)


def camera_rays(cfg: CameraConfig) -> torch.Tensor:
    """Unit ray directions [H, W, 3] (float64) of the stitched views in the rear-axle frame."""
    return _camera_rays(cfg).clone()


@functools.lru_cache(maxsize=8)
def _camera_rays(cfg: CameraConfig) -> torch.Tensor:
    # cached per (frozen, hashable) configuration: every scene of a cache shares the rays
    h = cfg.size[0]
    n = cfg.num_views
    fov_v = math.radians(cfg.horizontal_fov_deg / n)
    row = torch.arange(h, dtype=torch.float64) + 0.5 - h / 2  # [H] below the optical axis
    p = math.radians(cfg.pitch_deg)
    fwd = torch.tensor([math.cos(p), 0.0, -math.sin(p)], dtype=torch.float64)  # pitched down by p
    up = torch.tensor([math.sin(p), 0.0, math.cos(p)], dtype=torch.float64)
    left = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    views = []
    for v, (start, stop) in enumerate(cfg.view_columns()):
        wv = stop - start
        f = (wv / 2) / math.tan(fov_v / 2)  # focal length (px) of this view
        col = torch.arange(wv, dtype=torch.float64) + 0.5 - wv / 2  # [Wv] right of the optical axis
        d = f * fwd + (-col)[None, :, None] * left + (-row)[:, None, None] * up  # [H, Wv, 3]
        yaw = ((n - 1) / 2 - v) * fov_v  # the leftmost view looks left
        cy, sy = math.cos(yaw), math.sin(yaw)
        rot = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        views.append(d @ rot.T)
    d = torch.cat(views, 1)  # [H, W, 3]
    return d / d.norm(dim=-1, keepdim=True)


def _ground_grid(cfg: CameraConfig) -> Grid:
    """The ground the views can see within max_distance_m, at map_resolution_m."""
    x0, y0, _ = cfg.position
    r, half = cfg.max_distance_m, math.radians(min(cfg.horizontal_fov_deg / 2 + 5.0, 180.0))
    back = min(0.0, r * math.cos(half)) - 2.0
    side = r * math.sin(min(half, math.pi / 2)) + 2.0
    res = cfg.map_resolution_m
    snap = lambda v: math.floor(v / res) * res  # noqa: E731  (whole pixels)
    return Grid(snap(x0 + back), snap(x0 + back) + math.ceil((r - back + 2.0) / res) * res,
                snap(y0 - side), snap(y0 - side) + math.ceil(2 * side / res) * res, res)


def ground_layers(scene: TensorDictBase, cfg: CameraConfig) -> tuple[Grid, torch.Tensor]:
    """The ground raster the camera reads: [H_g, W_g] int64 of GROUND_* values."""
    grid = _ground_grid(cfg)
    m = SceneMap.of(scene)
    lanes = drivable_mask(m, grid, areas=False)
    drive = add_areas(lanes.copy(), m, grid)
    out = np.zeros(grid.shape, np.int64)
    out[walkway_mask(drive, grid, WALKWAY_WIDTH_M) > 0] = GROUND_WALKWAY
    out[drive > 0] = GROUND_ROAD
    out[polylines_mask(lane_markings(m, lanes, grid), grid, cfg.marking_width_m) > 0] = GROUND_MARKING
    return grid, torch.from_numpy(out)


def render_camera(scene: TensorDictBase, cfg: CameraConfig | None = None, index: int = CURRENT_INDEX) -> torch.Tensor:
    """("obs", "camera") of a scene at log ``index``: [3, H, W] uint8 RGB, row 0 at the top.

    Deterministic (no noise, no random textures)."""
    cfg = (cfg or CameraConfig()).validate()
    check_single_scene(scene, "render_camera")
    h, w = cfg.size
    origin = torch.tensor(cfg.position, dtype=torch.float32)
    dirs = _camera_rays(cfg).reshape(-1, 3).float()  # [R, 3] (a copy: the cached rays stay float64)

    boxes = objects_at(scene, index)
    t_box, i_box, face = cast_boxes(origin, dirs, boxes, cfg.max_distance_m)  # [R]

    down = dirs[:, 2] < 0
    t_ground = torch.where(down, origin[2] / (-dirs[:, 2]).clamp_min(1e-12), torch.full_like(dirs[:, 2], float("inf")))
    grid, layers = ground_layers(scene, cfg)
    gp = origin[:2] + t_ground.clamp_max(1e6)[:, None] * dirs[:, :2]  # [R, 2]
    row, col = grid.pixel_of(gp)
    gh, gw = grid.shape
    inside = down & (row >= 0) & (row < gh) & (col >= 0) & (col < gw)
    g = torch.where(inside, layers[row.clamp(0, gh - 1), col.clamp(0, gw - 1)], GROUND_OFFROAD)
    ground_rgb = GROUND_COLOURS[g]  # [R, 3]

    obj_rgb = torch.zeros_like(ground_rgb)
    if len(boxes):
        obj_rgb = OBJECT_COLOURS[boxes.cls.clamp(0, len(ObjectClass) - 1)[i_box.clamp_min(0)]] * FACE_SHADE[face][:, None]

    is_box = t_box < t_ground
    t = torch.where(is_box, t_box, t_ground)
    rgb = torch.where(is_box[:, None], obj_rgb, ground_rgb)
    fade = torch.exp(-t / cfg.fog_distance_m).float()[:, None]
    rgb = rgb * fade + HAZE * (1 - fade)
    sky = ~torch.isfinite(t) | (t > cfg.max_distance_m)
    up = dirs[:, 2].clamp(0, 1).float()[:, None] ** 0.5
    rgb = torch.where(sky[:, None], HAZE * (1 - up) + SKY_ZENITH * up, rgb)
    return rgb.round().clamp(0, 255).to(torch.uint8).reshape(h, w, 3).permute(2, 0, 1).contiguous()
