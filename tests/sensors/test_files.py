"""Camera and LiDAR features from sensor files (idol_rl.sensors.files): the PCD and JPEG
readers refuse what they cannot read naming the file, TransFuser's crop / stitch geometry
and the LiDAR histogram's orientation are pinned by hand-built inputs, and the histogram is
held against an independent ``np.histogramdd`` transcription of TransFuser's definition."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch

from idol_rl.sensors.config import LidarConfig
from idol_rl.sensors.files import (
    CROP_ROWS,
    CROP_SIDE,
    MAX_HEIGHT_M,
    SENSOR_FILES,
    SceneFiles,
    SensorFileError,
    lidar_feature,
    load_sensor_files,
    parse_pcd,
    read_jpeg,
    read_pcd,
    read_scene_features,
    sensor_files_record,
    stitch_front_cameras,
)


def pcd_bytes(fields, types, data, *, counts=None, kind="binary", points=None):
    """A PCD file: ``fields`` [(name, TYPE, SIZE)], rows ``data`` (a structured array for binary)."""
    n = len(data) if points is None else points
    header = ("# .PCD v0.7\nVERSION 0.7\nFIELDS " + " ".join(f for f, *_ in fields) + "\nSIZE "
              + " ".join(str(s) for *_, s in fields) + "\nTYPE " + " ".join(t for _, t, _ in fields) + "\n"
              + ("COUNT " + " ".join(map(str, counts)) + "\n" if counts else "")
              + f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {kind}\n")
    body = data.tobytes() if kind != "ascii" else "".join(" ".join(str(v) for v in row) + "\n" for row in data).encode()
    return header.encode() + body


# what OpenScene's MergedPointCloud files hold: x y z intensity ring lidar_info (here with integer ring / id fields)
NAVSIM_FIELDS = [("x", "F", 4), ("y", "F", 4), ("z", "F", 4), ("intensity", "F", 4), ("ring", "U", 2), ("lidar_info", "U", 1)]


def navsim_cloud(n=5):
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("lidar_info", "<u1")])
    data = np.zeros(n, dtype)
    for i, name in enumerate(dtype.names):
        data[name] = np.arange(n) + 10 * i
    return data


def test_binary_pcd_with_mixed_types_reads_every_field():
    data = navsim_cloud()
    cloud = parse_pcd(pcd_bytes(NAVSIM_FIELDS, None, data))
    assert cloud.names == ("x", "y", "z", "intensity", "ring", "lidar_info")
    assert np.array_equal(cloud.field("ring"), data["ring"]) and np.array_equal(cloud.xyz()[:, 2], data["z"])
    assert cloud.xyz().dtype == np.float32 and cloud.xyz().shape == (5, 3)


def test_ascii_pcd_and_counts_above_one():
    rows = np.array([[1.5, -2.0, 0.5, 7.0], [3.0, 4.0, 1.0, 8.0]])
    cloud = parse_pcd(pcd_bytes([("x", "F", 4), ("y", "F", 4), ("z", "F", 4), ("intensity", "F", 4)], None, rows, kind="ascii"))
    assert np.array_equal(cloud.values, rows)
    pairs = np.zeros(2, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u1", (2,))]))
    pairs["rgb"] = [[1, 2], [3, 4]]
    cloud = parse_pcd(pcd_bytes([("x", "F", 4), ("y", "F", 4), ("z", "F", 4), ("rgb", "U", 1)], None, pairs, counts=[1, 1, 1, 2]))
    assert cloud.names == ("x", "y", "z", "rgb_0", "rgb_1") and cloud.values[:, 3:].tolist() == [[1, 2], [3, 4]]


def test_pcd_writer_and_reader_agree(tmp_path):
    from idol_rl.worlds.navsim.blobs import write_pcd

    points = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    write_pcd(tmp_path / "a.pcd", points)
    assert np.array_equal(read_pcd(tmp_path / "a.pcd").xyz(), points)


@pytest.mark.parametrize("edit, named", [
    (lambda raw: raw[:-7], r"'PCD_FILE': 88 bytes of points, the header's 5 points x 19 bytes need 95 \(truncated\)"),
    (lambda raw: raw + b"\0", r"'PCD_FILE': 96 bytes of points.* \(trailing bytes\)"),
    (lambda raw: raw.replace(b"DATA binary", b"DATA binary_compressed"), r"'PCD_FILE': DATA binary_compressed is not supported \(field DATA"),
    (lambda raw: raw.replace(b"TYPE F F F F U U", b"TYPE F F F F U Q"), r"'PCD_FILE': field 'lidar_info' has TYPE Q SIZE 1"),
    (lambda raw: raw.replace(b"SIZE 4 4 4 4 2 1", b"SIZE 4 4 4 4 2"), r"'PCD_FILE': FIELDS \(6\), SIZE \(5\)"),
    (lambda raw: raw[:40], r"'PCD_FILE': the header ends before its DATA line"),
    (lambda raw: raw.replace(b"FIELDS x y z", b"FIELDS x y h"), r"'PCD_FILE': no field 'z' \(FIELDS x y h intensity ring lidar_info\)"),
])
def test_bad_pcd_is_refused_naming_the_file_and_field(tmp_path, edit, named):
    path = tmp_path / "cloud.pcd"
    path.write_bytes(edit(pcd_bytes(NAVSIM_FIELDS, None, navsim_cloud())))
    with pytest.raises(SensorFileError, match=named.replace("PCD_FILE", str(path))):
        read_pcd(path).xyz(path)


def jpeg(image: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(image).save(out, format="JPEG", quality=95)
    return out.getvalue()


def test_jpeg_decodes_as_pillow_and_truncated_or_foreign_files_are_named(tmp_path):
    from PIL import ImageFile

    image = np.random.default_rng(1).integers(0, 255, (40, 60, 3), dtype=np.uint8)
    path = tmp_path / "cam.jpg"
    path.write_bytes(jpeg(image))
    from PIL import Image

    assert np.array_equal(read_jpeg(path), np.asarray(Image.open(path)))
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(SensorFileError, match=rf"JPEG '{path}': no end-of-image marker \({len(raw) // 2} bytes; truncated\)"):
        read_jpeg(path)
    ImageFile.LOAD_TRUNCATED_IMAGES = True  # a library that turned Pillow lenient does not let a truncated file through
    try:
        with pytest.raises(SensorFileError, match="truncated"):
            read_jpeg(path)
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = False
    path.write_bytes(b"\x89PNG not a jpeg")
    with pytest.raises(SensorFileError, match=rf"JPEG '{path}': no start-of-image marker"):
        read_jpeg(path)
    path.write_bytes(b"\xff\xd8" + b"\x00" * 50 + b"\xff\xd9")
    with pytest.raises(SensorFileError, match=rf"JPEG '{path}' does not decode"):
        read_jpeg(path)


def marked_views(h=1080, w=1920):
    """NAVSIM-size views; each pixel's value says which view, row and column it came from."""
    views = {}
    for v, cam in enumerate(("CAM_L0", "CAM_F0", "CAM_R0")):
        image = np.zeros((h, w, 3), np.uint8)
        image[..., 0] = v + 1
        image[..., 1] = (np.arange(h) % 256)[:, None]
        image[..., 2] = (np.arange(w) % 256)[None, :]
        views[cam] = image
    return views


