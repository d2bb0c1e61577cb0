"""Sensor blobs of an export: the files NAVSIM's logs name under ``sensor_blobs/<split>/``.

* LiDAR: ``<log>/MergedPointCloud/<token>.pcd``, binary PCD with the six float32 fields of
  OpenScene's merged clouds (x, y, z, intensity, ring, lidar_info; NAVSIM's LidarIndex);
  the last three are 0 for points that have none. Read by :func:`idol_rl.sensors.files.read_pcd`.
* Cameras: ``<log>/<CAM>/<token>.jpg``. Every frame's ``cams`` lists NAVSIM's eight cameras
  (its ``Cameras.from_camera_dict`` reads all eight keys); those a renderer does not provide
  carry placeholder calibration (identity rotation and intrinsics, zero translation, no
  distortion) and a ``data_path`` whose file is never written.

What is rendered comes from a *renderer* passed to the export (the command layer passes
:class:`idol_rl.sensors.blobs.SyntheticBlobs`): an object with ``calibration()`` ->
{camera: {sensor2lidar_rotation, sensor2lidar_translation, cam_intrinsic, distortion}} and
``render(scene)`` -> (LiDAR points [N, 3], {camera: JPEG bytes}) for the current frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from idol_rl.data.dataset import atomic_write

PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
#: NAVSIM's eight cameras
CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")


def placeholder_calibration() -> dict[str, np.ndarray]:
    return {"sensor2lidar_rotation": np.eye(3), "sensor2lidar_translation": np.zeros(3), "cam_intrinsic": np.eye(3),
            "distortion": np.zeros(5)}


def camera_entries(renderer=None) -> dict[str, dict[str, np.ndarray]]:
    """The ``cams`` calibration of all :data:`CAMERAS` (without ``data_path``): the renderer's
    where it has one, else placeholders."""
    given = renderer.calibration() if renderer is not None else {}
    return {cam: given.get(cam, placeholder_calibration()) for cam in CAMERAS}


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Points [N, 3] (m) as a binary PCD with :data:`PCD_FIELDS` (the last three 0), atomically."""
    data = np.zeros((len(points), len(PCD_FIELDS)), np.float32)
    data[:, :3] = points
    n = len(PCD_FIELDS)
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(PCD_FIELDS)}\n"
              f"SIZE {' '.join(['4'] * n)}\nTYPE {' '.join(['F'] * n)}\nCOUNT {' '.join(['1'] * n)}\n"
              f"WIDTH {len(data)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(data)}\nDATA binary\n")
    atomic_write(path, lambda f: (f.write(header.encode("ascii")), f.write(data.tobytes())))


def write_frame_blobs(renderer, scene, blobs: Path, lidar_rel: str, camera_rel: dict[str, str]) -> None:
    """Render the current frame of ``scene`` with ``renderer`` and write its LiDAR and camera files."""
    points, views = renderer.render(scene)
    write_pcd(blobs / lidar_rel, points)
    for cam, jpeg in views.items():
        atomic_write(blobs / camera_rel[cam], lambda f, data=jpeg: f.write(data))
