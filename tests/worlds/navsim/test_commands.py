"""``idol-rl export`` and ``idol-rl generate world=navsim``: every key of configs/export.yaml
and configs/world/navsim.yaml is read (each test changes one and sees its effect)."""

from __future__ import annotations

import pickle

import pytest
import torch

from idol_rl.cli import compose, main
from idol_rl.data import load_manifest, load_scenes, save_scenes
from idol_rl.data.keys import Split


@pytest.fixture(scope="module")
def dataset(highway_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("navsim_cli") / "ds"
    save_scenes(highway_scenes, out, {"world": "highway", "split": "test"})
    return out


@pytest.fixture(scope="module")
def export_root(dataset, tmp_path_factory):
    """``idol-rl export`` of the dataset with split, location and map_version set."""
    root = tmp_path_factory.mktemp("navsim_cli") / "export"
    assert main(["export", f"dataset={dataset}", f"out={root}", "split=mini", "location=us-ma-boston", "map_version=v9.9"]) == 0
    return root


def generate(root, out, *args):
    return main(["generate", "world=navsim", f"world.data_root={root}", f"world.maps_root={root / 'maps'}", "split=val",
                 "world.log_folder=mini", "num_scenes=null", f"out={out}", "progress=false", *args])


def test_export_writes_the_layout_its_keys_name(export_root, dataset, capsys):
    assert sorted(p.name for p in (export_root / "navsim_logs" / "mini").iterdir()) == [f"idol-mini-{i:06d}.pkl" for i in range(3)]
    assert (export_root / "maps" / "us-ma-boston" / "v9.9" / "map.gpkg").is_file()
    frames = pickle.loads((export_root / "navsim_logs" / "mini" / "idol-mini-000000.pkl").read_bytes())
    assert frames[0]["map_location"] == "us-ma-boston"
    # overwrite: refused without, replaces with
    assert main(["export", f"dataset={dataset}", f"out={export_root}", "split=mini", "location=us-ma-boston",
                 "map_version=v9.9"]) == 1
    assert "pass overwrite=true" in capsys.readouterr().err
    assert main(["export", f"dataset={dataset}", f"out={export_root}", "split=mini", "location=us-ma-boston",
                 "map_version=v9.9", "overwrite=true"]) == 0
    assert main(["export", f"out={export_root}"]) == 1  # dataset has no value
    assert "dataset" in capsys.readouterr().err


def test_generate_world_navsim_reads_the_export(export_root, tmp_path, highway_scenes, capsys):
    out = tmp_path / "back"
    assert generate(export_root, out) == 0
    assert "read 3 NAVSIM scenes from 3 logs" in capsys.readouterr().out
    scenes = load_scenes(out, verify=True)
    manifest = load_manifest(out)
    assert manifest["world"] == "navsim" and manifest["split"] == "val" and manifest["log_folder"] == "mini"
    assert (scenes["meta", "split"] == int(Split.VAL)).all()
    assert torch.allclose(scenes["expert", "trajectory"], highway_scenes["expert", "trajectory"], atol=1e-4)
    # num_scenes caps the read; world.scene sizes the arrays; overwrite replaces
    assert generate(export_root, out, "num_scenes=2", "world.scene.max_objects=12", "overwrite=true") == 0
    scenes = load_scenes(out)
    assert scenes.shape == (2,) and scenes["world", "objects", "pose"].shape[1] == 12


def test_scene_filter_frame_interval_and_has_route(export_root, tmp_path):
    manifest_tokens = load_manifest_tokens(export_root, tmp_path)
    yaml = tmp_path / "filter.yaml"
    yaml.write_text("_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
                    f"num_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\nlog_names: null\n"
                    f"tokens:\n  - '{manifest_tokens[1]}'\n")
    assert generate(export_root, tmp_path / "one", f"world.scene_filter={yaml}") == 0
    assert load_manifest(tmp_path / "one")["tokens"] == [manifest_tokens[1]]
    # frame_interval=1 cuts a window at every frame; a 14-frame log holds one full window
    assert generate(export_root, tmp_path / "every", "world.frame_interval=1") == 0
    assert load_manifest(tmp_path / "every")["num_scenes"] == 3
    yaml.write_text("num_history_frames: 2\nnum_future_frames: 10\n")
    assert generate(export_root, tmp_path / "bad", f"world.scene_filter={yaml}") == 1


def load_manifest_tokens(root, tmp_path):
    assert generate(root, tmp_path / "all") == 0
    return load_manifest(tmp_path / "all")["tokens"]


def test_on_error_and_has_route(export_root, tmp_path, capsys):
    import shutil

    root = tmp_path / "broken"
    shutil.copytree(export_root, root)
    log = root / "navsim_logs" / "mini" / "idol-mini-000002.pkl"
    frames = pickle.loads(log.read_bytes())
    for f in frames:
        f["roadblock_ids"] = []
    log.write_bytes(pickle.dumps(frames))
    assert generate(root, tmp_path / "a") == 0  # world.has_route=true drops the routeless scene
    assert load_manifest(tmp_path / "a")["num_scenes"] == 2
    assert generate(root, tmp_path / "b", "world.has_route=false") == 1
    assert "none of the route's 0 roadblocks" in capsys.readouterr().err
    assert generate(root, tmp_path / "c", "world.has_route=false", "world.on_error=skip") == 0
    out = capsys.readouterr().out
    assert "skipped 1 (world.on_error=skip" in out and "idol-mini-000002.pkl" in out
    assert load_manifest(tmp_path / "c")["skipped"][0]["file"] == str(log)
    assert generate(root, tmp_path / "d", "world.on_error=maybe") == 1
    assert "key 'on_error' must be one of ['raise', 'skip']" in capsys.readouterr().err
    assert generate(root, tmp_path / "e", "world.sensors=require") == 1  # export writes no sensor blobs yet
    assert "sensor file(s) missing or empty" in capsys.readouterr().err


def test_roots_default_to_navsim_environment_variables(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(tmp_path / "openscene"))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(tmp_path / "maps"))
    cfg = compose("generate", ["world=navsim"])
    assert cfg.world.data_root == str(tmp_path / "openscene") and cfg.world.maps_root == str(tmp_path / "maps")
    monkeypatch.delenv("OPENSCENE_DATA_ROOT")
    assert compose("generate", ["world=navsim"]).world.data_root is None
    assert main(["generate", "world=navsim", f"out={tmp_path / 'x'}", "progress=false"]) == 1
    assert "world.data_root and world.maps_root must be set" in capsys.readouterr().err
    assert main(["generate", "num_scenes=null", f"out={tmp_path / 'y'}", "progress=false"]) == 1
    assert "num_scenes=null (every scene) is for world=navsim" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_world_blocks_become_sizes_and_scene_filters(exported):
    """world.scene is the reader's Sizes; frame_interval and has_route its SceneFilter, whose
    windows are NAVSIM's (a window every frame_interval frames, short ones dropped)."""
    from idol_rl.worlds.config import navsim_scene_filter, navsim_sizes
    from idol_rl.worlds.navsim import SceneFilter, Sizes, load_log
    from idol_rl.worlds.navsim.logs import cut_scenes

    world = compose("generate", ["world=navsim"]).world
    assert navsim_sizes(world) == Sizes()
    assert navsim_sizes(compose("generate", ["world=navsim", "world.scene.map_ahead=80"]).world).map_ahead == 80
    sf = navsim_scene_filter(compose("generate", ["world=navsim", "world.frame_interval=1", "world.has_route=false"]).world, 5)
    assert (sf.frame_interval, sf.has_route, sf.max_scenes) == (1, False, 5)
    assert navsim_scene_filter(world, None).frame_interval == 14  # NAVSIM's default: the window length
    root, manifest = exported
    path = root / "navsim_logs" / "test" / f"{manifest['logs'][0]}.pkl"
    frames = load_log(path)
    longer = frames + [dict(f, token=f"{f['token']}x") for f in frames[:6]]  # 20 frames
    assert [r.token for r in cut_scenes(path, longer, SceneFilter(frame_interval=1))] == [f["token"] for f in longer[3:10]]
    assert len(list(cut_scenes(path, longer, SceneFilter()))) == 1


