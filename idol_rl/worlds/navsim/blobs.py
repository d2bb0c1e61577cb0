"""Sensor blobs of an export: the current frame's LiDAR sweep (PCD) and front cameras (JPEG),
rendered by idol-rl's synthetic sensors (:mod:`idol_rl.sensors`). Only the current frame:
TransFuser reads no other, and the renderers place the sensors at the ego's pose at t = 0
(a history frame's render would show that step's objects from the wrong place).

* LiDAR: ``sensor_blobs/<split>/<log>/MergedPointCloud/<token>.pcd``, binary PCD with the
  fields of OpenScene's merged clouds (x, y, z, intensity, ring, lidar_info; float32). The
  points are :func:`idol_rl.sensors.lidar.simulate_lidar`'s returns at t = 0: the LiDAR
  frame is the current rear-axle frame, z above the ground; intensity, ring and lidar_info
  are 0 (the simulation has none).
* Cameras: the stitched front image of :func:`idol_rl.sensors.camera.render_camera` cut into
  its three pinhole views, written as CAM_L0, CAM_F0, CAM_R0 (the views TransFuser stitches),
  with each view's intrinsics and its camera-to-LiDAR rotation and translation. The other
  five NAVSIM cameras are not rendered (the renderer has no yaw beyond the three views); the
  frames still list them (NAVSIM's ``Cameras.from_camera_dict`` needs all eight keys), with
  placeholder calibration (identity rotation and intrinsics, zero translation) and a
  ``data_path`` whose file is never written.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from idol_rl.data.dataset import atomic_write

PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
#: the three views of the stitched front image, left to right
FRONT_CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")
#: NAVSIM's eight cameras (every frame's ``cams`` has them all)
CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
#: camera axes (x right, y down, z forward) in a LiDAR frame looking along +x (x fwd, y left, z up)
_CAMERA_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Points [N, 3] (m) as a binary PCD with :data:`PCD_FIELDS` (the last three 0)."""
    data = np.zeros((len(points), len(PCD_FIELDS)), np.float32)
    data[:, :3] = points
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(PCD_FIELDS)}\n"
              f"SIZE {' '.join(['4'] * len(PCD_FIELDS))}\nTYPE {' '.join(['F'] * len(PCD_FIELDS))}\n"
              f"COUNT {' '.join(['1'] * len(PCD_FIELDS))}\nWIDTH {len(data)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {len(data)}\nDATA binary\n")
    atomic_write(path, lambda f: (f.write(header.encode("ascii")), f.write(data.tobytes())))


def read_pcd(path: Path) -> np.ndarray:
    """The fields [N, F] (float32) of a binary PCD written by :func:`write_pcd`."""
    raw = Path(path).read_bytes()
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = dict(line.split(" ", 1) for line in raw[:end].decode("ascii").splitlines() if line and not line.startswith("#"))
    fields = header["FIELDS"].split()
    n = int(header["POINTS"])
    body = np.frombuffer(raw[end:], np.float32)
    if body.size != n * len(fields):
        raise ValueError(f"PCD '{path}': {body.size} values for {n} points x {len(fields)} fields (truncated?)")
    return body.reshape(n, len(fields))


def camera_entries(cfg) -> dict[str, dict]:
    """NAVSIM ``cams`` entries (without ``data_path``) of all :data:`CAMERAS`: the three views
    of ``cfg`` (a CameraConfig) with pinhole intrinsics, no distortion, camera -> LiDAR
    rotation and translation; the others with placeholders (never rendered)."""
    h, _ = cfg.size
    n = cfg.num_views
    per_view = math.radians(cfg.horizontal_fov_deg / n)
    out = {cam: {"sensor2lidar_rotation": np.eye(3), "sensor2lidar_translation": np.zeros(3), "cam_intrinsic": np.eye(3),
                 "distortion": np.zeros(5)} for cam in CAMERAS}
    for v, (a, b) in enumerate(cfg.view_columns()):
        w = b - a
        f = (w / 2) / math.tan(per_view / 2)
        yaw = ((n - 1) / 2 - v) * per_view
        c, s = math.cos(yaw), math.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out[FRONT_CAMERAS[v]] = {"sensor2lidar_rotation": rz @ _CAMERA_AXES, "sensor2lidar_translation": np.asarray(cfg.position, float),
                                 "cam_intrinsic": np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]]),
                                 "distortion": np.zeros(5)}
    return out


def write_frame_blobs(scene: TensorDictBase, index: int, blobs: Path, lidar_rel: str, camera_rel: dict[str, str],
                      lidar_cfg=None, camera_cfg=None) -> None:
    """Render and write the LiDAR sweep and the three front views of ``scene`` at log step ``index``."""
    import cv2

    from idol_rl.sensors.camera import render_camera
    from idol_rl.sensors.config import CameraConfig
    from idol_rl.sensors.lidar import simulate_lidar

    camera_cfg = camera_cfg or CameraConfig()
    if camera_cfg.num_views != len(FRONT_CAMERAS):
        raise ValueError(f"the export writes {len(FRONT_CAMERAS)} front views; camera.num_views is {camera_cfg.num_views}")
    write_pcd(blobs / lidar_rel, simulate_lidar(scene, lidar_cfg, index).returns().numpy())
    image = render_camera(scene, camera_cfg, index).permute(1, 2, 0).numpy()  # [H, W, 3] RGB
    for (a, b), cam in zip(camera_cfg.view_columns(), FRONT_CAMERAS, strict=True):
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(image[:, a:b, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise RuntimeError(f"JPEG encoding of {cam} failed")
        atomic_write(blobs / camera_rel[cam], lambda f, data=jpeg: f.write(data.tobytes()))
