"""BEV semantic targets: shape, classes, axis convention, a known box, the drivable area of
the map contract, the walkway band, future maps with the ego box at the candidate's pose,
and the batched ego stamper against a per-pose loop."""

from __future__ import annotations

import math

import pytest
import torch

from idol_rl.data.keys import CURRENT_INDEX, EGO_FRONT_LENGTH, EGO_REAR_LENGTH, EGO_WIDTH, LaneKind
from idol_rl.sensors import (
    BEVConfig,
    SensorConfigError,
    SensorInputError,
    bev_grid,
    bev_targets,
    box_mask,
    future_steps,
    stamp_ego,
)
from idol_rl.sensors.bev import EGO, ROAD, VEHICLE, WALKWAY, ego_box_centre, map_layer

SMALL = BEVConfig(resolution_m=0.5)  # 64 x 128


def test_shapes_and_classes(scene):
    out = bev_targets(scene)
    assert out["bev_semantic"].shape == (128, 256) and out["bev_semantic"].dtype == torch.int64
    assert out["bev_semantic_future"].shape == (4, 128, 256) and out["bev_scene_future"].shape == (4, 128, 256)
    for v in out.values():
        assert v.min() >= 0 and v.max() <= 7
    assert {0, 1, 3, 7} <= set(out["bev_semantic"].unique().tolist())
    assert (out["bev_scene_future"] != EGO).all()
    small = bev_targets(scene, BEVConfig(resolution_m=1.0, future_steps=2))
    assert small["bev_semantic"].shape == (32, 64) and small["bev_semantic_future"].shape == (2, 32, 64)


def test_ego_box_at_t0_follows_the_axis_convention(empty_scene):
    cur = bev_targets(empty_scene)["bev_semantic"]
    rows, cols = torch.nonzero(cur == EGO, as_tuple=True)
    # rows along x from 0 (the rear axle; the rear overhang is behind the map), columns along
    # y from -32 m; a pixel is in the box when its centre is
    n_side = math.floor(EGO_WIDTH / 2 / 0.25 + 0.5)  # pixel centres within half the width, per side
    assert rows.min() == 0 and rows.max() == math.floor(EGO_FRONT_LENGTH / 0.25 - 0.5)
    assert cols.min() == 128 - n_side and cols.max() == 127 + n_side
    assert EGO_REAR_LENGTH > 0 and len(rows) == (rows.max() + 1) * 2 * n_side  # (the part at x < 0 is off the map)


def test_known_box_10m_ahead(known_scene, empty_scene):
    cur = bev_targets(known_scene)["bev_semantic"]
    # the car covers x in [10, 14], y in [-1, 1]: rows 40..55, columns 124..131
    box = torch.zeros_like(cur, dtype=torch.bool)
    box[40:56, 124:132] = True
    assert torch.equal(cur == VEHICLE, box)
    assert (bev_targets(empty_scene)["bev_semantic"] != VEHICLE).all()
    fut = bev_targets(known_scene)["bev_semantic_future"]
    assert ((fut == VEHICLE) | (fut == EGO))[:, 40:56, 124:132].all()  # static: there at every future time


def test_road_is_the_drivable_area_of_the_map_contract(scene):
    shapely = pytest.importorskip("shapely")
    from shapely.ops import unary_union

    m = scene["world", "map"]
    shapes = []
    for i in torch.nonzero(m["lane_valid"] & (m["lane_kind"] == LaneKind.LANE))[:, 0].tolist():
        pts = m["lane_centerline"][i][m["lane_point_valid"][i]].double().numpy()
        shapes.append(shapely.LineString(pts).buffer(float(m["lane_width"][i]) / 2, cap_style="flat", join_style="round"))
    for g in torch.nonzero(m["area_valid"])[:, 0].tolist():
        shapes.append(shapely.Polygon(m["area_polygon"][g][m["area_vertex_valid"][g]].double().numpy()))
    area = unary_union(shapes)
    cfg = BEVConfig()
    xs, ys = bev_grid(cfg).centres(torch.float64)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    truth = torch.from_numpy(shapely.contains_xy(area, gx.numpy(), gy.numpy()))
    layer = map_layer(scene, cfg)
    road = (layer == ROAD) | (layer == 3)  # centrelines lie on the road
    agree = (road == truth).double().mean()
    assert agree > 0.995, f"road agrees with the shapely drivable area on {agree:.4f} of the pixels"
    # walkway: outside the drivable area, within 3 m of it
    walk = layer == WALKWAY
    assert walk.any() and not (walk & truth).any()
    d = torch.from_numpy(shapely.distance(area, shapely.points(gx[walk].numpy(), gy[walk].numpy())))
    assert d.max() <= 3.0 + 0.5