def test_anchors_cache_features_and_validate_run_on_navsim_scenes(export_root, tmp_path, capsys):
    """The rest of the pipeline reads NAVSIM scenes unchanged: a train split read from the
    export -> anchors -> metric cache (v2) -> feature cache -> validate. This export has no
    sensor blobs: the feature cache of a NAVSIM dataset reads its files by default, so it
    names the missing files; source.camera_lidar=synthetic renders them from the scenes."""
    data = tmp_path / "navsim_train"
    assert main(["generate", "world=navsim", f"world.data_root={export_root}", f"world.maps_root={export_root / 'maps'}",
                 "split=train", "world.log_folder=mini", "num_scenes=null", f"out={data}", "progress=false"]) == 0
    assert main(["anchors", f"dataset={data}", "k=3"]) == 0
    assert main(["cache", f"dataset={data}", f"anchors={data / 'anchors_k3_seed0.pt'}", "batch_size=3", "progress=false"]) == 0
    assert "| epdms |" in capsys.readouterr().out
    assert main(["features", f"dataset={data}", "progress=false"]) == 1
    err = capsys.readouterr().err
    assert "12 sensor file(s) of 3 of the 3 scenes" in err and f"lidar '{export_root / 'sensor_blobs' / 'mini'}" in err
    assert main(["features", f"dataset={data}", "progress=false", "source.camera_lidar=synthetic"]) == 0
    assert main(["validate", f"dataset={data}"]) == 0
    out = capsys.readouterr().out
    assert "| dataset |" in out and "| metric cache |" in out and "| feature cache |" in out and "FAILED" not in out


