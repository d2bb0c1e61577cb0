"""BEV semantic targets ("target", "bev_semantic" / "bev_semantic_future") and the batched
ego-box stamper that makes the future map of any candidate trajectory during training.

Classes (MODEL_AND_LOSSES.md step 8, idol_rl.data.keys.NUM_BEV_CLASSES): 0 background,
1 road (drivable area), 2 walkway (our maps have none: the band of ``walkway_width_m``
outside the drivable area), 3 centreline, 4 static object, 5 vehicle, 6 pedestrian, 7 ego
box. Axis convention: rows along x from ``x_range_m[0]``, columns along y from
``y_range_m[0]`` (idol_rl.sensors.config). A pixel belongs to a box when its centre lies in
the box (boundary included).

The future map of state u = 1..U (t_u = u * 4 s / U) is a *scene layer* (map and objects
at t_u, no ego) plus the ego box at the pose of plan step u * 8 / U of a trajectory; the
scene layers are rendered once per scene (feature cache) and :func:`stamp_ego` puts the ego
box of any [B, K, U] candidate poses on them in one batched call.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import (
    CURRENT_INDEX,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    NUM_LOG,
    PLAN_STEPS,
    PLAN_STRIDE,
    BEVClass,
)
from idol_rl.sensors.config import BEVConfig
from idol_rl.sensors.grid import Grid, SensorInputError, _get, check_single_scene, objects_at
from idol_rl.sensors.map_raster import SceneMap, centerlines, drivable_mask, polylines_mask, walkway_mask

BACKGROUND, ROAD, WALKWAY, CENTERLINE, STATIC, VEHICLE, PEDESTRIAN, EGO = (int(c) for c in BEVClass)  # idol_rl.data.keys


def bev_grid(cfg: BEVConfig) -> Grid:
    """The raster of the BEV semantic map."""
    return Grid(cfg.x_range_m[0], cfg.x_range_m[1], cfg.y_range_m[0], cfg.y_range_m[1], cfg.resolution_m)


def future_steps(num_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For U = ``num_steps`` imagined states: the plan pose index [U] (0..7) of state
    u = 1..U, at t = u * 4 s / U, and the matching log index [U]."""
    if num_steps < 1 or PLAN_STEPS % num_steps:
        raise ValueError(f"future steps U={num_steps} must divide the {PLAN_STEPS} plan poses (1, 2, 4 or 8)")
    plan = torch.arange(1, num_steps + 1) * (PLAN_STEPS // num_steps) - 1  # [U]
    return plan, CURRENT_INDEX + (plan + 1) * PLAN_STRIDE


def map_layer(scene: TensorDictBase, cfg: BEVConfig | None = None) -> torch.Tensor:
    """Classes 0..3 (background, road, walkway, centreline) of the scene's map: [H, W] int64."""
    cfg = (cfg or BEVConfig()).validate()
    check_single_scene(scene, "map_layer")
    grid = bev_grid(cfg)
    m = SceneMap.of(scene)
    drive = drivable_mask(m, grid)
    out = np.zeros(grid.shape, np.int64)
    out[walkway_mask(drive, grid, cfg.walkway_width_m) > 0] = WALKWAY
    out[drive > 0] = ROAD
    if cfg.centerline_width_m > 0:
        out[polylines_mask(centerlines(m), grid, cfg.centerline_width_m) > 0] = CENTERLINE
    return torch.from_numpy(out)


def _box_window(centre: torch.Tensor, heading: torch.Tensor, length: torch.Tensor, width: torch.Tensor, grid: Grid,
                max_half_diagonal: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pixels of a square window around each box and which of them the box covers.

    Args: centre [*, 2], heading [*], length and width broadcastable to [*] (metres).
    Returns: row [*, P], column [*, P] (may lie off the grid) and inside [*, P] (on the grid
    and centre in the box), P = (2 k + 1)^2 window pixels.
    """
    k = int(math.ceil(max_half_diagonal / grid.resolution)) + 1
    off = torch.arange(-k, k + 1, device=centre.device)
    d_row, d_col = torch.meshgrid(off, off, indexing="ij")
    r0, c0 = grid.pixel_of(centre)  # [*]
    row = r0[..., None] + d_row.reshape(-1)  # [*, P]
    col = c0[..., None] + d_col.reshape(-1)
    x = grid.x_min + (row.to(centre.dtype) + 0.5) * grid.resolution
    y = grid.y_min + (col.to(centre.dtype) + 0.5) * grid.resolution
    inside = _inside(x, y, centre[..., None, :], heading[..., None], length[..., None], width[..., None])
    h, w = grid.shape
    inside &= (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return row, col, inside


def _inside(x: torch.Tensor, y: torch.Tensor, centre: torch.Tensor, heading: torch.Tensor, length, width) -> torch.Tensor:
    """Points (x, y) in oriented boxes (closed); one formula for the stamper and its reference."""
    dx, dy = x - centre[..., 0], y - centre[..., 1]
    c, s = torch.cos(heading), torch.sin(heading)
    return ((c * dx + s * dy).abs() <= length / 2) & ((-s * dx + c * dy).abs() <= width / 2)


def box_mask(centre: torch.Tensor, heading: torch.Tensor, length, width, grid: Grid) -> torch.Tensor:
    """Full-grid reference rasteriser: [*, H, W] True where the pixel centre lies in the box
    (centre [*, 2], heading [*], length and width broadcastable to [*], metres)."""
    xs, ys = grid.centres(centre.dtype)
    x, y = xs[:, None], ys[None, :]  # [H, 1], [1, W]
    length = torch.as_tensor(length, dtype=centre.dtype).expand(heading.shape)
    width = torch.as_tensor(width, dtype=centre.dtype).expand(heading.shape)
    e = (...,) + (None, None)
    return _inside(x, y, centre[..., None, None, :], heading[e], length[e], width[e])


def ego_box_centre(poses: torch.Tensor) -> torch.Tensor:
    """Ego box centres [..., 2] of rear-axle poses [..., 3] (the centre is 1.461 m ahead)."""
    h = poses[..., 2]
    return poses[..., :2] + EGO_REAR_AXLE_TO_CENTER * torch.stack([torch.cos(h), torch.sin(h)], -1)


def stamp_ego(layers: torch.Tensor, poses: torch.Tensor, cfg: BEVConfig | None = None) -> torch.Tensor:
    """Paint the ego box (class 7) at rear-axle ``poses`` onto scene layers, batched.

    Args:
        layers: [*L, H, W] int64 scene layers (map and objects, no ego), e.g. [B, U, H, W].
        poses: [*P, 3] ego rear-axle poses (x, y, heading), current rear-axle frame, with *P
            broadcastable against *L, e.g. [B, K, U, 3] candidates at the U future times
            (take them with ``trajectory[..., future_steps(U)[0], :]``); use [B, 1, U, 3] and
            layers [B, 1, U, H, W] for one trajectory per scene.
        cfg: the grid the layers were rendered on (their H, W must match it).

    Works on any device (layers and poses on the same one).

    Returns:
        [*broadcast(L, P), H, W] of the layers' dtype: a new tensor, ``layers`` is not modified. The cost is
        one (2k + 1)^2 window per pose, k = ceil(2.83 m / resolution) + 1, plus the copy of
        the output.
    """
    cfg = cfg or BEVConfig()
    grid = bev_grid(cfg)
    h, w = grid.shape
    if layers.ndim < 2 or tuple(layers.shape[-2:]) != (h, w):
        raise SensorInputError(f"stamp_ego: layers must have shape [..., {h}, {w}] for this BEV grid, got {list(layers.shape)}")
    if poses.ndim < 1 or poses.shape[-1] != 3:
        raise SensorInputError(f"stamp_ego: poses must have shape [..., 3] (x, y, heading), got {list(poses.shape)}")
    try:
        batch = torch.broadcast_shapes(layers.shape[:-2], poses.shape[:-1])
    except RuntimeError:
        raise SensorInputError(f"stamp_ego: layers {list(layers.shape)} (batch {list(layers.shape[:-2])}) and poses "
                               f"{list(poses.shape)} (batch {list(poses.shape[:-1])}) do not broadcast") from None
    out = layers.expand(*batch, h, w).clone()  # [*batch, H, W]
    poses = poses.expand(*batch, 3).reshape(-1, 3)  # [N, 3]
    diag = math.hypot(EGO_LENGTH / 2, EGO_WIDTH / 2)
    dt = poses.dtype if poses.is_floating_point() else torch.float32
    if poses.device != layers.device:
        raise SensorInputError(f"stamp_ego: layers are on {layers.device}, poses on {poses.device}")
    size = torch.tensor([EGO_LENGTH, EGO_WIDTH], dtype=dt, device=poses.device)
    row, col, inside = _box_window(ego_box_centre(poses.to(dt)), poses[:, 2].to(dt), size[0], size[1], grid, diag)  # [N, P]
    n = torch.arange(poses.shape[0], device=poses.device)[:, None]
    flat = ((n * h + row) * w + col)[inside]
    out.view(-1)[flat] = EGO
    return out


def scene_layer(scene: TensorDictBase, index: int, cfg: BEVConfig | None = None, base: torch.Tensor | None = None) -> torch.Tensor:
    """Map and objects at log ``index``, without the ego: [H, W] int64.

    ``base`` is the scene's :func:`map_layer` when the caller already has it."""
    cfg = (cfg or BEVConfig()).validate()
    grid = bev_grid(cfg)
    out = (map_layer(scene, cfg) if base is None else base).clone()
    boxes = objects_at(scene, index)
    if len(boxes) == 0:
        return out
    cls = torch.tensor(cfg.object_classes)[boxes.cls.clamp(0, len(cfg.object_classes) - 1)]  # [N] BEV classes
    diag = float((boxes.size[:, :2] / 2).norm(dim=-1).max())
    row, col, inside = _box_window(boxes.centre, boxes.heading, boxes.size[:, 0], boxes.size[:, 1], grid, diag)  # [N, P]
    h, w = grid.shape
    flat = row * w + col
    for c in sorted(set(cls.tolist())):  # NAVSIM's order: higher classes paint over lower ones
        if c == BACKGROUND:
            continue
        out.view(-1)[flat[(cls == c)[:, None] & inside]] = c
    return out


def bev_targets(scene: TensorDictBase, cfg: BEVConfig | None = None, trajectory: torch.Tensor | None = None
                ) -> dict[str, torch.Tensor]:
    """BEV semantic targets of one scene.

    Args:
        trajectory: [8, 3] rear-axle poses the future ego boxes stand at (default the
            expert's, ("expert", "trajectory")).

    Returns:
        ``bev_semantic`` [H, W] (t = 0, ego at its current pose), ``bev_semantic_future``
        [U, H, W] (objects at t_u, ego box at the trajectory's pose) and
        ``bev_scene_future`` [U, H, W] (the same without the ego, for :func:`stamp_ego`);
        int64 classes 0..7.
    """
    cfg = (cfg or BEVConfig()).validate()
    check_single_scene(scene, "bev_targets")
    if trajectory is None:
        trajectory = _get(scene, ("expert", "trajectory"), (PLAN_STEPS, 3))
    elif tuple(trajectory.shape) != (PLAN_STEPS, 3):
        raise SensorInputError(f"bev_targets: trajectory must have shape [{PLAN_STEPS}, 3], got {list(trajectory.shape)}")
    ego_now = _get(scene, ("world", "ego", "pose"), (NUM_LOG, 3))[CURRENT_INDEX]
    base = map_layer(scene, cfg)
    plan_idx, log_idx = future_steps(cfg.future_steps)
    current = stamp_ego(scene_layer(scene, CURRENT_INDEX, cfg, base), ego_now.float(), cfg)
    scene_future = torch.stack([scene_layer(scene, int(i), cfg, base) for i in log_idx])  # [U, H, W]
    future = stamp_ego(scene_future, trajectory[plan_idx].float(), cfg)  # [U, H, W]
    return {"bev_semantic": current, "bev_semantic_future": future, "bev_scene_future": scene_future}