def test_future_map_has_the_ego_box_at_the_candidate_pose(empty_scene):
    cfg = BEVConfig()
    plan_idx, log_idx = future_steps(4)
    assert plan_idx.tolist() == [1, 3, 5, 7] and log_idx.tolist() == [CURRENT_INDEX + 10 * k for k in (1, 2, 3, 4)]
    candidate = torch.zeros(8, 3)
    candidate[:, 0] = torch.linspace(2.0, 16.0, 8)
    candidate[:, 1] = torch.linspace(0.5, 4.0, 8)
    candidate[:, 2] = torch.linspace(0.05, 0.4, 8)
    fut = bev_targets(empty_scene, cfg, trajectory=candidate)["bev_semantic_future"]
    for u, p in enumerate(plan_idx.tolist()):
        pose = candidate[p]
        expect = box_mask(ego_box_centre(pose), pose[2], 5.176, EGO_WIDTH, bev_grid(cfg))
        assert torch.equal(fut[u] == EGO, expect), f"future map {u}: the ego box is not at plan pose {p}"
        # the centre pixel of the box holds the ego
        row, col = bev_grid(cfg).pixel_of(ego_box_centre(pose))
        assert fut[u, row, col] == EGO


def test_batched_stamping_equals_a_per_pose_loop():
    cfg = SMALL
    grid = bev_grid(cfg)
    h, w = grid.shape
    gen = torch.Generator().manual_seed(0)
    b, k, u = 3, 5, 4
    layers = torch.randint(0, 7, (b, u, h, w), generator=gen)
    poses = torch.rand(b, k, u, 3, generator=gen) * torch.tensor([40.0, 70.0, 2 * math.pi]) - torch.tensor([4.0, 35.0, math.pi])
    poses[0, 0, 0] = torch.tensor([0.0, 0.0, 0.0])  # at the origin, half off the map
    poses[0, 1, 0] = torch.tensor([31.5, 31.9, 0.7])  # at a corner
    poses[0, 2, 0] = torch.tensor([100.0, 0.0, 0.0])  # off the map entirely
    before = layers.clone()
    out = stamp_ego(layers[:, None], poses, cfg)  # [B, K, U, H, W]
    assert out.shape == (b, k, u, h, w) and torch.equal(layers, before)
    for i in range(b):
        for j in range(k):
            for t in range(u):
                ref = layers[i, t].clone()
                ref[box_mask(ego_box_centre(poses[i, j, t]), poses[i, j, t, 2], 5.176, EGO_WIDTH, grid)] = EGO
                assert torch.equal(out[i, j, t], ref), (i, j, t)
    assert (out[0, 2, 0] == layers[0, 0]).all()  # off the map: nothing stamped
    one = stamp_ego(layers, poses[:, 0], cfg)  # [B, U, H, W] with [B, U, 3]
    assert torch.equal(one, out[:, 0])


def test_bad_input_gives_clear_errors(scene):
    with pytest.raises(SensorInputError, match=r"layers must have shape \[\.\.\., 64, 128\]"):
        stamp_ego(torch.zeros(2, 32, 64, dtype=torch.long), torch.zeros(2, 3), SMALL)
    with pytest.raises(SensorInputError, match=r"poses must have shape \[\.\.\., 3\]"):
        stamp_ego(torch.zeros(2, 64, 128, dtype=torch.long), torch.zeros(2, 2), SMALL)
    with pytest.raises(SensorInputError, match="do not broadcast"):
        stamp_ego(torch.zeros(2, 64, 128, dtype=torch.long), torch.zeros(3, 3), SMALL)
    with pytest.raises(SensorInputError, match="layers are on meta, poses on cpu"):
        stamp_ego(torch.zeros(2, 64, 128, dtype=torch.long, device="meta"), torch.zeros(2, 3), SMALL)
    with pytest.raises(SensorInputError, match=r"trajectory must have shape \[8, 3\]"):
        bev_targets(scene, SMALL, trajectory=torch.zeros(4, 3))
    with pytest.raises(SensorConfigError, match="future_steps=3"):
        BEVConfig(future_steps=3).validate()
    with pytest.raises(SensorConfigError, match="object_classes"):
        BEVConfig(object_classes=(5, 6)).validate()
