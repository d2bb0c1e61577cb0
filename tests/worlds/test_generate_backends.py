"""``idol-rl generate`` on each backend (issue 16): scenes simulated in shards on Ray give the
dataset of the local backend, file for file; an interrupted generation continues from its
finished shards; the backend keys of the command."""

from __future__ import annotations

import json

import pytest

from idol_rl.cli import compose, main
from idol_rl.data import load_scenes
from idol_rl.data.distributed import Backend
from idol_rl.worlds.highway import generate_dataset

pytestmark = pytest.mark.timeout(400)
N, SEED = 8, 21


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """8 scenes generated in this process in one shard (backend local, 1 worker)."""
    out, manifest = generate_dataset(tmp_path_factory.mktemp("generate") / "ds", N, seed=SEED, workers=1, progress=False,
                                     shard_size=N)
    return out, manifest


def assert_same_dataset(got, want) -> None:
    a, b = json.loads((got / "manifest.json").read_text()), json.loads((want / "manifest.json").read_text())
    assert a["files"] == b["files"]  # every file of scenes/, size and SHA-256
    for key in ("scene_seeds", "families", "quality", "num_scenes", "config", "keys"):
        assert a[key] == b[key], key
    assert sorted(p.name for p in got.iterdir()) == sorted(p.name for p in want.iterdir())
    assert (load_scenes(got, verify=True) == load_scenes(want)).all()


def test_cli_generate_on_ray_gives_the_local_dataset(reference, tmp_path, capsys, local_ray):
    out = tmp_path / "ds"
    assert main(["generate", f"num_scenes={N}", f"seed={SEED}", f"out={out}", "backend=ray", "workers=2", "shard_size=3",
                 "ray.max_retries=1", "progress=false"]) == 0
    assert f"{N} scenes in" in capsys.readouterr().out
    assert_same_dataset(out, reference[0])
    assert [p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")] == ["ds"]  # the shard store is gone


def test_interrupted_generation_continues_from_its_finished_shards(reference, tmp_path, monkeypatch):
    import idol_rl.worlds.highway.generate as G

    real, calls = G.simulate_scene, []

    def crash_at_fifth(*args, **kwargs):
        calls.append(args[0])
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(G, "simulate_scene", crash_at_fifth)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "ds", N, seed=SEED, progress=False, shard_size=2)
    store = tmp_path / ".ds.shards"
    assert not (tmp_path / "ds").exists()
    assert sorted(p.name for p in store.iterdir()) == ["inputs.json", "shard_00000", "shard_00001"]
    with pytest.raises(ValueError, match=r"holds shards of other inputs \(differing: \['seed'\]\)"):
        generate_dataset(tmp_path / "ds", N, seed=SEED + 1, progress=False, shard_size=2)
    monkeypatch.setattr(G, "simulate_scene", real)
    scenes_simulated = []
    monkeypatch.setattr(G, "_scene_task", lambda args, task=G._scene_task: scenes_simulated.append(args[0]) or task(args))
    out, _ = generate_dataset(tmp_path / "ds", N, seed=SEED, progress=False, shard_size=2)
    assert scenes_simulated == [4, 5, 6, 7]  # the finished shards are not simulated again
    assert_same_dataset(out, reference[0])
    assert not store.exists()


def test_generate_backend_keys(tmp_path, capsys):
    cfg = compose("generate", ["backend=ray", "ray.address=ray://head:10001", "workers=3"])
    assert Backend.from_config(cfg) == Backend("ray", 3, "ray://head:10001", 3)
    assert compose("generate").shard_size == 8
    assert main(["generate", "num_scenes=2", f"out={tmp_path / 'a'}", "shard_size=0"]) == 1
    assert "key 'shard_size' must be >= 1, got 0" in capsys.readouterr().err
    assert main(["generate", "num_scenes=2", f"out={tmp_path / 'a'}", "backend=dask"]) == 1
    assert "key 'backend' must be one of ['local', 'ray'], got 'dask'" in capsys.readouterr().err
    # world=navsim takes backend=ray too (tests/worlds/navsim/test_import_backends.py); without its data, nothing is started or written
    assert main(["generate", "world=navsim", "num_scenes=2", f"out={tmp_path / 'a'}", "backend=ray", "world.data_root=null"]) == 1
    assert "world.data_root and world.maps_root must be set" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
