"""Features of NAVSIM scenes from their sensor files (round trip): highway scenes exported with
their sensor blobs, read back by ``generate world=navsim``, and the feature cache renders
camera and LiDAR from the written JPEG / PCD files; compared with the synthetic features of
the original scenes. Missing and broken files are named, or fall back by config."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from idol_rl.cli import main
from idol_rl.data.dataset import DatasetError
from idol_rl.data.keys import Split
from idol_rl.sensors.config import SensorConfig, SourceConfig
from idol_rl.sensors.features import build_feature_cache, load_features, render_features
from idol_rl.sensors.files import SENSOR_FILES, SensorFileError

#: JPEG quality 95 (SyntheticBlobs): mean |pixel error| over the stitched image, in 0..255
#: grey levels (measured 0.55 .. 0.57 on these three scenes), and at most this share of values
#: off by more than 16 (measured <= 0.07 %: edges of boxes and markings; max 54)
CAMERA_MEAN_ERROR = 1.0
CAMERA_LARGE_ERROR_SHARE = 0.005


@pytest.fixture(scope="module")
def navsim_dataset(highway_scenes, tmp_path_factory):
    """``highway_scenes`` exported with sensor blobs (the paper's sizes) and read back: (dataset folder, export root)."""
    from idol_rl.sensors.blobs import SyntheticBlobs
    from idol_rl.worlds.navsim import SceneFilter, export_scenes, import_dataset

    base = tmp_path_factory.mktemp("navsim_files")
    root = base / "export"
    export_scenes(highway_scenes, root, renderer=SyntheticBlobs())
    out, _ = import_dataset(base / "ds", root, root / "maps", split=Split.TEST, log_folder="test", scene_filter=SceneFilter())
    return out, root


@pytest.fixture(scope="module")
def from_files(navsim_dataset):
    """The feature cache of the read-back dataset (source auto: files for world navsim), at the paper's sizes."""
    dataset, _ = navsim_dataset
    _, manifest = build_feature_cache(dataset, SensorConfig())
    return load_features(dataset, SensorConfig()), manifest


def test_features_are_read_from_the_files_and_match_the_synthetic_ones(highway_scenes, from_files):
    """Camera: TransFuser's crop of the exported files gives back the stitched render, up to
    JPEG (bounds above); LiDAR: the histogram of the PCD's points equals the synthetic one
    exactly (the PCD stores the simulated float32 returns bit for bit, and one function
    bins both)."""
    features, manifest = from_files
    assert manifest["camera_lidar_source"] == "files" and manifest["synthetic_fallback"]["count"] == 0
    for i in range(highway_scenes.shape[0]):
        synthetic = render_features(highway_scenes[i], SensorConfig())
        cam, ref = features["obs", "camera"][i], synthetic["obs", "camera"]
        assert cam.dtype == torch.uint8 and cam.shape == ref.shape == (3, 256, 1024)
        err = (cam.int() - ref.int()).abs().float()
        assert err.mean() < CAMERA_MEAN_ERROR and (err > 16).float().mean() < CAMERA_LARGE_ERROR_SHARE
        lidar = features["obs", "lidar"][i]
        assert lidar.dtype == torch.float32 and torch.equal(lidar, synthetic["obs", "lidar"])


def test_small_model_sizes_resize_the_stitched_files(navsim_dataset, highway_scenes, tmp_path):
    """At idol_small's sizes (camera 32 x 128, LiDAR 64 x 64) the camera is the 1024 x 256
    stitched files resized by cv2.resize (TransFuser's bilinear), the synthetic one a 32 x 128
    render: they differ by more than JPEG (a bilinear sample of the 1024-wide image against a
    ray per pixel): mean |error| measured 0.9 .. 1.3 grey levels, about 1 % of values off by
    more than 16 (edges); bounded at 3. The LiDAR histogram is still equal."""
    from idol_rl.trainers.common import small_sensor_config

    dataset, _ = navsim_dataset
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy, ignore=shutil.ignore_patterns("features"))
    cfg = small_sensor_config()
    build_feature_cache(copy, cfg)
    features = load_features(copy, cfg)
    assert features["obs", "camera"].shape[1:] == (3, 32, 128) and features["obs", "lidar"].shape[1:] == (1, 64, 64)
    for i in range(highway_scenes.shape[0]):
        synthetic = render_features(highway_scenes[i], cfg)
        assert torch.equal(features["obs", "lidar"][i], synthetic["obs", "lidar"])
        assert (features["obs", "camera"][i].int() - synthetic["obs", "camera"].int()).abs().float().mean() < 3


def test_the_dataset_names_each_scenes_files(navsim_dataset):
    dataset, root = navsim_dataset
    record = json.loads((dataset / SENSOR_FILES).read_text())
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert SENSOR_FILES in manifest["files"]  # in the file table: checked like the scenes
    assert record["blobs"] == str((root / "sensor_blobs" / "test").resolve())
    assert [s["token"] for s in record["scenes"]] == manifest["tokens"]
    assert record["scenes"][0]["files"][0] == f"{manifest['log_names'][0]}/MergedPointCloud/{manifest['tokens'][0]}.pcd"


