"""``idol-rl generate world=navsim`` in shards of logs (issue 16): a local pool and Ray give the
dataset of the read in this process, file for file, with bad input skipped or raised as that
read meets it (``on_error``, ``num_scenes``)."""

from __future__ import annotations

import json
import shutil

import pytest

from idol_rl.cli import main
from idol_rl.data import load_scenes
from idol_rl.data.distributed import Backend
from idol_rl.data.keys import Split
from idol_rl.worlds.navsim import LogError, SceneFilter, import_dataset

pytestmark = pytest.mark.timeout(300)
#: the manifest entries that do not depend on how the logs were read (generation_seconds does)
#: shards of 1 log read one after the other in this process: the sharded read without a pool
SHARDS = Backend("local", workers=1)
SAME = ("files", "tokens", "log_names", "skipped", "num_scenes", "scene_filter", "config", "keys", "split", "sensors")


@pytest.fixture
def root(exported, tmp_path):
    """A private copy of the export (3 logs of 1 scene each; the tests break one)."""
    src, _ = exported
    shutil.copytree(src, tmp_path / "export")
    return tmp_path / "export"


def read(root, out, backend=None, **kw):
    return import_dataset(out, root, root / "maps", split=Split.TEST, log_folder="test", backend=backend,
                          **{"scene_filter": SceneFilter(), **kw})


def assert_same_dataset(got, want) -> None:
    a, b = json.loads((got / "manifest.json").read_text()), json.loads((want / "manifest.json").read_text())
    for key in SAME:
        assert a[key] == b[key], key
    assert sorted(p.name for p in got.iterdir()) == sorted(p.name for p in want.iterdir())
    assert (load_scenes(got, verify=True) == load_scenes(want)).all()
    assert not got.with_name(f".{got.name}.shards").exists()  # the shard store is gone


@pytest.mark.parametrize(("backend", "shard_size"), [(SHARDS, 1), (Backend("local", workers=2), 2)])
def test_sharded_read_gives_the_dataset_of_one_process(root, tmp_path, backend, shard_size):
    reference, _ = read(root, tmp_path / "ref")
    got, _ = read(root, tmp_path / "ds", backend, shard_size=shard_size)
    assert_same_dataset(got, reference)
    assert load_scenes(got)["meta", "scene_id"].tolist() == [0, 1, 2]  # the dataset's index, not the shard's


def test_bad_input_is_skipped_or_raised_as_one_process_meets_it(root, tmp_path):
    log = root / "navsim_logs" / "test" / "idol-test-000001.pkl"
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    reference, manifest = read(root, tmp_path / "ref", on_error="skip")
    got, _ = read(root, tmp_path / "ds", SHARDS, shard_size=1, on_error="skip")
    assert_same_dataset(got, reference)
    assert [row["file"] for row in manifest["skipped"]] == [str(log)]
    with pytest.raises(LogError, match=rf"log '{log}' is not a readable log pickle \(truncated"):
        read(root, tmp_path / "raised", SHARDS, shard_size=1)
    assert not (tmp_path / "raised").exists()
    assert (tmp_path / ".raised.shards" / "shard_00000").is_dir()  # the finished shards are kept for a rerun
    # num_scenes=1: a read in order stops before the broken log, so neither skips nor raises it
    one, _ = read(root, tmp_path / "one_ref", scene_filter=SceneFilter(max_scenes=1))
    got, manifest = read(root, tmp_path / "one", SHARDS, shard_size=1, scene_filter=SceneFilter(max_scenes=1))
    assert manifest["num_scenes"] == 1 and manifest["skipped"] == []
    assert_same_dataset(got, one)


def test_cli_generate_navsim_on_ray_gives_the_local_dataset(exported, tmp_path, capsys, local_ray):
    src, _ = exported

    def generate(out, *args):
        return main(["generate", "world=navsim", f"world.data_root={src}", f"world.maps_root={src / 'maps'}", "split=test",
                     "world.log_folder=test", "num_scenes=null", f"out={out}", "progress=false", *args])

    assert generate(tmp_path / "local") == 0
    assert generate(tmp_path / "ray" / "ds", "backend=ray", "workers=2", "shard_size=1", "ray.max_retries=1") == 0
    assert "read 3 NAVSIM scenes from 3 logs" in capsys.readouterr().out
    assert_same_dataset(tmp_path / "ray" / "ds", tmp_path / "local")
