"""The synthetic sensors as the files of a NAVSIM log: a LiDAR sweep's points and the three
front camera views as JPEG bytes, with the views' calibration (what
:func:`idol_rl.worlds.navsim.export_scenes` writes with ``sensor_blobs``).

The renderers place the sensors at the ego's pose at t = 0, so only the current frame is
rendered (NAVSIM's TransFuser reads no other). Frames (NAVSIM's conventions): the LiDAR
frame is the current rear-axle frame, z above the ground; a camera's axes are x right,
y down, z forward; ``sensor2lidar_rotation`` maps camera axes to LiDAR axes and
``sensor2lidar_translation`` is the camera centre in the LiDAR frame (m).

Each view's file is the view with the border TransFuser's feature builder cuts away
(:data:`idol_rl.sensors.files.CROP_ROWS` rows at top and bottom, ``CROP_SIDE`` columns at
each side of CAM_L0 and CAM_R0) added around it, so that TransFuser's crop and stitch of
the three files (NAVSIM's own code or :func:`idol_rl.sensors.files.stitch_front_cameras`)
gives back the stitched render. The border is the view's edge pixels repeated (not
rendered: no model sees it); the intrinsics' principal point is the centre of the file's
image, so the calibration holds for every pixel of the view inside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from tensordict import TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX
from idol_rl.sensors.config import CameraConfig, LidarConfig
from idol_rl.sensors.files import CROP_ROWS, STITCHED

#: the three views of the stitched front image, left to right, as NAVSIM names the cameras
FRONT_CAMERAS = tuple(cam for cam, _ in STITCHED)
#: columns of TransFuser's crop at each side of each view's file
SIDE_BORDER = dict(STITCHED)
#: camera axes (x right, y down, z forward) in a LiDAR frame looking along +x (x fwd, y left, z up)
_CAMERA_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class SyntheticBlobs:
    """Renders one scene's current-frame LiDAR points and front views (JPEG quality ``quality``)."""

    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    quality: int = 95

    def __post_init__(self):
        self.camera.validate()
        if self.camera.num_views != len(FRONT_CAMERAS):
            raise ValueError(f"the blobs are {len(FRONT_CAMERAS)} front views; camera.num_views is {self.camera.num_views}")

    def calibration(self) -> dict[str, dict[str, np.ndarray]]:
        """Per front camera: ``cam_intrinsic`` (pinhole, square pixels, principal point at the
        view's centre, in the pixels of the file: the view plus TransFuser's crop border),
        ``distortion`` (none), ``sensor2lidar_rotation`` / ``_translation``."""
        h, _ = self.camera.size
        n = self.camera.num_views
        per_view = math.radians(self.camera.horizontal_fov_deg / n)
        out = {}
        for v, (a, b) in enumerate(self.camera.view_columns()):
            w = b - a
            f = (w / 2) / math.tan(per_view / 2)
            yaw = ((n - 1) / 2 - v) * per_view  # the leftmost view looks left
            c, s = math.cos(yaw), math.sin(yaw)
            rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            out[FRONT_CAMERAS[v]] = {"sensor2lidar_rotation": rz @ _CAMERA_AXES,
                                     "sensor2lidar_translation": np.asarray(self.camera.position, np.float64),
                                     "cam_intrinsic": np.array([[f, 0.0, SIDE_BORDER[FRONT_CAMERAS[v]] + w / 2],
                                                                [0.0, f, CROP_ROWS + h / 2], [0.0, 0.0, 1.0]]),
                                     "distortion": np.zeros(5)}
        return out

    def render(self, scene: TensorDictBase) -> tuple[np.ndarray, dict[str, bytes]]:
        """The LiDAR returns [N, 3] (float32, m) and each front view, in TransFuser's crop
        border, as JPEG bytes, at t = 0."""
        import cv2

        from idol_rl.sensors.camera import render_camera
        from idol_rl.sensors.lidar import simulate_lidar

        points = simulate_lidar(scene, self.lidar, CURRENT_INDEX).returns().numpy().astype(np.float32)
        image = render_camera(scene, self.camera, CURRENT_INDEX).permute(1, 2, 0).numpy()  # [H, W, 3] RGB
        views = {}
        for (a, b), cam in zip(self.camera.view_columns(), FRONT_CAMERAS, strict=True):
            side = SIDE_BORDER[cam]
            view = cv2.copyMakeBorder(np.ascontiguousarray(image[:, a:b, ::-1]), CROP_ROWS, CROP_ROWS, side, side,
                                      cv2.BORDER_REPLICATE)
            ok, jpeg = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding of {cam} failed")
            views[cam] = jpeg.tobytes()
        return points, views