def test_transfuser_crop_and_stitch_put_each_column_where_transfuser_does():
    """1920 x 1080 views -> 1088 + 1920 + 1088 = 4096 x 1024 (at that size cv2.resize is the
    identity): L0's column 416 is stitched column 0, its column 1503 is 1087, F0's columns
    0..1919 are 1088..3007, R0's column 416 is 3008; row 28 of each view is row 0."""
    views = marked_views()
    out = stitch_front_cameras(views, (1024, 4096)).numpy()  # [3, H, W]
    assert out.shape == (3, 1024, 4096) and out.dtype == np.uint8
    view, row, col = out[0], out[1], out[2]
    assert (view[:, :1088] == 1).all() and (view[:, 1088:3008] == 2).all() and (view[:, 3008:] == 3).all()
    assert (row[0] == CROP_ROWS).all() and (row[-1] == (1080 - CROP_ROWS - 1) % 256).all()
    assert col[0, 0] == CROP_SIDE % 256 and col[0, 1087] == (1920 - CROP_SIDE - 1) % 256
    assert col[0, 1088] == 0 and col[0, 3007] == 1919 % 256 and col[0, 3008] == CROP_SIDE % 256
    assert np.array_equal(out.transpose(1, 2, 0), np.concatenate(
        [views["CAM_L0"][28:-28, 416:-416], views["CAM_F0"][28:-28], views["CAM_R0"][28:-28, 416:-416]], 1))


