"""SyntheticBlobs' camera calibration: a point on a view's axis projects to its principal
point, one on the view's edge to the edge TransFuser's crop keeps; the LiDAR frame is the
rear-axle frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idol_rl.sensors.blobs import FRONT_CAMERAS, SIDE_BORDER, SyntheticBlobs
from idol_rl.sensors.config import CameraConfig
from idol_rl.sensors.files import CROP_ROWS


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
    side = SIDE_BORDER[FRONT_CAMERAS[view]]  # the file holds the view inside TransFuser's crop border
    assert depth == pytest.approx(10) and u == pytest.approx(side + w / 2) and v == pytest.approx(CROP_ROWS + cfg.size[0] / 2)
    (u, _), _ = project(cal, centre + 10 * np.array([math.cos(yaw + per_view / 2), math.sin(yaw + per_view / 2), 0.0]))
    assert u == pytest.approx(side, abs=1e-9)  # the view's left edge: the first column TransFuser keeps
    (_, v), _ = project(cal, centre + np.array([10 * math.cos(yaw), 10 * math.sin(yaw), 1.0]))
    assert v < CROP_ROWS + cfg.size[0] / 2  # up in the world is up in the image


def test_only_three_views_are_blobs():
    with pytest.raises(ValueError, match="camera.num_views is 1"):
        SyntheticBlobs(camera=CameraConfig(size=(64, 128), horizontal_fov_deg=60.0, num_views=1))


def test_transfusers_crop_of_the_files_gives_back_the_stitched_render(scene):
    """Each view's file is the view inside TransFuser's crop border, so TransFuser's crop and
    stitch of the three JPEGs is the stitched render (up to JPEG: mean |error| < 1 grey level)."""
    import cv2
    import torch

    from idol_rl.sensors.camera import render_camera
    from idol_rl.sensors.files import stitch_front_cameras

    blobs = SyntheticBlobs()
    _, views = blobs.render(scene)
    images = {cam: cv2.imdecode(np.frombuffer(v, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for cam, v in views.items()}
    stitched = stitch_front_cameras(images, blobs.camera.size)
    error = (stitched.int() - render_camera(scene, blobs.camera).int()).abs().float()
    assert stitched.shape == (3, 256, 1024) and stitched.dtype == torch.uint8 and error.mean() < 1.0