def test_source_synthetic_and_the_source_check(navsim_dataset, from_files, tmp_path):
    """source.camera_lidar=synthetic renders a NAVSIM dataset's sensors from its tensors; a
    cache is refused when a fixed source other than its own is asked for (auto reads either)."""
    dataset, _ = navsim_dataset
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy, ignore=shutil.ignore_patterns("features"))
    synthetic = SensorConfig(source=SourceConfig(camera_lidar="synthetic"))
    _, manifest = build_feature_cache(copy, synthetic)
    assert manifest["camera_lidar_source"] == "synthetic"
    load_features(copy, SensorConfig())  # auto: either
    with pytest.raises(DatasetError, match="holds synthetic camera and LiDAR features, source.camera_lidar=files was requested"):
        load_features(copy, SensorConfig(source=SourceConfig(camera_lidar="files")))
    with pytest.raises(DatasetError, match="holds files camera and LiDAR features, source.camera_lidar=synthetic"):
        load_features(dataset, synthetic)


def broken_copy(navsim_dataset, tmp_path, sensor, edit):
    """The export copied and read again, with one scene's ``sensor`` file edited: (dataset, token, file)."""
    from idol_rl.worlds.navsim import SceneFilter, import_dataset

    _, root = navsim_dataset
    shutil.copytree(root, tmp_path / "export")
    ds, _ = import_dataset(tmp_path / "ds", tmp_path / "export", tmp_path / "export" / "maps", split=Split.TEST,
                           log_folder="test", scene_filter=SceneFilter())
    record = json.loads((ds / SENSOR_FILES).read_text())
    scene = record["scenes"][1]
    path = tmp_path / "export" / "sensor_blobs" / "test" / scene["files"][record["sensors"].index(sensor)]
    edit(path)
    return ds, scene["token"], path


@pytest.mark.parametrize("sensor, edit, named", [
    ("CAM_R0", lambda p: p.unlink(), "1 sensor file(s) of 1 of the 3 scenes of '{ds}' are missing or empty, first: scene {token} CAM_R0 '{path}'"),
    ("CAM_F0", lambda p: p.write_bytes(p.read_bytes()[:3000]), "scene {token}: JPEG '{path}': no end-of-image marker (3000 bytes; truncated)"),
    ("lidar", lambda p: p.write_bytes(p.read_bytes()[:-10]), "scene {token}: PCD '{path}': "),
])
def test_missing_or_truncated_files_are_named_or_fall_back_by_config(navsim_dataset, highway_scenes, tmp_path, sensor, edit, named):
    ds, token, path = broken_copy(navsim_dataset, tmp_path, sensor, edit)
    with pytest.raises(SensorFileError) as err:
        build_feature_cache(ds, SensorConfig())
    assert named.format(ds=ds, token=token, path=path) in str(err.value)
    assert not (ds / "features").exists()  # nothing written half
    fallback = SensorConfig(source=SourceConfig(missing="synthetic"))
    _, manifest = build_feature_cache(ds, fallback)
    assert manifest["camera_lidar_source"] == "files" and manifest["synthetic_fallback"]["scenes"] == [1]
    assert str(path) in manifest["synthetic_fallback"]["reasons"]["1"]
    from idol_rl.data import load_scenes

    features, scenes = load_features(ds, fallback), load_scenes(ds)
    assert torch.equal(features["obs", "camera"][1], render_features(scenes[1], fallback)["obs", "camera"])  # that scene: synthetic
    assert not torch.equal(features["obs", "camera"][0], render_features(scenes[0], fallback)["obs", "camera"])  # the others: files (JPEG)


def test_features_command_reads_the_source_block(navsim_dataset, tmp_path, capsys):
    """`idol-rl features`: source.camera_lidar, source.missing and source.blobs_root are read (and checked)."""
    ds, _, _ = broken_copy(navsim_dataset, tmp_path, "CAM_L0", lambda p: p.unlink())
    small = ["camera.size=[32,128]", "lidar.pixels_per_m=1.0", "bev.resolution_m=1.0", "progress=false"]
    assert main(["features", f"dataset={ds}", *small]) == 1
    assert "are missing or empty, first: scene" in capsys.readouterr().err
    assert main(["features", f"dataset={ds}", f"source.blobs_root={tmp_path / 'nowhere'}", *small]) == 1
    assert f"the blobs folder '{tmp_path / 'nowhere'}' does not exist (if the data moved: source.blobs_root=" in capsys.readouterr().err
    assert main(["features", f"dataset={ds}", "source.missing=maybe", *small]) == 1
    assert "source.missing must be one of ['error', 'synthetic'], got 'maybe'" in capsys.readouterr().err
    assert main(["features", f"dataset={ds}", "source.missing=synthetic", *small]) == 0
    assert "camera and LiDAR: files (1 scenes synthetic" in capsys.readouterr().out
    assert main(["features", f"dataset={ds}", "source.camera_lidar=synthetic", "overwrite=true", *small]) == 0
    assert "camera and LiDAR: synthetic" in capsys.readouterr().out
    assert np.isfinite(load_features(ds)["obs", "lidar"].numpy()).all()


def test_workers_read_the_files_and_report_their_fallbacks(navsim_dataset, tmp_path):
    """workers=2: the spawned processes read each scene's files and return the scenes that
    fell back; the cache equals the one-process cache."""
    ds, _, _ = broken_copy(navsim_dataset, tmp_path, "CAM_F0", lambda p: p.write_bytes(p.read_bytes()[:100]))
    cfg = SensorConfig(source=SourceConfig(missing="synthetic"))
    _, one = build_feature_cache(ds, cfg)
    first = load_features(ds, cfg).to_tensordict()
    _, two = build_feature_cache(ds, cfg, overwrite=True, workers=2)
    assert two["synthetic_fallback"] == one["synthetic_fallback"] and one["synthetic_fallback"]["scenes"] == [1]
    assert (load_features(ds, cfg).to_tensordict() == first).all()
