"""Which sensor files a scene's frames name, and which of them are missing.

NAVSIM's loader opens ``<sensor_blobs>/<split>/<cams[CAM].data_path>`` and
``<sensor_blobs>/<split>/<lidar_path>`` for the frames and sensors its agent's SensorConfig
asks for; TransFuser (navsim/agents/transfuser/transfuser_agent.py) asks for CAM_L0, CAM_F0,
CAM_R0 and the LiDAR of the current frame (history index 3) only. Partial downloads leave
many of them missing. The reader records those four files of every scene in the dataset's
``sensor_files.json`` (the feature cache reads them: :mod:`idol_rl.sensors.files`); with
``world.sensors=require`` it also checks that they exist and are not empty, so a dataset
built for TransFuser's features holds only scenes whose features can be made (the others
are named, or skipped and listed with ``on_error=skip``).
"""

from __future__ import annotations

from pathlib import Path

from idol_rl.sensors.files import LIDAR, SENSORS, SensorFileError, missing_or_empty
from idol_rl.worlds.navsim.layout import NUM_HISTORY_FRAMES

#: the cameras TransFuser reads (with the LiDAR), of the current frame
CHECKED_CAMERAS = tuple(s for s in SENSORS if s != LIDAR)

__all__ = ["CHECKED_CAMERAS", "SensorFileError", "check_sensor_files", "sensor_files"]


def sensor_files(frames: list[dict]) -> list[tuple[str, str, str]]:
    """(frame token, sensor, relative path) of the current frame's LiDAR and
    :data:`CHECKED_CAMERAS` files (the order of :data:`idol_rl.sensors.files.SENSORS`); a
    sensor the frame does not name counts, with path ''."""
    frame = frames[NUM_HISTORY_FRAMES - 1]
    cams = frame.get("cams") or {}
    out = [(str(frame["token"]), LIDAR, str(frame.get("lidar_path") or ""))]
    for cam in CHECKED_CAMERAS:
        entry = cams.get(cam)
        out.append((str(frame["token"]), cam, str(entry.get("data_path") or "") if isinstance(entry, dict) else ""))
    return out


def check_sensor_files(frames: list[dict], blobs: Path, where: str) -> None:
    """Raise SensorFileError (prefixed ``where``) naming the first missing or empty file and
    how many of the scene's files are missing."""
    missing = []
    for token, sensor, rel in sensor_files(frames):
        path = blobs / rel  # a sensor the frame does not name ('') is the blobs folder: not a file
        if missing_or_empty(path):
            missing.append((token, sensor, path))
    if missing:
        token, sensor, path = missing[0]
        raise SensorFileError(f"{where}: {len(missing)} sensor file(s) missing or empty under '{blobs}', first: frame "
                              f"{token} {sensor} '{path}'")
