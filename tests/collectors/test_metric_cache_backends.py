"""The metric cache on each backend (issue 16): backend=local with 1 or 2 workers and
backend=ray give the same files, bit for bit; a Ray worker killed mid-shard is redone and
the cache is still complete and identical; the backend keys of ``idol-rl cache``."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from idol_rl.cli import compose, main
from idol_rl.collectors.metric_cache import META, build_metric_cache, load_metric_cache
from idol_rl.data.dataset import save_scenes
from idol_rl.data.distributed import Backend, ShardError
from idol_rl.sim import PDMScorer
from tests.sim.builders import random_plans, random_scene, stack_scenes

pytestmark = pytest.mark.timeout(300)
KEYS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "score", "progress")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """10 scenes and 12 anchors; the reference cache built in this process (backend local, 1 worker)."""
    root = tmp_path_factory.mktemp("cache_backends")
    rng = np.random.default_rng(11)
    save_scenes(stack_scenes([random_scene(rng, i) for i in range(10)]), root / "ds", {"world": "test", "split": "train"})
    torch.save(random_plans(rng, 12, 8.0), root / "anchors.pt")
    reference = build_metric_cache(root / "ds", root / "anchors.pt", batch_size=3, out=root / "reference")
    return root / "ds", root / "anchors.pt", reference


def files(cache: Path) -> dict:
    """The cache's file table (sizes and SHA-256) and the names of everything in the folder."""
    return {"table": json.loads((cache / META).read_text())["files"], "entries": sorted(p.name for p in cache.iterdir())}


def assert_same_cache(got: Path, want: Path) -> None:
    assert files(got) == files(want)
    a, b = load_metric_cache(got, verify=True), load_metric_cache(want, verify=True)
    for key in KEYS:
        assert torch.equal(a["candidates", key], b["candidates", key]), key
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):  # every entry of the rows, the trajectories and indices too
        assert torch.equal(a[key], b[key]), key


class KillOnceScorer(PDMScorer):
    """Ends its worker process (os._exit, as the OOM killer would) the first time it is asked to
    score scene ``victim``: the marker file ``marker`` records that it did."""

    def __init__(self, *a, victim: int, marker: str, **kw):
        super().__init__(*a, **kw)
        self.victim, self.marker = victim, marker

    def __call__(self, scenes, trajectories, **kw):
        if self.victim in scenes["meta", "scene_id"].tolist() and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os._exit(1)
        return super().__call__(scenes, trajectories, **kw)


def test_local_pool_gives_the_same_cache(dataset, tmp_path):
    ds, anchors, reference = dataset
    out = build_metric_cache(ds, anchors, batch_size=3, out=tmp_path / "c", backend=Backend("local", workers=2), threads=1)
    assert_same_cache(out, reference)
    assert files(reference)["entries"] == ["anchors.pt", "meta.json", "rows"]  # no shard left in a finished cache


@pytest.mark.parametrize("workers", [1, 2])
def test_ray_gives_the_same_cache(dataset, tmp_path, local_ray, workers):
    ds, anchors, reference = dataset
    out = build_metric_cache(ds, anchors, batch_size=3, out=tmp_path / "c", backend=Backend("ray", workers=workers))
    assert_same_cache(out, reference)


def test_ray_worker_killed_mid_shard_gives_a_complete_identical_cache(dataset, tmp_path, local_ray):
    ds, anchors, reference = dataset
    marker = tmp_path / "killed"
    scorer = KillOnceScorer("v2", victim=4, marker=str(marker))  # the second shard (scenes 3-5) dies once
    out = build_metric_cache(ds, anchors, batch_size=3, out=tmp_path / "c", scorer=scorer,
                             backend=Backend("ray", workers=2, max_retries=1))
    assert marker.exists()
    assert_same_cache(out, reference)


class RecordingScorer(PDMScorer):
    """Leaves a file ``SCENE.PID`` in ``log`` for every scene it scores, in whichever worker."""

    def __init__(self, *a, log: str, **kw):
        super().__init__(*a, **kw)
        self.log = log

    def __call__(self, scenes, trajectories, **kw):
        for i in scenes["meta", "scene_id"].tolist():
            (Path(self.log) / f"{i}.{os.getpid()}").touch()
        return super().__call__(scenes, trajectories, **kw)


