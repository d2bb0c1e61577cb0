"""Front camera: shape, dtype, a known box 10 m ahead in the right pixels, the road, lane
markings and sky where they belong, z-buffer, stitched views, determinism and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from idol_rl.data.keys import ObjectClass
from idol_rl.sensors import CameraConfig, SensorConfigError, SensorInputError, camera_rays, render_camera
from tests.sensors.conftest import CAR_10M, with_objects

SMALL = CameraConfig(size=(64, 256), map_resolution_m=0.2)


def _is_blue(px: torch.Tensor) -> bool:
    r, g, b = (int(v) for v in px)
    return b > r + 30 and b > g + 20


def _is_grey(px: torch.Tensor) -> bool:
    r, g, b = (int(v) for v in px)
    return max(r, g, b) - min(r, g, b) < 20


def test_shape_dtype_and_default_size(scene):
    img = render_camera(scene)  # the paper's 256 x 1024
    assert img.shape == (3, 256, 1024) and img.dtype == torch.uint8
    assert not _is_grey(img[:, 0, 512]) and int(img[2, 0, 512]) > int(img[0, 0, 512])  # sky at the top
    assert _is_grey(img[:, 255, 512]) and int(img[:, 255, 512].max()) < 120  # asphalt under the camera
    small = render_camera(scene, SMALL)
    assert small.shape == (3, 64, 256) and small.dtype == torch.uint8


def test_known_box_10m_ahead_lands_in_the_right_pixels(known_scene, empty_scene):
    cfg = SMALL
    img, empty = render_camera(known_scene, cfg), render_camera(empty_scene, cfg)
    # centre view: columns 85..170, focal length 43 / tan(25 deg); the rear face is 8.5 m
    # from the camera, its top (1.6 m) at camera height: rows from the horizon (32) down to
    # 32 + f 1.6 / 8.5, columns 128 -/+ f 1.0 / 8.5
    f = 43 / math.tan(math.radians(25))
    bottom, half = 32 + f * 1.6 / 8.5, f * 1.0 / 8.5
    assert _is_blue(img[:, 40, 128]) and _is_grey(empty[:, 40, 128])
    changed = (img != empty).any(0)  # [H, W]
    rows, cols = torch.nonzero(changed, as_tuple=True)
    assert rows.min() >= 31 and rows.max() <= math.ceil(bottom)
    assert cols.min() >= math.floor(128 - half - 1) and cols.max() <= math.ceil(128 + half + 1)
    assert changed[33:int(bottom) - 1, int(128 - half + 1):int(128 + half - 1)].all()


def test_nearer_box_hides_farther_one(known_scene, scene):
    far = (25.0, 0.0, 0.0, 4.0, 2.0, 1.5, ObjectClass.PEDESTRIAN)  # lower, red, behind the car
    both = render_camera(with_objects(scene, [CAR_10M, far]), SMALL)
    car = render_camera(known_scene, SMALL)
    assert torch.equal(both, car)  # wholly hidden by the car (its top is below the camera's view over the car)
    alone = render_camera(with_objects(scene, [far]), SMALL)
    red = (alone[0].int() > alone[2].int() + 30).sum()
    assert red > 0


def test_road_markings_and_views(scene):
    img = render_camera(scene, CameraConfig(size=(128, 512)))
    lower = img[:, 70:, :]
    white = (lower.int().min(0).values > 200).sum()
    assert white > 20  # lane-edge markings
    rays = camera_rays(CameraConfig(size=(128, 512)))
    assert rays.shape == (128, 512, 3) and torch.allclose(rays.norm(dim=-1), torch.ones(128, 512, dtype=rays.dtype))
    az = torch.atan2(rays[64, :, 1], rays[64, :, 0])
    assert (az[:-1] >= az[1:]).all()  # the image sweeps from left (+y) to right
    assert math.degrees(az[0] - az[-1]) == pytest.approx(150.0, abs=1.0)


def test_deterministic(scene):
    assert torch.equal(render_camera(scene, SMALL), render_camera(scene, SMALL))


def test_bad_input_gives_clear_errors(scene):
    with pytest.raises(SensorConfigError, match="horizontal_fov_deg / num_views"):
        CameraConfig(horizontal_fov_deg=200.0, num_views=1).validate()
    with pytest.raises(SensorConfigError, match="num_views"):
        CameraConfig(size=(8, 8), num_views=5).validate()
    with pytest.raises(SensorInputError, match="batch size"):
        render_camera(torch.stack([scene, scene]), SMALL)
    broken = scene.exclude(("world", "map", "lane_width"))
    with pytest.raises(SensorInputError, match="'world.map.lane_width'"):
        render_camera(broken, SMALL)


def test_lane_lines_are_dashed_between_lanes_and_solid_at_the_road_edge(scene):
    import numpy as np

    from idol_rl.sensors.grid import Grid
    from idol_rl.sensors.map_raster import SceneMap, drivable_mask, lane_markings

    m = SceneMap.of(scene)
    grid = Grid(-20.0, 60.0, -30.0, 30.0, 0.1)
    lines = lane_markings(m, drivable_mask(m, grid, areas=False), grid)
    lengths = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in lines])
    dashes = (lengths > 1.5) & (lengths <= 3.0 + 1e-6)
    assert dashes.sum() >= 5  # 3 m of paint every 12 m between lanes
    assert lengths.max() > 15.0  # solid lines along the outer edges