def test_stitched_views_are_resized_to_the_models_size():
    """At 256 x 1024 (idol_paper) L0 fills columns 0..271, F0 272..751, R0 752..1023
    (1088 / 4, 1920 / 4); at 32 x 128 (idol_small) 0..33, 34..93, 94..127."""
    flat = {cam: np.full((1080, 1920, 3), 80 * (v + 1), np.uint8) for v, cam in enumerate(("CAM_L0", "CAM_F0", "CAM_R0"))}
    for size, (a, b) in (((256, 1024), (272, 752)), ((32, 128), (34, 94))):
        out = stitch_front_cameras(flat, size).numpy()[0]
        assert out.shape == size
        assert (out[:, : a - 1] == 80).all() and (out[:, a + 1: b - 1] == 160).all() and (out[:, b + 1:] == 240).all()


def test_views_too_small_or_of_unequal_height_are_named():
    views = marked_views(100, 800)  # L0 800 columns: TransFuser's 2 x 416 crop leaves none
    with pytest.raises(SensorFileError, match=r"CAM_L0 'l0.jpg': image of shape \[100, 800, 3\], TransFuser's crop needs \[> 56, > 832, 3\]"):
        stitch_front_cameras(views, (32, 128), {"CAM_L0": "l0.jpg"})
    views = marked_views()
    views["CAM_F0"] = views["CAM_F0"][:900]
    with pytest.raises(SensorFileError, match="front views of unequal height after the crop: {'CAM_L0': 1024, 'CAM_F0': 844"):
        stitch_front_cameras(views, (32, 128))


def test_a_point_lands_in_the_pixel_of_its_x_and_y():
    """Rows run along x from -32 m, columns along y from -32 m, at 4 px/m: (10.1, -5.3) m is
    row floor(42.1 * 4) = 168, column floor(26.7 * 4) = 106 (ahead: high rows; right: low
    columns). Points at or below 0.2 m and at or above 100 m are not counted; counts clip at 5."""
    cfg = LidarConfig()
    pts = np.array([[10.1, -5.3, 1.0]] * 2 + [[10.1, -5.3, 0.2], [10.1, -5.3, MAX_HEIGHT_M]] + [[-31.9, 31.9, 0.5]] * 7, np.float32)
    hist = lidar_feature(pts, cfg)
    assert hist.shape == (1, 256, 256) and hist.dtype == torch.float32
    assert hist[0, 168, 106] == pytest.approx(0.4) and hist[0, 0, 255] == 1.0
    assert int((hist > 0).sum()) == 2