def test_export_sensor_blobs_render_lidar_and_front_cameras(highway_scenes, tmp_path, capsys):
    """sensor_blobs=true: the current frame's LiDAR sweep (PCD, the simulated returns) and
    three front views (JPEG, the stitched render cut in three, each inside the border TransFuser
    crops away) exist, and a read with
    world.sensors=require accepts them."""
    import cv2
    import numpy as np

    from idol_rl.sensors.camera import render_camera
    from idol_rl.sensors.files import CROP_ROWS, CROP_SIDE, read_pcd
    from idol_rl.sensors.lidar import simulate_lidar

    data = tmp_path / "one"
    save_scenes(highway_scenes[:1], data, {"world": "highway", "split": "test"})
    root = tmp_path / "export"
    assert main(["export", f"dataset={data}", f"out={root}", "sensor_blobs=true"]) == 0
    assert "sensor blobs in" in capsys.readouterr().out
    frames = pickle.loads((root / "navsim_logs" / "test" / "idol-test-000000.pkl").read_bytes())
    blobs = root / "sensor_blobs" / "test"
    scene = highway_scenes[0]
    for k in (3,):  # the current frame
        cloud = read_pcd(blobs / frames[k]["lidar_path"])
        expected = simulate_lidar(scene, None, 5 * k).returns().numpy()
        assert cloud.names == ("x", "y", "z", "intensity", "ring", "lidar_info") and cloud.values.shape == (len(expected), 6)
        assert np.array_equal(cloud.xyz(), expected)
        image = render_camera(scene, None, 5 * k).permute(1, 2, 0).numpy()
        left = cv2.imread(str(blobs / frames[k]["cams"]["CAM_L0"]["data_path"]))[..., ::-1]
        front = cv2.imread(str(blobs / frames[k]["cams"]["CAM_F0"]["data_path"]))[..., ::-1]
        # each view inside TransFuser's crop border: 28 rows top and bottom, 416 columns each side of L0 / R0
        assert left.shape[:2] == (256 + 2 * CROP_ROWS, 341 + 2 * CROP_SIDE) and front.shape[:2] == (256 + 2 * CROP_ROWS, 342)
        inner = front[CROP_ROWS:-CROP_ROWS]
        assert np.abs(inner.astype(int) - image[:, 341:683].astype(int)).mean() < 3  # JPEG quality 95
        intrinsic = frames[k]["cams"]["CAM_F0"]["cam_intrinsic"]
        assert abs(intrinsic[0, 2] - 171) < 1e-9 and abs(intrinsic[1, 2] - (CROP_ROWS + 128)) < 1e-9
        assert abs(intrinsic[0, 0] - 171 / np.tan(np.radians(25))) < 1e-9
        assert abs(frames[k]["cams"]["CAM_L0"]["cam_intrinsic"][0, 2] - (CROP_SIDE + 341 / 2)) < 1e-9
    assert not (blobs / frames[2]["lidar_path"]).exists()  # other frames: none (TransFuser reads the current one)
    assert not (blobs / frames[3]["cams"]["CAM_B0"]["data_path"]).exists()  # nor the five cameras not rendered
    assert main(["generate", "world=navsim", f"world.data_root={root}", f"world.maps_root={root / 'maps'}", "split=test",
                 "num_scenes=null", f"out={tmp_path / 'back'}", "progress=false", "world.sensors=require"]) == 0


