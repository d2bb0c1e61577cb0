"""Where NAVSIM keeps things, and the conventions of its log pickles.

Layout (OpenScene logs and nuPlan maps, as NAVSIM's dataloader and nuplan-devkit's
GPKGMapsDB find them)::

    <data_root>/navsim_logs/<split>/<log_name>.pkl     a list of frame dicts at 2 Hz
    <data_root>/sensor_blobs/<split>/<log_name>/...     cameras and LiDAR (read by the feature cache)
    <maps_root>/nuplan-maps-v1.0.json                  {location: {"version": ..., ...}}
    <maps_root>/<location>/<version>/map.gpkg          the vector map of one city

Frame dict fields read here (units and frames):

* ``token`` (str), ``timestamp`` (int, microseconds), ``log_name``, ``scene_token``,
  ``map_location`` (the ``<location>`` folder of the map);
* ``ego2global_translation`` [3] (m, global frame: the ego's rear axle, as NAVSIM builds the
  ego state with ``EgoState.build_from_rear_axle``) and ``ego2global_rotation`` [4] (unit
  quaternion w, x, y, z; only its yaw is read, as NAVSIM reads ``yaw_pitch_roll[0]``);
* ``ego_dynamic_state`` [4]: rear-axle velocity (x, y) m/s and acceleration (x, y) m/s^2 in
  the ego's body frame;
* ``driving_command`` [4]: one-hot (left, straight, right, unknown);
* ``roadblock_ids`` (list of str): the route, roadblocks or roadblock connectors;
* ``traffic_lights`` (list of (lane connector id, is_red));
* ``anns``: ``gt_boxes`` [N, 7] (x, y, z, length, width, height, heading; the box centre in
  the ego rear-axle frame of that frame), ``gt_names`` [N] (nuPlan type names),
  ``gt_velocity_3d`` [N, 3] (m/s, ego frame), ``instance_tokens`` [N] (unique per frame),
  ``track_tokens`` [N] (one per object across frames);
* ``lidar_path``, ``cams`` (paths into sensor_blobs, relative, and the cameras'
  calibration; the reader records the current frame's LiDAR and front-camera paths in the
  dataset's ``sensor_files.json``, checks the files exist with ``world.sensors=require``,
  and the feature cache reads them: :mod:`idol_rl.sensors.files`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from idol_rl.data.keys import ObjectClass

FRAME_HZ = 2  # OpenScene logs: one frame every 0.5 s
FRAME_DT = 1.0 / FRAME_HZ
NUM_HISTORY_FRAMES = 4  # NAVSIM's SceneFilter default: t = -1.5 .. 0 s
NUM_FUTURE_FRAMES = 10  # t = 0.5 .. 5.0 s
MAP_VERSION = "nuplan-maps-v1.0"  # the name NAVSIM passes to get_maps_api

#: nuPlan's tracked-object type names (gt_names) <-> ObjectClass (NAVSIM's tracked_object_types)
CLASS_NAMES = {
    "vehicle": ObjectClass.VEHICLE,
    "pedestrian": ObjectClass.PEDESTRIAN,
    "bicycle": ObjectClass.BICYCLE,
    "traffic_cone": ObjectClass.TRAFFIC_CONE,
    "barrier": ObjectClass.BARRIER,
    "czone_sign": ObjectClass.CZONE_SIGN,
    "generic_object": ObjectClass.GENERIC_OBJECT,
}
NAME_OF_CLASS = {int(c): n for n, c in CLASS_NAMES.items()}


def logs_dir(data_root: str | Path, split: str) -> Path:
    return Path(data_root) / "navsim_logs" / split


def sensors_dir(data_root: str | Path, split: str) -> Path:
    return Path(data_root) / "sensor_blobs" / split


def map_file(maps_root: str | Path, location: str, version: str) -> Path:
    return Path(maps_root) / location / version / "map.gpkg"


def version_file(maps_root: str | Path) -> Path:
    return Path(maps_root) / f"{MAP_VERSION}.json"


def yaw_quaternion(yaw: float) -> list[float]:
    """The unit quaternion (w, x, y, z) of a rotation by ``yaw`` (rad) about z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def quaternion_yaw(q) -> float:
    """Yaw (rad, in (-pi, pi]) of a unit quaternion (w, x, y, z), as pyquaternion's
    ``yaw_pitch_roll[0]`` gives it."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def to_frame(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Points [..., 2] (global) in the frame of ``origin`` = (x, y, heading) (float64)."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    d = np.asarray(points, np.float64) - origin[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_frame(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Points [..., 2] given in the frame of ``origin`` = (x, y, heading), in the global frame."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    p = np.asarray(points, np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1) + origin[:2]


def rotate(vectors: np.ndarray, angle: float) -> np.ndarray:
    """Vectors [..., 2] rotated by ``angle`` (rad)."""
    c, s = math.cos(angle), math.sin(angle)
    v = np.asarray(vectors, np.float64)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def wrap(angle):
    """Angles in (-pi, pi]."""
    return np.arctan2(np.sin(angle), np.cos(angle))
