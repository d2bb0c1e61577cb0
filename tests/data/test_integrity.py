"""Datasets, feature caches and metric caches cannot be silently corrupted (issue 13, defects 2-4).

Each test here failed before the file tables, the copy-on-write loads, the ownership check
of ``overwrite`` and the folder locks: a truncated file loaded (and was zero-padded on disk),
random bytes of the right size loaded, an in-place edit reached the dataset, ``overwrite``
deleted a folder that was not a dataset, and a second writer silently replaced the first.
"""

from __future__ import annotations

import os
import shutil
import threading
import time

import numpy as np
import pytest
import torch

from idol_rl.collectors.metric_cache import META, ROWS, MetricCacheError, build_metric_cache, load_metric_cache
from idol_rl.data import DatasetError, load_scenes, save_scenes
from idol_rl.data.dataset import MANIFEST, SCENES, folder_lock, load_manifest
from idol_rl.sensors import BEVConfig, CameraConfig, LidarConfig, SensorConfig, build_feature_cache, load_features
from tests.sim.builders import random_plans, random_scene, stack_scenes

#: one file of a metric cache's storage: the aggregate score of every anchor [N, K]
LABELS = f"{ROWS}/candidates/score.memmap"

SMALL = SensorConfig(lidar=LidarConfig(azimuth_resolution_deg=2.0, num_beams=8, pixels_per_m=1.0),
                     camera=CameraConfig(size=(16, 64), map_resolution_m=0.5), bev=BEVConfig(resolution_m=2.0))


@pytest.fixture(scope="module")
def scenes():
    rng = np.random.default_rng(11)
    return stack_scenes([random_scene(rng, i) for i in range(4)])


@pytest.fixture
def dataset(scenes, tmp_path):
    return save_scenes(scenes, tmp_path / "ds", {"world": "test", "split": "train", "seed": 0})


def _largest(folder):
    return max((f for f in folder.rglob("*.memmap")), key=lambda f: f.stat().st_size)


def _scramble(file):
    """Random bytes of the file's own size."""
    size = file.stat().st_size
    file.write_bytes(np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8).tobytes())


def test_the_manifest_records_every_scene_file(dataset):
    files = load_manifest(dataset)["files"]
    on_disk = {f.relative_to(dataset).as_posix() for f in (dataset / SCENES).rglob("*") if f.is_file()}
    assert set(files) == on_disk
    assert all(entry["size"] == (dataset / name).stat().st_size and len(entry["sha256"]) == 64 for name, entry in files.items())


