"""``idol-rl eval`` on each backend (issue 16): the test split scored in shards by workers that
load the checkpoint themselves gives the report files of one process, byte for byte
(backend=local with 1 and 2 workers, backend=ray with 1 and 2); a Ray worker killed mid-shard
is redone; a stopped evaluation continues from its finished shards; the backend keys."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import pytest
import torch

from idol_rl.cli import compose, main
from idol_rl.data import load_scenes
from idol_rl.data.distributed import Backend, Shard
from idol_rl.trainers.sharded_eval import STORE, EvalShard, score_test_shards

pytestmark = pytest.mark.timeout(400)
REPORT = ("report.json", "report.md", "diagnostics.json", "per_scene.csv")
#: 6 test scenes in scoring batches of 2, shards of 2 batches: shards of 4 and 2 scenes
EVAL = ["batch_size=2", "shard_size=4", "ego_mlp_steps=5", "threads=1", "report.html=false", "progress=false"]


@pytest.fixture(scope="module")
def run(small_dataset, tmp_path_factory):
    """A pretrained run (1 step) with 6 test scenes, and its report folder of backend=local, 1 worker."""
    tmp = tmp_path_factory.mktemp("eval_backends")
    root = tmp / "data"
    shutil.copytree(small_dataset[0], root / "highway_train_n24_s3")
    run = tmp / "run"
    args = [f"data.root={root}", "data.train_scenes=24", "data.test_scenes=6", "data.seed=3", "data.workers=1", f"run_dir={run}",
            "train.steps=1", "buffer.batch_size=2", "progress=false", "logger=none", "threads=1", "eval.baselines=false",
            "eval.batch_size=2", "report.html=false"]
    assert main(["pretrain", *args]) == 0
    assert main(["eval", f"checkpoint={run}", *EVAL]) == 0
    return run, run / "eval"


def assert_same_report(got: Path, want: Path) -> None:
    for name in REPORT:
        assert (got / name).read_bytes() == (want / name).read_bytes(), name
    assert sorted(p.name for p in got.iterdir()) == sorted([*REPORT, "eval_config.json"])  # the shard store is gone


def test_local_eval_is_the_unsharded_evaluation(run):
    """backend=local with 1 worker scores in this process the planner the pretraining run evaluated."""
    folder, out = run
    assert json.loads((out / "report.json").read_text())["idol (ours)"] == json.loads((folder / "report.json").read_text())["idol (ours)"]
    assert set(json.loads((out / "report.json").read_text())) == {"idol (ours)", "constant velocity", "ego-status MLP",
                                                                  "PDM-Closed (privileged)", "human log"}


def test_local_pool_gives_the_same_report(run, tmp_path):
    folder, reference = run
    assert main(["eval", f"checkpoint={folder}", f"out={tmp_path / 'ev'}", "workers=2", *EVAL]) == 0
    assert_same_report(tmp_path / "ev", reference)


@pytest.mark.parametrize("workers", [1, 2])
def test_ray_gives_the_same_report(run, tmp_path, local_ray, workers):
    folder, reference = run
    assert main(["eval", f"checkpoint={folder}", f"out={tmp_path / 'ev'}", "backend=ray", f"workers={workers}", "ray.max_retries=1",
                 *EVAL]) == 0
    assert_same_report(tmp_path / "ev", reference)


def work_of(folder: Path) -> EvalShard:
    """The EvalShard ``idol-rl eval checkpoint=FOLDER`` builds (no baselines), as `eval` builds it."""
    from idol_rl.sensors.features import configured_sensors
    from idol_rl.trainers.common import sensor_overrides

    cfg = json.loads((folder / "config.json").read_text())
    test = Path(cfg["data"]["root"]) / "highway_test_n6_s3"
    return EvalShard(str(folder / "checkpoint.pt"), "anchor", str(test), configured_sensors(sensor_overrides(cfg["model"])),
                     cfg["scorer_version"], "log", 2, "cpu", threads=1)



@dataclasses.dataclass(frozen=True)
class KillOnce(EvalShard):
    """Ends its worker process (os._exit, as the OOM killer would) the first time it scores the
    shard starting at scene ``victim``; the file ``marker`` records that it did."""

    victim: int = 0
    marker: str = ""

    def __call__(self, shard: Shard, folder: Path) -> None:
        if shard.start == self.victim and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os._exit(1)
        super().__call__(shard, folder)


@dataclasses.dataclass(frozen=True)
class Counted(EvalShard):
    """Leaves a file ``START.PID`` in ``log`` for every shard it scores; raises KeyboardInterrupt
    (a stopped command) at the shard starting at ``stop_at``."""

    log: str = ""
    stop_at: int = -1

    def __call__(self, shard: Shard, folder: Path) -> None:
        if shard.start == self.stop_at:
            raise KeyboardInterrupt
        (Path(self.log) / f"{shard.start}.{os.getpid()}").touch()
        super().__call__(shard, folder)


def assert_same_scores(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for name in want:
        assert list(got[name].keys(include_nested=True, leaves_only=True)) == list(want[name].keys(include_nested=True, leaves_only=True))
        assert (got[name] == want[name]).all(), name


def test_ray_worker_killed_mid_shard_gives_complete_identical_scores(run, tmp_path, local_ray):
    folder, _ = run
    work = work_of(folder)
    n = int(load_scenes(work.test).shape[0])
    reference = score_test_shards(work, n, tmp_path / "local", shard_size=2)
    marker = tmp_path / "killed"
    killed = KillOnce(**{f.name: getattr(work, f.name) for f in dataclasses.fields(work)}, victim=2, marker=str(marker))
    got = score_test_shards(killed, n, tmp_path / "ray", shard_size=2, backend=Backend("ray", workers=2, max_retries=1))
    assert marker.exists()  # the worker of the second shard died once, and its shard was redone
    assert_same_scores(got, reference)


def test_stopped_eval_continues_from_its_finished_shards(run, tmp_path):
    folder, _ = run
    work = work_of(folder)
    fields = {f.name: getattr(work, f.name) for f in dataclasses.fields(work)}
    n, log = int(load_scenes(work.test).shape[0]), tmp_path / "log"
    log.mkdir()
    reference = score_test_shards(work, n, tmp_path / "ref", shard_size=2)
    with pytest.raises(KeyboardInterrupt):
        score_test_shards(Counted(**fields, log=str(log), stop_at=2), n, tmp_path / "ev", shard_size=2)
    assert sorted(p.name for p in (tmp_path / "ev" / STORE).iterdir()) == ["inputs.json", "shard_00000"]
    with pytest.raises(ValueError, match=r"holds shards of other inputs \(differing: \['shard_size'\]\); delete it"):
        score_test_shards(work, n, tmp_path / "ev", shard_size=4)
    got = score_test_shards(Counted(**fields, log=str(log)), n, tmp_path / "ev", shard_size=2)
    assert sorted(int(p.name.split(".")[0]) for p in log.iterdir()) == [0, 2, 4]  # scenes 0-1 were not scored again
    assert_same_scores(got, reference)
    with pytest.raises(ValueError, match=r"key 'shard_size' must be a multiple of batch_size=2 .*, got 3"):
        score_test_shards(work, n, tmp_path / "ev3", shard_size=3)


def test_eval_backend_keys():
    assert Backend.from_config(compose("eval", ["checkpoint=x"])) == Backend("local", 1, None, 3)
    cfg = compose("eval", ["checkpoint=x", "backend=ray", "workers=4", "ray.address=auto", "ray.max_retries=0"])
    assert Backend.from_config(cfg) == Backend("ray", 4, "auto", 0)
    assert compose("eval", ["checkpoint=x"]).shard_size == 64


def test_eval_on_ray_refuses_a_gpu_device(run, tmp_path, capsys, monkeypatch):
    import idol_rl.device

    monkeypatch.setattr(idol_rl.device, "resolve_device", lambda name: torch.device("cuda:0"))
    folder, _ = run
    assert main(["eval", f"checkpoint={folder}", f"out={tmp_path / 'ev'}", "backend=ray", "device=cuda", *EVAL]) == 1
    assert "device=cuda: backend=ray scores on Ray tasks of 1 CPU each, which see no GPU" in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()
