"""Which sensor files a scene's frames name, and which of them are missing.

NAVSIM's loader opens ``<sensor_blobs>/<split>/<cams[CAM].data_path>`` and
``<sensor_blobs>/<split>/<lidar_path>`` for the frames its SensorConfig asks for (by default
the history frames, t = -1.5 .. 0 s). Partial downloads leave many of them missing; the
reader does not read the blobs yet, but with ``world.sensors=require`` it checks that every
history frame's files exist and are not empty, so a dataset built for camera / LiDAR
features holds only scenes whose features can be made (the others are named, or skipped and
listed with ``on_error=skip``).
"""

from __future__ import annotations

from pathlib import Path

from idol_rl.worlds.navsim.layout import NUM_HISTORY_FRAMES


class SensorFileError(FileNotFoundError):
    """A scene's frame names a sensor file that is missing or empty; the message names it."""


def sensor_files(frames: list[dict]) -> list[tuple[str, str, str]]:
    """(frame token, sensor, relative path) of the history frames' LiDAR and camera files."""
    out = []
    for frame in frames[:NUM_HISTORY_FRAMES]:
        if frame.get("lidar_path"):
            out.append((str(frame["token"]), "lidar", str(frame["lidar_path"])))
        for cam, entry in sorted((frame.get("cams") or {}).items()):
            if isinstance(entry, dict) and entry.get("data_path"):
                out.append((str(frame["token"]), cam, str(entry["data_path"])))
    return out


def check_sensor_files(frames: list[dict], blobs: Path, where: str) -> None:
    """Raise SensorFileError (prefixed ``where``) naming the first missing or empty file and
    how many of the scene's files are missing."""
    missing = []
    for token, sensor, rel in sensor_files(frames):
        path = blobs / rel
        if not path.is_file() or path.stat().st_size == 0:
            missing.append((token, sensor, path))
    if missing:
        token, sensor, path = missing[0]
        raise SensorFileError(f"{where}: {len(missing)} sensor file(s) missing or empty under '{blobs}', first: frame "
                              f"{token} {sensor} '{path}'")