def test_a_truncated_scene_file_is_refused_by_name_and_left_as_it_is(dataset):
    file = _largest(dataset / SCENES)
    size = file.stat().st_size
    os.truncate(file, size // 3)
    with pytest.raises(DatasetError, match=rf"{file.name}' is {size // 3} bytes, .* recorded {size}"):
        load_scenes(dataset)
    assert file.stat().st_size == size // 3  # reading never pads the file


def test_random_bytes_of_the_right_size_fail_the_checksum(dataset):
    file = _largest(dataset / SCENES)
    _scramble(file)
    load_scenes(dataset, check=False)  # sizes only: loads (as documented)
    with pytest.raises(DatasetError, match=rf"{file.name}': SHA-256 .* differs"):
        load_scenes(dataset, verify=True)


def test_an_in_place_edit_of_a_loaded_dataset_never_reaches_the_file(dataset):
    pose = load_scenes(dataset)["world", "ego", "pose"]
    before = pose.clone()
    pose.add_(100.0)
    assert torch.equal(load_scenes(dataset, verify=True)["world", "ego", "pose"], before)


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(scenes, tmp_path):
    notes = tmp_path / "mine"
    notes.mkdir()
    (notes / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not an idol-rl dataset folder"):
        save_scenes(scenes, notes, {}, overwrite=True)
    assert (notes / "notes.txt").read_text() == "keep me"


def test_overwrite_refuses_a_dataset_holding_foreign_files_and_replaces_its_own(scenes, dataset):
    (dataset / "notes.txt").write_text("keep me")
    (dataset / SCENES / "extra.bin").write_bytes(b"x")
    with pytest.raises(FileExistsError, match="'notes.txt', 'scenes/extra.bin'"):
        save_scenes(scenes[:2], dataset, {}, overwrite=True)
    assert (dataset / "notes.txt").is_file() and load_scenes(dataset).shape == (4,)
    (dataset / "notes.txt").unlink()
    (dataset / SCENES / "extra.bin").unlink()
    build_feature_cache(dataset, SMALL)  # derived entries idol-rl wrote are replaced with the dataset
    save_scenes(scenes[:2], dataset, {}, overwrite=True)
    assert load_scenes(dataset).shape == (2,) and not (dataset / "features").exists()


def test_a_second_writer_waits_for_the_first_and_then_refuses(scenes, dataset, tmp_path):
    target = tmp_path / "shared"
    outcome = {}
    locked, release = threading.Event(), threading.Event()

    def first():  # holds the lock, publishes a dataset under the target name, releases
        with folder_lock(target):
            locked.set()
            release.wait(10)
            shutil.copytree(dataset, target)

    def second():
        try:
            save_scenes(scenes, target, {})
            outcome["second"] = "wrote"
        except FileExistsError as err:
            outcome["second"] = str(err)

    a = threading.Thread(target=first)
    a.start()
    locked.wait(10)
    b = threading.Thread(target=second)
    b.start()
    time.sleep(0.5)
    assert "second" not in outcome  # waiting on the lock, not racing
    release.set()
    a.join(10)
    b.join(10)
    assert "exists" in outcome["second"]
    assert load_scenes(target, verify=True).shape == (4,)  # the first writer's dataset, intact


def test_feature_cache_sizes_checksums_and_copy_on_write(dataset):
    out, _ = build_feature_cache(dataset, SMALL)
    features = load_features(dataset, SMALL, verify=True)
    camera = features["obs", "camera"]
    camera.fill_(7)
    assert not (load_features(dataset, SMALL)["obs", "camera"] == 7).all()
    file = _largest(out / "tensors")
    _scramble(file)
    load_features(dataset, SMALL)
    with pytest.raises(DatasetError, match=rf"{file.name}': SHA-256"):
        load_features(dataset, SMALL, verify=True)
    os.truncate(file, 10)
    with pytest.raises(DatasetError, match=rf"{file.name}' is 10 bytes"):
        load_features(dataset, SMALL)


def test_metric_cache_sizes_and_checksums(dataset, tmp_path):
    anchors = tmp_path / "anchors.pt"
    torch.save(random_plans(np.random.default_rng(1), 5, 8.0), anchors)
    out = build_metric_cache(dataset, anchors, version="v1", batch_size=2, out=tmp_path / "cache")
    load_metric_cache(out, verify=True)
    labels = out / LABELS
    raw = bytearray(labels.read_bytes())
    raw[-1] ^= 0xFF
    labels.write_bytes(bytes(raw))
    load_metric_cache(out)
    with pytest.raises(MetricCacheError, match=rf"{LABELS}': SHA-256"):
        load_metric_cache(out, verify=True)
    os.truncate(labels, 64)
    with pytest.raises(MetricCacheError, match=rf"{LABELS}' is 64 bytes"):
        load_metric_cache(out)
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="'notes.txt'"):
        build_metric_cache(dataset, anchors, version="v1", out=out, overwrite=True)
    assert (out / META).is_file() and (out / "notes.txt").is_file()


def test_a_manifest_without_the_file_table_is_refused(dataset):
    import json

    manifest = json.loads((dataset / MANIFEST).read_text())
    del manifest["files"]
    (dataset / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="records no file sizes"):
        load_scenes(dataset)


def test_validate_command_checks_the_dataset_and_its_caches(dataset, tmp_path, capsys):
    from idol_rl.cli import main

    build_feature_cache(dataset, SMALL)
    anchors = tmp_path / "anchors.pt"
    torch.save(random_plans(np.random.default_rng(1), 5, 8.0), anchors)
    build_metric_cache(dataset, anchors, version="v1", batch_size=2)
    assert main(["validate", f"dataset={dataset}"]) == 0
    out = capsys.readouterr().out
    assert out.count("| ok |") == 3 and "metric cache" in out and "feature cache" in out
    cache_labels = next(dataset.glob("metric_cache_*")) / LABELS
    raw = bytearray(cache_labels.read_bytes())
    raw[-1] ^= 0xFF
    cache_labels.write_bytes(bytes(raw))
    file = _largest(dataset / SCENES)
    os.truncate(file, 8)
    assert main(["validate", f"dataset={dataset}"]) == 1
    captured = capsys.readouterr()
    assert captured.out.count("FAILED") == 2 and captured.out.count("| ok |") == 1
    assert f"{file.name}' is 8 bytes" in captured.err and f"{LABELS}': SHA-256" in captured.err


def test_a_stale_temporary_folder_of_a_killed_writer_is_removed_by_the_next(scenes, tmp_path):
    stale = tmp_path / ".ds.ab12cd_3.tmp"  # as tempfile.mkdtemp names them
    (stale / SCENES).mkdir(parents=True)
    other = tmp_path / ".ds2.ab12cd_3.tmp"  # another target's: left alone
    other.mkdir()
    save_scenes(scenes, tmp_path / "ds", {})
    assert not stale.exists() and other.exists()


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in open(f"/proc/{pid}/task/{pid}/children").read().split()]
    except OSError:
        return []


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="reads /proc for the worker processes")
def test_sigterm_to_generate_stops_its_workers_and_leaves_no_temporary_folder(tmp_path):
    """Issue 13 defect 9: a killed generate left its workers alive for over a minute and its
    temporary folder behind."""
    import signal
    import subprocess
    import sys

    out = tmp_path / "ds"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "idol_rl.cli", "generate", f"out={out}", "num_scenes=200", "workers=2",
                             "progress=false"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(p.name.endswith(".tmp") for p in tmp_path.iterdir()):
        time.sleep(0.2)
    while time.monotonic() < deadline and len(_children(proc.pid)) < 2:  # the pool is up
        time.sleep(0.2)
    workers = _children(proc.pid)
    assert workers, "generate started no workers"
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    time.sleep(1.0)
    alive = [w for w in workers if os.path.exists(f"/proc/{w}") and "zombie" not in open(f"/proc/{w}/status").read().lower()]
    assert alive == [], f"workers {alive} outlived generate"
    # the shards finished by then are kept for a rerun (idol_rl.data.distributed), nothing half written is
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left in ([".ds.lock"], [".ds.lock", ".ds.shards"]), left
    if ".ds.shards" in left:
        assert all(p.name == "inputs.json" or p.name.startswith("shard_") for p in (tmp_path / ".ds.shards").iterdir())
