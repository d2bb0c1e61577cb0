"""On-disk datasets: memory-mapped loading, manifests, atomic writes, clear errors."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict.memmap import MemoryMappedTensor

from idol_rl.data import DatasetError, load_manifest, load_scenes, save_scenes
from idol_rl.data.dataset import FORMAT_VERSION


def test_load_is_memory_mapped(small_dataset):
    path, manifest = small_dataset
    td = load_scenes(path)
    assert td.batch_size == torch.Size([24])
    assert isinstance(td.get(("world", "ego", "pose")), MemoryMappedTensor)
    assert load_manifest(path)["num_scenes"] == manifest["num_scenes"] == 24


def test_save_and_reload_round_trip(family_scenes, tmp_path):
    out = save_scenes(family_scenes, tmp_path / "ds", {"world": "highway"})
    back = load_scenes(out)
    assert (back == family_scenes).all()
    with pytest.raises(FileExistsError, match="exists"):
        save_scenes(family_scenes, tmp_path / "ds", {})
    save_scenes(family_scenes[:3], tmp_path / "ds", {}, overwrite=True)
    assert load_scenes(tmp_path / "ds").shape == (3,)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ds.lock", "ds"], "temporary folders left behind"


def test_invalid_scenes_are_not_written(family_scenes, tmp_path):
    bad = family_scenes.clone()
    bad["world", "ego", "pose"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="world.ego.pose"):
        save_scenes(bad, tmp_path / "ds", {})
    assert not (tmp_path / "ds").exists()


def test_clear_errors_for_broken_folders(small_dataset, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_scenes(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="manifest.json' is missing"):
        load_scenes(tmp_path / "empty")
    (tmp_path / "empty" / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_scenes(tmp_path / "empty")
    (tmp_path / "empty" / "manifest.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(DatasetError, match="format_version 99"):
        load_scenes(tmp_path / "empty")
    (tmp_path / "empty" / "manifest.json").write_text(json.dumps({"format_version": FORMAT_VERSION, "num_scenes": 3}))
    with pytest.raises(DatasetError, match="scenes' is missing"):
        load_scenes(tmp_path / "empty")


def test_atomic_write_gives_the_permissions_open_would(tmp_path):
    """Reports, manifests and checkpoints written through a temporary file get 0666 less the
    umask, as open() gives, not mkstemp's private 0600 (run folders are read by others)."""
    import os
    import stat

    from idol_rl.data.dataset import atomic_write_text

    mask = os.umask(0o022)
    os.umask(mask)
    path = tmp_path / "report.md"
    atomic_write_text(path, "# report\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert path.read_text() == "# report\n" and not list(tmp_path.glob(".report.md.*"))
