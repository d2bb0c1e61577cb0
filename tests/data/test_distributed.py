"""Shards of a stage on the local backend and on Ray: atomic, idempotent shards, a rerun that
skips finished ones, a worker killed mid-shard, errors raised as they are."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from idol_rl.data.distributed import Backend, Shard, ShardError, make_shards, run_shards, shard_finished

pytestmark = pytest.mark.timeout(180)


@dataclass(frozen=True)
class Squares:
    """A stage's work: the squares of the shard's scene indices into ``squares.npy``; every call
    leaves a file in ``log`` (to count the attempts), and the first attempt at shard
    ``die_on`` calls os._exit (a worker killed mid-shard) or raises (``error``)."""

    log: str
    die_on: int | None = None
    error: bool = False
    always: bool = False

    def __call__(self, shard: Shard, folder: Path) -> None:
        log = Path(self.log)
        attempts = len(list(log.glob(f"{shard.name}.*")))
        (log / f"{shard.name}.{attempts}.{os.getpid()}").touch()
        np.save(folder / "half.npy", np.arange(shard.start, shard.stop) ** 2)  # half of the shard is on disk
        if shard.index == self.die_on and (attempts == 0 or self.always):
            if self.error:
                raise ValueError(f"scene {shard.start} is broken")
            os._exit(1)
        os.replace(folder / "half.npy", folder / "squares.npy")


def attempts(log: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for f in log.iterdir():
        counts[f.name.split(".")[0]] = counts.get(f.name.split(".")[0], 0) + 1
    return dict(sorted(counts.items()))


def squares(folders: list[Path]) -> np.ndarray:
    return np.concatenate([np.load(f / "squares.npy") for f in folders])


@pytest.fixture
def log(tmp_path) -> Path:
    (tmp_path / "log").mkdir()
    return tmp_path / "log"


def test_make_shards_cover_the_scenes_in_order():
    assert make_shards(7, 3) == [Shard(0, 0, 3), Shard(1, 3, 6), Shard(2, 6, 7)]
    assert make_shards(0, 3) == []
    assert str(Shard(4, 8, 10)) == "shard_00004 (scenes 8-9)"
    with pytest.raises(ValueError, match="shard_size must be >= 1, got 0"):
        make_shards(5, 0)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"name": "spark"}, "backend must be one of ['local', 'ray'], got 'spark'"),
    ({"workers": 0}, "workers must be >= 1, got 0"),
    ({"max_retries": -1}, "ray.max_retries must be >= 0, got -1"),
])
def test_backend_refuses_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        Backend(**kwargs)


def test_local_rerun_skips_finished_shards_and_redoes_broken_ones(tmp_path, log):
    store, shards = tmp_path / "store", make_shards(10, 3)
    seen = []
    folders = run_shards(Squares(str(log)), shards, store, {"stage": "squares"},
                         on_done=lambda shard, finished, total: seen.append((shard.index, finished, total)))
    assert seen == [(0, 3, 10), (1, 6, 10), (2, 9, 10), (3, 10, 10)]  # progress: scenes finished of all
    assert folders == [store / s.name for s in shards]
    np.testing.assert_array_equal(squares(folders), np.arange(10) ** 2)
    record = json.loads((store / "shard_00001" / "shard.json").read_text())
    assert (record["start"], record["stop"]) == (3, 6) and set(record["files"]) == {"squares.npy"}
    # a rerun does nothing; a shard whose file changed (same size) and a killed attempt's leftovers are redone / removed
    run_shards(Squares(str(log)), shards, store, {"stage": "squares"})
    assert attempts(log) == {s.name: 1 for s in shards}
    data = (store / "shard_00002" / "squares.npy").read_bytes()
    (store / "shard_00002" / "squares.npy").write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    assert not shard_finished(store, shards[2]) and shard_finished(store, shards[2], checksums=False)
    (store / ".shard_00003.abcdefgh.tmp").mkdir()
    again = run_shards(Squares(str(log)), shards, store, {"stage": "squares"})
    assert attempts(log) == {"shard_00000": 1, "shard_00001": 1, "shard_00002": 2, "shard_00003": 1}
    np.testing.assert_array_equal(squares(again), np.arange(10) ** 2)
    assert sorted(p.name for p in store.iterdir()) == ["inputs.json", *(s.name for s in shards)]
    with pytest.raises(ShardError, match=r"holds shards of other inputs \(differing: \['stage'\]\); delete it"):
        run_shards(Squares(str(log)), shards, store, {"stage": "cubes"})


def test_local_pool_gives_the_same_shards(tmp_path, log):
    folders = run_shards(Squares(str(log)), make_shards(7, 2), tmp_path / "store", {}, Backend("local", workers=2))
    np.testing.assert_array_equal(squares(folders), np.arange(7) ** 2)
    assert len({f.name.split(".")[2] for f in log.iterdir()}) >= 1  # ran in worker processes
    assert str(os.getpid()) not in {f.name.split(".")[2] for f in log.iterdir()}


def test_an_error_in_a_shard_is_raised_as_it_is_and_the_finished_shards_kept(tmp_path, log):
    store, shards = tmp_path / "store", make_shards(6, 2)
    with pytest.raises(ValueError, match="scene 2 is broken"):
        run_shards(Squares(str(log), die_on=1, error=True), shards, store, {})
    assert shard_finished(store, shards[0]) and not (store / shards[1].name).exists()
    assert not list(store.glob(".shard_*.tmp"))  # the failed attempt's temporary folder is gone
    (tmp_path / "log2").mkdir()
    with pytest.raises(ValueError, match="scene 0 is broken"):  # nothing finished: nothing left behind
        run_shards(Squares(str(tmp_path / "log2"), die_on=0, error=True), shards, tmp_path / "other", {})
    assert not (tmp_path / "other").exists()


@pytest.mark.parametrize("workers", [1, 2])
def test_ray_result_equals_local(tmp_path, log, local_ray, workers):
    shards = make_shards(9, 2)
    local = run_shards(Squares(str(log)), shards, tmp_path / "local", {})
    ray = run_shards(Squares(str(log)), shards, tmp_path / "ray", {}, Backend("ray", workers=workers))
    for a, b in zip(local, ray, strict=True):
        assert json.loads((a / "shard.json").read_text()) == json.loads((b / "shard.json").read_text())


def test_ray_worker_killed_mid_shard_is_redone(tmp_path, log, local_ray):
    shards, seen = make_shards(9, 2), []
    folders = run_shards(Squares(str(log), die_on=2), shards, tmp_path / "store", {}, Backend("ray", workers=2, max_retries=2),
                         on_done=lambda shard, finished, total: seen.append(finished))
    np.testing.assert_array_equal(squares(folders), np.arange(9) ** 2)
    assert attempts(log)["shard_00002"] == 2 and sorted(seen) == seen and seen[-1] == 9
    assert not list((tmp_path / "store").glob(".shard_*.tmp"))  # the killed attempt's half shard is not kept


def test_ray_worker_that_always_dies_is_reported_naming_the_shard(tmp_path, log, local_ray):
    with pytest.raises(ShardError, match=r"shard_00001 \(scenes 2-3\): its worker died 2 times \(ray.max_retries=1\)"):
        run_shards(Squares(str(log), die_on=1, always=True), make_shards(4, 2), tmp_path / "store", {},
                   Backend("ray", workers=2, max_retries=1))
    assert attempts(log)["shard_00001"] == 2


def test_ray_error_is_raised_as_it_is(tmp_path, log, local_ray):
    with pytest.raises(ValueError, match="scene 4 is broken"):
        run_shards(Squares(str(log), die_on=2, error=True), make_shards(6, 2), tmp_path / "store", {}, Backend("ray", 2))
    assert attempts(log)["shard_00002"] == 1  # an error in the stage's code is not retried
