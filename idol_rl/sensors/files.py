"""Camera and LiDAR features from NAVSIM's sensor files (JPEG, PCD), as NAVSIM's TransFuser
feature builder makes them (navsim/agents/transfuser/transfuser_features.py, the same in
NAVSIM v1.1 and v2.2: ``_get_camera_feature``, ``_get_lidar_feature``).

* Camera: CAM_L0, CAM_F0 and CAM_R0 of the current frame, each cut by :data:`CROP_ROWS`
  rows at top and bottom, CAM_L0 and CAM_R0 also by :data:`CROP_SIDE` columns at each side
  (NAVSIM's 1920 x 1080 images become 1088 + 1920 + 1088 = 4096 x 1024, 4:1), stitched left
  to right and resized with OpenCV's bilinear ``cv2.resize`` to ``camera.size``. TransFuser
  then scales to [0, 1] (``ToTensor``); ``("obs", "camera")`` keeps uint8 and the backbone
  divides by 255.
* LiDAR: the x, y, z of the merged point cloud, points at or above :data:`MAX_HEIGHT_M`
  dropped (TransFuser's ``max_height_lidar``), then :func:`idol_rl.sensors.lidar.lidar_histogram`
  (points above ``lidar.min_height_m`` = TransFuser's ``lidar_split_height``, counts clipped
  at ``max_count`` = ``hist_max_per_pixel`` and divided by it, one channel:
  ``use_ground_plane`` false). Rows run along x, columns along y, both ascending: TransFuser's
  ``np.histogramdd(points[:, :2], bins=(xbins, ybins))`` indexes [x bin, y bin] and its
  transpose only moves the channel first.

Files are named by the dataset's ``sensor_files.json`` (:data:`SENSOR_FILES`, written by
``idol-rl generate world=navsim``): the blobs folder and, per scene, its token and the
relative paths of the current frame's LiDAR and three cameras. A missing, empty, truncated
or undecodable file is a :class:`SensorFileError` naming the scene's token, the sensor and
the file; nothing is read as zeros.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from idol_rl.sensors.config import CameraConfig, LidarConfig
from idol_rl.sensors.lidar import lidar_histogram

#: TransFuser's crop of each front image (transfuser_features.py ``_get_camera_feature``)
CROP_ROWS = 28  #: rows cut at the top and at the bottom of CAM_L0, CAM_F0, CAM_R0
CROP_SIDE = 416  #: columns cut at the left and at the right of CAM_L0 and CAM_R0 (not CAM_F0)
#: the stitched views, left to right, and the columns each loses at each side
STITCHED = (("CAM_L0", CROP_SIDE), ("CAM_F0", 0), ("CAM_R0", CROP_SIDE))
MAX_HEIGHT_M = 100.0  #: TransFuser's ``max_height_lidar``: points at or above it are dropped
LIDAR = "lidar"
#: the sensors of a scene's current frame that the features read, in sidecar order
SENSORS = (LIDAR, *(cam for cam, _ in STITCHED))
SENSOR_FILES = "sensor_files.json"  #: sidecar of a dataset folder naming each scene's files
SENSOR_FILES_VERSION = 1

#: PCD TYPE / SIZE -> numpy scalar type
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


class SensorFileError(FileNotFoundError):
    """A sensor file is missing, empty, truncated or not in a readable format; the message
    names the file (and the scene's token and sensor where known)."""


# ----------------------------------------------------------------------------------------
# file formats
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PointCloud:
    """The fields of a PCD file: ``names`` (a field of COUNT c > 1 gives c names
    ``name_0 .. name_{c-1}``) and ``values`` [N, len(names)] float64."""

    names: tuple[str, ...]
    values: np.ndarray

    def field(self, name: str, path: Path | str = "") -> np.ndarray:
        if name not in self.names:
            raise SensorFileError(f"PCD '{path}': no field '{name}' (FIELDS {' '.join(self.names)})")
        return self.values[:, self.names.index(name)]

    def xyz(self, path: Path | str = "") -> np.ndarray:
        """[N, 3] float32 x, y, z (m)."""
        return np.stack([self.field(n, path) for n in ("x", "y", "z")], 1).astype(np.float32)


def parse_pcd(raw: bytes, path: Path | str = "<bytes>") -> PointCloud:
    """A PCD v0.7 file (header, then ``DATA ascii`` or ``DATA binary``; little-endian) with
    numpy only. What OpenScene's MergedPointCloud files and :func:`idol_rl.worlds.navsim.blobs.write_pcd`
    hold: FIELDS x y z intensity ring lidar_info. ``binary_compressed``, an unknown DATA or
    TYPE / SIZE, fields that do not line up and a body shorter or longer than POINTS are
    refused with a SensorFileError naming the file and the field."""
    header: dict[str, list[str]] = {}
    at = 0
    while True:
        end = raw.find(b"\n", at)
        if end < 0:
            raise SensorFileError(f"PCD '{path}': the header ends before its DATA line (truncated or not a PCD file)")
        try:
            line = raw[at:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise SensorFileError(f"PCD '{path}': the header is not ASCII (not a PCD file)") from None
        at = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise SensorFileError(f"PCD '{path}': the header has no {key} line")
    names = header["FIELDS"]
    counts = header.get("COUNT", ["1"] * len(names))
    if not (len(names) == len(header["SIZE"]) == len(header["TYPE"]) == len(counts)):
        raise SensorFileError(f"PCD '{path}': FIELDS ({len(names)}), SIZE ({len(header['SIZE'])}), TYPE "
                              f"({len(header['TYPE'])}) and COUNT ({len(counts)}) do not line up")
    dtype, columns = [], []
    for name, size, kind, count in zip(names, header["SIZE"], header["TYPE"], counts, strict=True):
        np_type = _PCD_TYPES.get((kind.upper(), int(size)) if size.isdigit() else None)
        if np_type is None or not count.isdigit() or int(count) < 1:
            raise SensorFileError(f"PCD '{path}': field '{name}' has TYPE {kind} SIZE {size} COUNT {count}, not a known PCD type")
        dtype.append((name, "<" + np_type, (int(count),)))
        columns += [name] if int(count) == 1 else [f"{name}_{i}" for i in range(int(count))]
    try:
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
    except (KeyError, IndexError, ValueError):
        raise SensorFileError(f"PCD '{path}': neither POINTS nor WIDTH x HEIGHT gives the number of points") from None
    data = (header["DATA"] or [""])[0].lower()
    body = raw[at:]
    if data == "binary":
        record = np.dtype(dtype)
        if len(body) != n * record.itemsize:
            raise SensorFileError(f"PCD '{path}': {len(body)} bytes of points, the header's {n} points x {record.itemsize} "
                                  f"bytes need {n * record.itemsize} ({'truncated' if len(body) < n * record.itemsize else 'trailing bytes'})")
        structured = np.frombuffer(body, record, count=n)
        values = np.concatenate([structured[name].reshape(n, -1).astype(np.float64) for name, *_ in dtype], 1)
    elif data == "ascii":
        try:
            values = np.loadtxt(io.StringIO(body.decode("ascii")), dtype=np.float64, ndmin=2)
        except (UnicodeDecodeError, ValueError) as err:
            raise SensorFileError(f"PCD '{path}': ascii points do not parse ({err})") from None
        if values.size == 0:
            values = np.zeros((0, len(columns)))
        if values.shape != (n, len(columns)):
            raise SensorFileError(f"PCD '{path}': {values.shape[0]} ascii rows of {values.shape[1]} values, the header gives "
                                  f"{n} points x {len(columns)} values (truncated?)")
    else:
        raise SensorFileError(f"PCD '{path}': DATA {data or '(none)'} is not supported (field DATA: ascii or binary; "
                              "convert binary_compressed files, e.g. with pcl_convert_pcd_ascii_binary)")
    return PointCloud(tuple(columns), values)


def read_pcd(path: str | Path) -> PointCloud:
    """The point cloud of the PCD file ``path`` (:func:`parse_pcd`)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise SensorFileError(f"PCD '{path}' cannot be read: {err}") from None
    return parse_pcd(raw, path)


def read_jpeg(path: str | Path) -> np.ndarray:
    """The RGB pixels [H, W, 3] uint8 of a JPEG file, decoded by Pillow as NAVSIM's loader
    decodes them (``np.array(Image.open(path))``). A file without the end-of-image marker
    (truncated) or that Pillow cannot decode is a SensorFileError naming it, whatever
    ``PIL.ImageFile.LOAD_TRUNCATED_IMAGES`` says."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise SensorFileError(f"JPEG '{path}' cannot be read: {err}") from None
    if raw[:2] != b"\xff\xd8":
        raise SensorFileError(f"JPEG '{path}': no start-of-image marker ({len(raw)} bytes; not a JPEG file)")
    if raw.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise SensorFileError(f"JPEG '{path}': no end-of-image marker ({len(raw)} bytes; truncated)")
    try:
        with Image.open(io.BytesIO(raw)) as image:
            image.load()
            pixels = np.asarray(image.convert("RGB"))
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as err:
        raise SensorFileError(f"JPEG '{path}' does not decode: {err}") from None
    return pixels


# ----------------------------------------------------------------------------------------
# TransFuser's features
# ----------------------------------------------------------------------------------------
def stitch_front_cameras(images: dict[str, np.ndarray], size: tuple[int, int], where: dict[str, str] | None = None) -> np.ndarray:
    """TransFuser's camera image from the three front views ({CAM_L0, CAM_F0, CAM_R0: RGB
    [H, W, 3] uint8}): each cropped (:data:`STITCHED`), stitched left to right, resized to
    ``size`` = [H, W] with ``cv2.resize`` (bilinear). Returns [3, H, W] uint8; an image too
    small for the crop, or views of unequal height after it, are a SensorFileError naming
    the file (``where``: camera -> file name)."""
    import cv2

    where = where or {}
    parts = []
    for cam, side in STITCHED:
        image = images[cam]
        h, w = image.shape[:2]
        if image.ndim != 3 or image.shape[2] != 3 or h <= 2 * CROP_ROWS or w <= 2 * side:
            raise SensorFileError(f"{cam} '{where.get(cam, cam)}': image of shape {list(image.shape)}, TransFuser's crop "
                                  f"needs [> {2 * CROP_ROWS}, > {2 * side}, 3] ({CROP_ROWS} rows, {side} columns each side)")
        parts.append(image[CROP_ROWS: h - CROP_ROWS, side: w - side])
    heights = {cam: p.shape[0] for (cam, _), p in zip(STITCHED, parts, strict=True)}
    if len(set(heights.values())) != 1:
        raise SensorFileError(f"front views of unequal height after the crop: {heights} "
                              f"({', '.join(f'{c} {where.get(c, c)!r}' for c, _ in STITCHED)})")
    stitched = np.ascontiguousarray(np.concatenate(parts, 1))
    resized = cv2.resize(stitched, (int(size[1]), int(size[0])))  # cv2 takes (W, H); INTER_LINEAR as TransFuser
    return torch.from_numpy(np.ascontiguousarray(resized.transpose(2, 0, 1)))


def lidar_feature(points: np.ndarray, cfg: LidarConfig) -> torch.Tensor:
    """TransFuser's LiDAR histogram [1, H, W] float32 of points [N, >= 3] (x, y, z in the
    rear-axle frame, z above the ground)."""
    xyz = np.asarray(points, np.float32)[:, :3]
    xyz = xyz[~(xyz[:, 2] >= MAX_HEIGHT_M)]  # NaN rows stay (lidar_histogram drops them)
    return lidar_histogram(torch.from_numpy(np.ascontiguousarray(xyz)), cfg)


def missing_or_empty(path: Path) -> bool:
    """Whether a sensor file cannot be read: not a file (absent, or a folder) or empty (a
    partial download's placeholder)."""
    return not path.is_file() or path.stat().st_size == 0


@dataclass(frozen=True)
class SceneFiles:
    """The current frame's sensor files of one scene: its token, sensor -> absolute path
    (:data:`SENSORS`) and the blobs folder the paths start from."""

    token: str
    paths: dict[str, Path]
    root: Path | None = None

    def missing(self) -> list[tuple[str, Path]]:
        """(sensor, path) of the files that are absent or empty."""
        return [(s, p) for s, p in self.paths.items() if missing_or_empty(p)]


def read_scene_features(files: SceneFiles, camera: CameraConfig, lidar: LidarConfig,
                        timings: dict[str, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """("obs", "camera") [3, H, W] uint8 and ("obs", "lidar") [1, H, W] float32 of one scene
    from its files; an error names the scene's token, the sensor and the file."""
    import time

    clock = {} if timings is None else timings
    t0 = time.perf_counter()
    try:
        images = {cam: read_jpeg(files.paths[cam]) for cam, _ in STITCHED}
        image = stitch_front_cameras(images, camera.size, {c: str(files.paths[c]) for c, _ in STITCHED})
        t1 = time.perf_counter()
        histogram = lidar_feature(read_pcd(files.paths[LIDAR]).xyz(files.paths[LIDAR]), lidar)
    except SensorFileError as err:
        raise SensorFileError(f"scene {files.token}: {err}") from None
    t2 = time.perf_counter()
    clock["camera"] = clock.get("camera", 0.0) + (t1 - t0)
    clock["lidar"] = clock.get("lidar", 0.0) + (t2 - t1)
    return image, histogram


# ----------------------------------------------------------------------------------------
# the dataset's sidecar
# ----------------------------------------------------------------------------------------
def sensor_files_record(blobs: str | Path, scenes: list[tuple[str, list[str]]]) -> dict:
    """The sidecar's content: the blobs folder (absolute) and per scene (token, [relative path
    of each of :data:`SENSORS`]) in the dataset's scene order."""
    return {"format_version": SENSOR_FILES_VERSION, "blobs": str(Path(blobs).resolve()), "sensors": list(SENSORS),
            "scenes": [{"token": t, "files": list(rels)} for t, rels in scenes]}


def load_sensor_files(dataset: str | Path, num_scenes: int, blobs_root: str | Path | None = None) -> list[SceneFiles]:
    """Each scene's :class:`SceneFiles`, from ``dataset/sensor_files.json``; a dataset without
    it (not read by ``generate world=navsim``, or read before the sidecar existed) or one that
    does not match the scene count is a SensorFileError naming the file. ``blobs_root``
    replaces the blobs folder the sidecar records (the data moved since it was read)."""
    file = Path(dataset) / SENSOR_FILES
    if not file.is_file():
        raise SensorFileError(f"'{file}' is missing: the dataset names no sensor files (datasets read by `idol-rl generate "
                              "world=navsim` have it; generate it again, or set source.camera_lidar=synthetic)")
    record = json.loads(file.read_text())
    if record.get("format_version") != SENSOR_FILES_VERSION or record.get("sensors") != list(SENSORS):
        raise SensorFileError(f"'{file}': format_version {record.get('format_version')} / sensors {record.get('sensors')}, "
                              f"expected {SENSOR_FILES_VERSION} / {list(SENSORS)}; generate the dataset again")
    if len(record["scenes"]) != num_scenes:
        raise SensorFileError(f"'{file}' names the files of {len(record['scenes'])} scenes, the dataset has {num_scenes}")
    blobs = Path(record["blobs"] if blobs_root is None else blobs_root)
    return [SceneFiles(s["token"], {name: blobs / rel for name, rel in zip(SENSORS, s["files"], strict=True)}, blobs)
            for s in record["scenes"]]