def transfuser_histogram(points: np.ndarray, cfg: LidarConfig) -> np.ndarray:
    """TransFuser's definition (transfuser_features.py ``_get_lidar_feature``), written from
    its description: points below max height, above the split height, np.histogramdd over
    (x, y) with linspace bin edges, clipped and divided, channel first."""
    r, ppm = cfg.range_m, cfg.pixels_per_m
    keep = points[(points[:, 2] < MAX_HEIGHT_M) & (points[:, 2] > cfg.min_height_m)]
    edges = np.linspace(-r, r, int(2 * r * ppm) + 1)
    hist = np.histogramdd(keep[:, :2], bins=(edges, edges))[0]
    return (np.minimum(hist, cfg.max_count) / cfg.max_count)[None].astype(np.float32)


@pytest.mark.parametrize("ppm", [4.0, 1.0])
def test_histogram_equals_transfusers_histogramdd(ppm):
    """Random points (float32, as in a PCD) over and beyond the grid: every pixel equal, at the
    paper's 4 px/m and idol_small's 1 px/m. (TransFuser's last bin is closed: a point at
    exactly x or y = +32 m counts there, not here; no such point is drawn.)"""
    cfg = LidarConfig(pixels_per_m=ppm)
    rng = np.random.default_rng(2)
    pts = np.concatenate([rng.uniform(-40, 40, (20000, 2)), rng.uniform(-1, 3, (20000, 1))], 1).astype(np.float32)
    pts[:500, :2] = rng.uniform(-2, 2, (500, 2)).astype(np.float32)  # a dense patch: counts reach the clip
    assert np.array_equal(lidar_feature(pts, cfg).numpy(), transfuser_histogram(pts.astype(np.float64), cfg))


def test_sidecar_names_each_scenes_files_and_refuses_a_mismatch(tmp_path):
    with pytest.raises(SensorFileError, match=rf"'{tmp_path / SENSOR_FILES}' is missing: the dataset names no sensor files"):
        load_sensor_files(tmp_path, 1)
    record = sensor_files_record(tmp_path / "blobs", [("tok0", ["log/lidar.pcd", "log/l0.jpg", "log/f0.jpg", "log/r0.jpg"])])
    (tmp_path / SENSOR_FILES).write_text(json.dumps(record))
    [moved] = load_sensor_files(tmp_path, 1, blobs_root=tmp_path / "moved")  # the data moved: the override is read
    assert moved.paths["lidar"] == tmp_path / "moved" / "log" / "lidar.pcd" and moved.root == tmp_path / "moved"
    [files] = load_sensor_files(tmp_path, 1)
    assert files.token == "tok0" and files.paths["CAM_F0"] == (tmp_path / "blobs" / "log" / "f0.jpg").resolve()
    assert [s for s, _ in files.missing()] == ["lidar", "CAM_L0", "CAM_F0", "CAM_R0"]
    with pytest.raises(SensorFileError, match="names the files of 1 scenes, the dataset has 2"):
        load_sensor_files(tmp_path, 2)


def test_scene_features_name_the_token_sensor_and_file(tmp_path):
    from idol_rl.sensors.config import CameraConfig

    views = {cam: np.full((120, 900, 3), 100, np.uint8) for cam in ("CAM_L0", "CAM_F0", "CAM_R0")}
    paths = {cam: tmp_path / f"{cam}.jpg" for cam in views}
    for cam, image in views.items():
        paths[cam].write_bytes(jpeg(image))
    paths["lidar"] = tmp_path / "lidar.pcd"
    paths["lidar"].write_bytes(pcd_bytes(NAVSIM_FIELDS, None, navsim_cloud()))
    files = SceneFiles("tok7", paths)
    camera, lidar = read_scene_features(files, CameraConfig(size=(32, 128)), LidarConfig(pixels_per_m=1.0))
    assert camera.shape == (3, 32, 128) and camera.dtype == torch.uint8 and lidar.shape == (1, 64, 64)
    paths["lidar"].write_bytes(paths["lidar"].read_bytes()[:-3])
    with pytest.raises(SensorFileError, match=rf"scene tok7: PCD '{paths['lidar']}': .* \(truncated\)"):
        read_scene_features(files, CameraConfig(size=(32, 128)), LidarConfig())
