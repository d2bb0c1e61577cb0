"""Simulated LiDAR and the TransFuser histogram: shapes, ranges, pixel convention, a known
box, occlusion, range limit, kerbs, determinism and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from idol_rl.data.keys import ObjectClass
from idol_rl.sensors import (
    LidarConfig,
    SensorConfigError,
    SensorInputError,
    lidar_histogram,
    render_lidar,
    simulate_lidar,
)
from idol_rl.sensors.lidar import HIT_GROUND, HIT_KERB, HIT_NONE, HIT_OBJECT
from tests.sensors.conftest import CAR_10M, with_objects

#: a coarse sensor keeps the tests fast; geometry is the same as the default's
FAST = LidarConfig(azimuth_resolution_deg=0.5, num_beams=32)


def test_histogram_shape_dtype_and_values(scene):
    h = render_lidar(scene, FAST)
    assert h.shape == (1, 256, 256) and h.dtype == torch.float32
    assert h.min() >= 0 and h.max() <= 1 and h.max() > 0
    assert torch.allclose(h * 5, (h * 5).round())  # counts clipped at 5, divided by 5
    small = render_lidar(scene, LidarConfig(azimuth_resolution_deg=0.5, num_beams=32, pixels_per_m=1.0))
    assert small.shape == (1, 64, 64)


def test_histogram_pixel_convention_clip_and_height_filter():
    cfg = LidarConfig()
    pts = torch.tensor(
        [[0.1, 0.1, 1.0]] * 7  # 7 points in one pixel: clipped at 5 -> 1.0
        + [[10.1, 0.1, 1.0]]  # 10 m ahead: row (10 + 32) * 4 = 168, column 128
        + [[0.1, -20.1, 1.0]] * 2  # 20 m to the right: column (-20.1 + 32) * 4 = 47
        + [[-31.9, 31.9, 0.5]]  # corner: row 0, last column
        + [[5.0, 5.0, 0.15], [32.0, 0.0, 1.0], [0.0, -32.1, 1.0], [float("nan")] * 3]  # too low, outside, NaN
    )
    h = lidar_histogram(pts, cfg)[0]
    assert h[128, 128] == 1.0
    assert h[168, 128] == pytest.approx(0.2)
    assert h[128, 47] == pytest.approx(0.4)
    assert h[0, 255] == pytest.approx(0.2)
    assert h.sum() == pytest.approx(1.0 + 0.2 + 0.4 + 0.2)


def test_histogram_centre_shift_trades_range_behind_for_range_ahead():
    cfg = LidarConfig(pixels_per_m=1.0, center_x_m=24.0)  # x in [-8, 56], y in [-32, 32]: 64 x 64
    pts = torch.tensor([[50.5, 0.5, 1.0], [-7.5, 0.5, 1.0], [-8.5, 0.5, 1.0], [0.5, 0.5, 1.0]])
    h = lidar_histogram(pts, cfg)[0]
    assert h.shape == (64, 64)
    assert h[58, 32] == pytest.approx(0.2)  # 50.5 m ahead: row 50.5 + 8
    assert h[0, 32] == pytest.approx(0.2)  # the back edge at -8 m
    assert h[8, 32] == pytest.approx(0.2)  # the sensor's own pixel, row 8
    assert h.sum() == pytest.approx(0.6)  # -8.5 m lies behind the grid
    with pytest.raises(SensorConfigError, match="center_x_m=40.0 must lie within"):
        LidarConfig(range_m=32.0, center_x_m=40.0).validate()


def test_known_box_10m_ahead_lands_in_the_right_pixels(known_scene):
    scan = simulate_lidar(known_scene, FAST)
    obj = scan.points[scan.kind == HIT_OBJECT]  # [n, 3]
    assert obj.shape[0] > 50
    assert (scan.object[scan.kind == HIT_OBJECT] == 0).all()
    # the sensor sees the rear face (x = 10) and the roof (z = 1.6) of the box, nothing else
    assert obj[:, 0].min() == pytest.approx(10.0, abs=1e-3)
    assert (obj[:, 0] <= 14.0 + 1e-3).all() and (obj[:, 1].abs() <= 1.0 + 1e-3).all()
    assert (obj[:, 2] >= -1e-4).all() and (obj[:, 2] <= 1.6 + 1e-4).all()
    h = lidar_histogram(scan.returns(), FAST)[0]
    box = h[168:184, 124:132]  # x in [10, 14), y in [-1, 1)
    assert box[0].sum() > 0  # the rear face row (x in [10, 10.25))
    assert h[168:184, 124:132].sum() == pytest.approx(h[160:192, 116:140].sum())  # nothing leaks around it
    empty = render_lidar(with_objects(known_scene, []), FAST)[0]
    assert empty[168:184, 124:132].sum() == 0


def test_occlusion_nearest_hit_per_ray(scene):
    behind = (20.0, 0.0, 0.0, 4.0, 2.0, 1.0, ObjectClass.VEHICLE)  # low box in the shadow of the car
    both = simulate_lidar(with_objects(scene, [CAR_10M, behind]), FAST)
    alone = simulate_lidar(with_objects(scene, [behind]), FAST)
    assert (alone.object == 0).sum() > 20
    assert (both.object == 1).sum() == 0  # fully hidden behind the car
    # rays that hit the car in both scenes are identical; no ray sees through a box
    car_only = simulate_lidar(with_objects(scene, [CAR_10M]), FAST)
    assert torch.equal(car_only.kind == HIT_OBJECT, both.kind == HIT_OBJECT)


def test_ground_kerb_and_range_limit(scene):
    scan = simulate_lidar(scene, FAST)
    ground = scan.points[scan.kind == HIT_GROUND]
    assert ground.shape[0] > 0 and (ground[:, 2] == 0).all()
    kerb = scan.points[scan.kind == HIT_KERB]
    assert kerb.shape[0] > 0 and (kerb[:, 2] >= -1e-4).all() and (kerb[:, 2] <= FAST.kerb_height_m + 1e-4).all()
    assert torch.isnan(scan.points[scan.kind == HIT_NONE]).all()
    origin = torch.tensor(FAST.position)
    assert (scan.returns() - origin).norm(dim=-1).max() <= FAST.max_range_m + 1e-3
    short = LidarConfig(azimuth_resolution_deg=0.5, num_beams=32, max_range_m=20.0)
    assert (simulate_lidar(scene, short).returns() - origin).norm(dim=-1).max() <= 20.0 + 1e-3
    # without a kerb, the road edge gives no returns above the ground
    flat = simulate_lidar(with_objects(scene, []), LidarConfig(azimuth_resolution_deg=0.5, num_beams=32, kerb_height_m=0.0))
    assert (flat.kind == HIT_KERB).sum() == 0 and lidar_histogram(flat.returns(), FAST).sum() == 0


def test_explicit_beam_elevations(known_scene):
    from idol_rl.sensors.lidar import beam_directions

    cfg = LidarConfig(azimuth_resolution_deg=1.0, elevation_angles_deg=(-3.0, -30.0))
    elev, az = beam_directions(cfg)
    assert torch.allclose(torch.rad2deg(elev), torch.tensor([-30.0, -3.0], dtype=elev.dtype)) and az.numel() == 360
    scan = simulate_lidar(known_scene, cfg)
    assert scan.points.shape == (2, 360, 3)
    # the -30 deg beam meets the ground 3.3 m out; the -3 deg beam hits the car's rear face at azimuth 0
    assert scan.kind[0, 0] == HIT_GROUND and scan.points[0, 0, 0] == pytest.approx(1.461 + 1.9 / math.tan(math.radians(30)), abs=1e-3)
    assert scan.kind[1, 0] == HIT_OBJECT and scan.points[1, 0, 0] == pytest.approx(10.0, abs=1e-4)
    assert scan.points[1, 0, 2] == pytest.approx(1.9 - (10.0 - 1.461) * math.tan(math.radians(3)), abs=1e-4)


def test_deterministic(scene):
    assert torch.equal(render_lidar(scene, FAST), render_lidar(scene, FAST))


def test_bad_input_gives_clear_errors(scene):
    with pytest.raises(SensorInputError, match=r"points must have shape \[N, 3\], got \[4, 2\]"):
        lidar_histogram(torch.zeros(4, 2))
    with pytest.raises(SensorInputError, match="batch size"):
        render_lidar(torch.stack([scene, scene]), FAST)
    broken = scene.clone()
    broken["world", "objects", "size"] = torch.zeros(3, 2)
    with pytest.raises(SensorInputError, match=r"'world.objects.size': expected shape \[\d+, 3\]"):
        render_lidar(broken, FAST)
    with pytest.raises(SensorConfigError, match="whole number of pixels"):
        LidarConfig(pixels_per_m=3.3).validate()
    with pytest.raises(SensorConfigError, match="elevations"):
        LidarConfig(elevation_min_deg=10.0, elevation_max_deg=5.0).validate()
