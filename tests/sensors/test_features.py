"""Feature cache: round trip, atomic writes, manifest checks, and `idol-rl features`."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from idol_rl.cli import main
from idol_rl.data import SCENE_KEYS, SENSOR_KEYS, DatasetError, load_scenes, save_scenes, validate
from idol_rl.sensors import (
    BEVConfig,
    CameraConfig,
    LidarConfig,
    SensorConfig,
    build_feature_cache,
    load_features,
    render_features,
    stamp_ego,
)
from idol_rl.sensors import features as F
from idol_rl.sensors.bev import future_steps

SMALL = SensorConfig(
    lidar=LidarConfig(azimuth_resolution_deg=1.0, num_beams=16, pixels_per_m=1.0),
    camera=CameraConfig(size=(32, 128), map_resolution_m=0.25),
    bev=BEVConfig(resolution_m=1.0),
)
OVERRIDES = ["lidar.azimuth_resolution_deg=1.0", "lidar.num_beams=16", "lidar.pixels_per_m=1.0", "camera.size=[32,128]",
             "camera.map_resolution_m=0.25", "bev.resolution_m=1.0"]


@pytest.fixture
def dataset(tmp_path, scene, known_scene):
    return save_scenes(torch.stack([scene, known_scene]), tmp_path / "ds", {"world": "highway", "split": "train", "seed": 5})


def test_round_trip(dataset, scene, known_scene):
    out, manifest = build_feature_cache(dataset, SMALL)
    assert out == dataset / "features" and manifest["num_scenes"] == 2
    assert manifest["source"]["split"] == "train" and manifest["source"]["seed"] == 5
    assert set(manifest["renders_per_second"]) == {"camera", "lidar", "bev"}
    assert json.loads((out / "manifest.json").read_text())["sensors"]["camera"]["size"] == [32, 128]
    assert manifest["camera_lidar_source"] == "synthetic" and manifest["synthetic_fallback"]["count"] == 0  # source auto: a highway dataset
    feats = load_features(dataset, SMALL)
    assert feats.batch_size == (2,)
    assert feats["obs", "camera"].shape == (2, 3, 32, 128) and feats["obs", "camera"].dtype == torch.uint8
    assert feats["obs", "lidar"].shape == (2, 1, 64, 64) and feats["target", "bev_semantic_future"].shape == (2, 4, 32, 64)
    for i, s in enumerate((scene, known_scene)):
        ref = render_features(s, SMALL)
        for key in ref.keys(include_nested=True, leaves_only=True):
            assert torch.equal(feats[i][key], ref[key]), key
    joined = load_scenes(dataset).update(feats)  # scenes + features: the full sensor contract
    validate(joined, required=SCENE_KEYS + SENSOR_KEYS, check_finite=False)
    # the cached scene layers give back the cached future maps with the expert's ego box
    plan_idx, _ = future_steps(4)
    expert = torch.stack([scene["expert", "trajectory"], known_scene["expert", "trajectory"]])[:, plan_idx]  # [2, U, 3]
    assert torch.equal(stamp_ego(feats["target", "bev_scene_future"].as_subclass(torch.Tensor), expert, SMALL.bev),
                       feats["target", "bev_semantic_future"].as_subclass(torch.Tensor))


def test_render_observation_is_what_the_planner_reads(known_scene):
    from idol_rl.sensors import render_observation

    obs = render_observation(known_scene, SMALL)
    assert set(obs.keys(include_nested=True, leaves_only=True)) == {("obs", "camera"), ("obs", "lidar"), ("obs", "ego_status")}
    ref = render_features(known_scene, SMALL)
    assert torch.equal(obs["obs", "camera"], ref["obs", "camera"]) and torch.equal(obs["obs", "lidar"], ref["obs", "lidar"])
    assert torch.equal(obs["obs", "ego_status"], known_scene["obs", "ego_status"])


def test_workers_give_the_same_cache(tmp_path, scene, known_scene, empty_scene):
    scenes = torch.stack([scene, known_scene, empty_scene, known_scene])
    one = save_scenes(scenes, tmp_path / "one", {"world": "highway", "split": "train", "seed": 5})
    two = save_scenes(scenes, tmp_path / "two", {"world": "highway", "split": "train", "seed": 5})
    build_feature_cache(one, SMALL)
    _, manifest = build_feature_cache(two, SMALL, workers=2)
    assert manifest["workers"] == 2
    a, b = load_features(one, SMALL), load_features(two, SMALL)
    for key in a.keys(include_nested=True, leaves_only=True):
        assert torch.equal(a[key], b[key]), key
    with pytest.raises(ValueError, match="workers must be >= 1"):
        build_feature_cache(one, SMALL, workers=0, overwrite=True)


def test_atomic_and_no_silent_overwrite(dataset, monkeypatch):
    calls = {"n": 0}
    real = F.render_features

    def failing(scene, cfg, timings=None):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("renderer died")
        return real(scene, cfg, timings)

    monkeypatch.setattr(F, "render_features", failing)
    with pytest.raises(RuntimeError, match="renderer died"):
        build_feature_cache(dataset, SMALL)
    assert sorted(p.name for p in dataset.iterdir()) == [".features.lock", "manifest.json", "scenes"]  # nothing half written, no temp left
    monkeypatch.setattr(F, "render_features", real)
    build_feature_cache(dataset, SMALL)
    with pytest.raises(FileExistsError, match="overwrite=true"):
        build_feature_cache(dataset, SMALL)
    build_feature_cache(dataset, SMALL, overwrite=True)
    assert sorted(p.name for p in dataset.iterdir()) == [".features.lock", "features", "manifest.json", "scenes"]


def test_load_errors_name_the_file(dataset):
    with pytest.raises(DatasetError, match="features/manifest.json' is missing"):
        load_features(dataset)
    build_feature_cache(dataset, SMALL)
    with pytest.raises(DatasetError, match=r"other sensor settings than requested \(.*camera.size.*lidar.pixels_per_m"):
        load_features(dataset, SensorConfig())
    file = dataset / "features" / "manifest.json"
    m = json.loads(file.read_text())
    file.write_text(json.dumps({**m, "num_scenes": 3}))
    with pytest.raises(DatasetError, match="holds 3 scenes"):
        load_features(dataset)


def test_features_command(dataset, capsys):
    assert main(["features", f"dataset={dataset}", "progress=false", *OVERRIDES]) == 0
    text = capsys.readouterr().out
    assert "renders per second" in text and f"wrote {dataset / 'features'}" in text
    assert load_features(dataset, SMALL).batch_size == (2,)
    assert main(["features", f"dataset={dataset}", "lidar.num_beamz=3"]) == 2
    assert "num_beamz" in capsys.readouterr().err


def test_every_config_key_is_read():
    from idol_rl.cli import compose

    cfg = compose("features", ["dataset=x"])
    assert F.sensor_config(cfg) == SensorConfig()  # the YAML spells the defaults, every field
    assert F.sensor_config(compose("features", ["dataset=x", *OVERRIDES])) == SMALL


def test_a_manifest_from_before_a_sensor_field_existed_reads_as_its_default(dataset):
    """Caches rendered before lidar.center_x_m existed were rendered with the centred square."""
    build_feature_cache(dataset, SMALL)
    file = dataset / "features" / "manifest.json"
    m = json.loads(file.read_text())
    del m["sensors"]["lidar"]["center_x_m"]
    file.write_text(json.dumps(m))
    assert load_features(dataset, SMALL).shape[0] == m["num_scenes"]
    shifted = replace(SMALL, lidar=replace(SMALL.lidar, center_x_m=8.0))
    with pytest.raises(DatasetError, match=r"\(lidar.center_x_m\)"):
        load_features(dataset, shifted)


def test_files_source_needs_a_dataset_that_names_its_sensor_files(dataset):
    """source.camera_lidar=files on a dataset not read by `generate world=navsim` (no
    sensor_files.json) is refused naming the file, before anything is written."""
    from idol_rl.sensors.config import SourceConfig
    from idol_rl.sensors.files import SensorFileError

    with pytest.raises(SensorFileError, match=rf"'{dataset / 'sensor_files.json'}' is missing: the dataset names no sensor files"):
        build_feature_cache(dataset, replace(SMALL, source=SourceConfig(camera_lidar="files")))
    assert not (dataset / "features").exists()