def test_interrupted_cache_continues_on_another_backend(dataset, tmp_path, local_ray):
    """A local build stopped in its second shard is finished on Ray: the first shard is not
    scored again, and the cache is the reference's."""
    ds, anchors, reference = dataset

    class StopAtSecondCall(PDMScorer):
        calls = 0

        def __call__(self, scenes, trajectories, **kw):
            StopAtSecondCall.calls += 1
            if StopAtSecondCall.calls == 2:
                raise KeyboardInterrupt
            return super().__call__(scenes, trajectories, **kw)

    with pytest.raises(KeyboardInterrupt):
        build_metric_cache(ds, anchors, batch_size=3, out=tmp_path / "c", scorer=StopAtSecondCall("v2"))
    assert not (tmp_path / "c").exists()
    shards = tmp_path / ".c.partial" / "shards"
    assert sorted(p.name for p in shards.iterdir()) == ["inputs.json", "shard_00000"]
    (tmp_path / "log").mkdir()
    out = build_metric_cache(ds, anchors, batch_size=3, out=tmp_path / "c", scorer=RecordingScorer("v2", log=str(tmp_path / "log")),
                             backend=Backend("ray", workers=2))
    assert sorted(int(f.name.split(".")[0]) for f in (tmp_path / "log").iterdir()) == list(range(3, 10))
    assert str(os.getpid()) not in {f.name.split(".")[1] for f in (tmp_path / "log").iterdir()}  # scored by Ray's workers
    assert_same_cache(out, reference)
    assert not (tmp_path / ".c.partial").exists()


def test_cli_cache_on_ray_reports_progress(dataset, tmp_path, capsys, local_ray):
    ds, anchors, reference = dataset
    out = tmp_path / "cli"
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", "batch_size=3", f"out={out}", "backend=ray", "workers=2",
                 "ray.max_retries=1", "progress=true"]) == 0
    text = capsys.readouterr().out
    assert "metric cache: 10/10 scenes" in text and "backend=ray workers=2" in text
    assert text.count("metric cache: ") == 4  # one line per finished shard, across workers
    assert_same_cache(out, reference)


def test_backend_keys_are_read_from_the_config():
    assert Backend.from_config(compose("cache")) == Backend("local", 1, None, 3)
    cfg = compose("cache", ["backend=ray", "workers=4", "ray.address=auto", "ray.max_retries=0"])
    assert Backend.from_config(cfg) == Backend("ray", 4, "auto", 0)
    assert Backend.from_config(compose("generate", ["ray.address=ray://head:10001"])).address == "ray://head:10001"
    # the keys' prefix reaches every error the backend raises
    collector = compose("finetune", ["checkpoint=x", "collector.backend=ray", "collector.workers=2"]).collector
    assert Backend.from_config(collector, keys="collector.") == Backend("ray", 2, None, 3, "collector.")
    for bad, named in [({"workers": 0}, "collector.workers must be >= 1, got 0"),
                       ({"max_retries": -1}, "collector.ray.max_retries must be >= 0, got -1"),
                       ({"name": "spark"}, "collector.backend must be one of ['local', 'ray'], got 'spark'")]:
        with pytest.raises(ValueError, match=re.escape(named)):
            Backend(**{"name": "ray", "keys": "collector.", **bad})


def test_ray_address_reaches_ray_init(monkeypatch):
    """ray.address=null starts a Ray of its own with `workers` CPUs (never a cluster found in
    the environment); an address is passed to ray.init as it is; a Ray started is shut down."""
    ray = pytest.importorskip("ray")
    from idol_rl.data.distributed import ray_session

    calls = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append(kw))
    monkeypatch.setattr(ray, "shutdown", lambda: calls.append("shutdown"))
    with ray_session(Backend("ray", workers=3)):
        pass
    with ray_session(Backend("ray", workers=3, address="auto")):
        pass
    assert calls[0]["address"] == "local" and calls[0]["num_cpus"] == 3 and calls[1] == "shutdown"
    assert calls[2]["address"] == "auto" and "num_cpus" not in calls[2] and calls[3] == "shutdown"

    def no_cluster(**kw):
        raise ConnectionError("Could not find any running Ray instance.\nmore")

    monkeypatch.setattr(ray, "init", no_cluster)
    with pytest.raises(ShardError, match=r"ray.address='auto': Could not find any running Ray instance. \(start the cluster"):
        with ray_session(Backend("ray", address="auto")):
            pass


@pytest.mark.parametrize(("args", "named"), [
    (["backend=spark"], "key 'backend' must be one of ['local', 'ray'], got 'spark'"),
    (["workers=0"], "key 'workers' must be >= 1, got 0"),
    (["ray.max_retries=-1"], "key 'ray.max_retries' must be >= 0, got -1"),
    (["ray.address=[1]"], "key 'ray.address'"),
])
def test_cli_cache_refuses_bad_backend_keys(dataset, tmp_path, capsys, args, named):
    ds, anchors, _ = dataset
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", f"out={tmp_path / 'c'}", *args]) == 1
    assert named in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_cli_cache_without_the_cluster_it_names_writes_nothing(dataset, tmp_path, capsys, monkeypatch):
    ray = pytest.importorskip("ray")

    def no_cluster(**kw):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_cluster)
    ds, anchors, _ = dataset
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", f"out={tmp_path / 'c'}", "backend=ray", "ray.address=auto",
                 "progress=false"]) == 1
    assert "ray.address='auto': Could not find any running Ray instance." in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == [".c.lock"]  # no partial cache left to trip the next run