def test_pretrain_runs_on_navsim_scenes_and_finetune_refuses_to_generate_more(export_root, tmp_path, capsys):
    """`idol-rl pretrain data.train_dataset=... data.test_dataset=...` on scenes read by the NAVSIM
    world, end to end (anchors, metric cache, features, training, evaluation, report); a count
    that is not the dataset's is refused naming both; without sensor blobs the features are
    refused naming the missing files until a cache is built with source.missing=synthetic; fine-tuning that would generate scenes of
    the pretraining world (more train scenes, val scenes) is refused before any work."""
    from omegaconf import OmegaConf

    from idol_rl.paths import config_dir
    from idol_rl.trainers.common import sensor_overrides

    train, test = tmp_path / "navsim_train", tmp_path / "navsim_test"
    for split, out in (("train", train), ("test", test)):
        assert main(["generate", "world=navsim", f"world.data_root={export_root}", f"world.maps_root={export_root / 'maps'}",
                     f"split={split}", "world.log_folder=mini", "num_scenes=null", f"out={out}", "progress=false"]) == 0
    run = tmp_path / "run"
    args = ["pretrain", f"data.root={tmp_path / 'unused'}", f"data.train_dataset={train}", f"data.test_dataset={test}",
            "data.train_scenes=3", "data.test_scenes=3", "model.num_anchors=3", f"run_dir={run}", "train.steps=2", "threads=1",
            "buffer.batch_size=2", "eval.batch_size=2", "eval.baselines=false", "train.warmup_steps=1", "train.log_every=1",
            "logger=none", "progress=false", "report.html=false", "data.workers=1"]
    capsys.readouterr()
    assert main([*args[:-1], "data.test_scenes=4"]) == 1
    assert f"data.test_dataset='{test}' holds 3 scenes but data.test_scenes=4: set data.test_scenes=3" in capsys.readouterr().err
    assert main(args) == 1  # NAVSIM scenes: features from their sensor files, which this export lacks
    assert "sensor file(s) of 3 of the 3 scenes" in capsys.readouterr().err
    small = sensor_overrides(OmegaConf.load(config_dir() / "model" / "idol_small.yaml"))
    for data in (train, test):  # a partial download's way: the scenes without files get synthetic features
        assert main(["features", f"dataset={data}", "source.missing=synthetic", "progress=false", *small]) == 0
    assert main(args) == 0
    assert "| idol (ours) |" in (run / "report.md").read_text()
    assert not (tmp_path / "unused").exists() or not any((tmp_path / "unused").glob("highway_*"))  # nothing generated
    assert (train / "anchors_k3_seed0.pt").is_file()
    capsys.readouterr()
    assert main(["finetune", f"checkpoint={run}", f"run_dir={tmp_path / 'ft'}", "logger=none", "progress=false"]) == 1
    assert "fine-tuning cannot generate more scenes of it; set data.train_scenes=null" in capsys.readouterr().err
    assert main(["finetune", f"checkpoint={run}", f"run_dir={tmp_path / 'ft'}", "data.train_scenes=null", "eval.val_scenes=5",
                 "logger=none", "progress=false"]) == 1
    assert "set eval.val_scenes=0" in capsys.readouterr().err
    assert not (tmp_path / "ft").exists()
