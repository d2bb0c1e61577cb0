"""SyntheticBlobs' camera calibration: a point on a view's axis projects to its principal
point, one on the view's edge to its image border; the LiDAR frame is the rear-axle frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idol_rl.sensors.blobs import FRONT_CAMERAS, SyntheticBlobs
from idol_rl.sensors.config import CameraConfig


def project(cal, point):
    cam = cal["sensor2lidar_rotation"].T @ (np.asarray(point) - cal["sensor2lidar_translation"])  # LiDAR -> camera
    uvw = cal["cam_intrinsic"] @ cam
    return uvw[:2] / uvw[2], cam[2]


@pytest.mark.parametrize("view", range(3))
def test_views_look_where_the_renderer_looks(view):
    blobs = SyntheticBlobs()
    cal = blobs.calibration()[FRONT_CAMERAS[view]]
    cfg = blobs.camera
    per_view = math.radians(cfg.horizontal_fov_deg / cfg.num_views)
    yaw = (1 - view) * per_view  # CAM_L0 looks left (+y)
    centre = np.asarray(cfg.position)
    (u, v), depth = project(cal, centre + 10 * np.array([math.cos(yaw), math.sin(yaw), 0.0]))
    w = cfg.view_columns()[view][1] - cfg.view_columns()[view][0]
    assert depth == pytest.approx(10) and u == pytest.approx(w / 2) and v == pytest.approx(cfg.size[0] / 2)
    (u, _), _ = project(cal, centre + 10 * np.array([math.cos(yaw + per_view / 2), math.sin(yaw + per_view / 2), 0.0]))
    assert u == pytest.approx(0.0, abs=1e-9)  # the view's left edge
    (_, v), _ = project(cal, centre + np.array([10 * math.cos(yaw), 10 * math.sin(yaw), 1.0]))
    assert v < cfg.size[0] / 2  # up in the world is up in the image


def test_only_three_views_are_blobs():
    with pytest.raises(ValueError, match="camera.num_views is 1"):
        SyntheticBlobs(camera=CameraConfig(size=(64, 128), horizontal_fov_deg=60.0, num_views=1))
