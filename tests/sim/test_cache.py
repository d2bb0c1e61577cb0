"""The metric cache: contents, atomicity, resumption after an interruption, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from idol_rl.cli import main
from idol_rl.data.dataset import save_scenes
from idol_rl.sim import PDMScorer
from idol_rl.sim.cache import MetricCacheError, build_metric_cache, default_cache_dir, load_metric_cache
from tests.sim.builders import random_plans, random_scene, stack_scenes
from tests.sim.test_scorer_traffic import busy_scenes as traffic_scenes
from tests.sim.test_scorer_traffic import candidates as traffic_candidates


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    rng = np.random.default_rng(5)
    scenes = stack_scenes([random_scene(rng, i) for i in range(5)])
    save_scenes(scenes, root / "ds", {"world": "test", "split": "train"})
    torch.save(random_plans(rng, 6, 8.0), root / "anchors.pt")
    return root / "ds", root / "anchors.pt"


class CountingScorer(PDMScorer):
    """Counts the scenes it scores; raises KeyboardInterrupt on call number ``fail_at``."""

    def __init__(self, *a, fail_at: int | None = None, **kw):
        super().__init__(*a, **kw)
        self.fail_at, self.calls, self.scene_ids = fail_at, 0, []

    def __call__(self, scenes, trajectories, **kw):
        self.calls += 1
        if self.calls == self.fail_at:
            raise KeyboardInterrupt
        self.scene_ids += scenes["meta", "scene_id"].tolist()
        return super().__call__(scenes, trajectories, **kw)


def test_interrupted_cache_resumes_without_rescoring(dataset, tmp_path):
    ds, anchors = dataset
    reference = build_metric_cache(ds, anchors, version="v1", batch_size=2, out=tmp_path / "full")
    out = tmp_path / "resumed"
    first = CountingScorer("v1", fail_at=2)
    with pytest.raises(KeyboardInterrupt):
        build_metric_cache(ds, anchors, batch_size=2, out=out, scorer=first)
    assert not out.exists()  # nothing under the final name until complete
    with pytest.raises(MetricCacheError, match="interrupted build"):
        load_metric_cache(out)
    second = CountingScorer("v1")
    build_metric_cache(ds, anchors, batch_size=2, out=out, scorer=second)
    assert first.scene_ids == [0, 1]
    assert second.scene_ids == [2, 3, 4]  # continues where it stopped, no scene twice
    got, want = load_metric_cache(out), load_metric_cache(reference)
    assert got.batch_size == torch.Size([5])
    for key in ("nc", "dac", "ep", "ttc", "comfort", "score", "progress"):
        assert torch.equal(got["candidates", key], want["candidates", key]), key


def test_cache_matches_the_scorer_and_refuses_foreign_partials(dataset, tmp_path):
    ds, anchors = dataset
    out = build_metric_cache(ds, anchors, version="v2", batch_size=3, out=tmp_path / "c")
    td = load_metric_cache(out)
    from idol_rl.data.dataset import load_scenes

    scenes = load_scenes(ds)[:2].clone()
    k_anchors = torch.load(anchors, weights_only=True)
    direct = PDMScorer("v2")(scenes, k_anchors[None].expand(2, -1, -1, -1))
    assert td["candidates", "nc"].shape == (5, 6)
    torch.testing.assert_close(td["candidates", "score"][:2], direct["epdms"])
    torch.testing.assert_close(td["candidates", "lk"][:2], direct["lk"])
    with pytest.raises(FileExistsError):
        build_metric_cache(ds, anchors, version="v2", out=out)
    # an interrupted cache of other anchors is not silently continued
    other = tmp_path / "other.pt"
    torch.save(k_anchors + 1.0, other)
    with pytest.raises(KeyboardInterrupt):
        build_metric_cache(ds, anchors, batch_size=2, out=tmp_path / "x", scorer=CountingScorer("v2", fail_at=2))
    with pytest.raises(MetricCacheError, match="other inputs"):
        build_metric_cache(ds, other, batch_size=2, out=tmp_path / "x")


def test_cli_cache(dataset, capsys):
    ds, anchors = dataset
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", "version=v1", "batch_size=5", "progress=false"]) == 0
    text = capsys.readouterr().out
    assert "5 scenes x 6 anchors" in text and "| pdms |" in text
    assert load_metric_cache(default_cache_dir(ds, anchors, "v1"))["candidates", "comfort"].shape == (5, 6)
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", "no_such_key=1"]) == 2


def test_cache_of_other_scorer_rules_is_refused_until_rebuilt(dataset, tmp_path):
    """Labels scored under older rules (before SCORER_RULES was bumped, or before it was
    recorded) are not read as today's: the load names both revisions; a rebuild replaces them."""
    import json

    from idol_rl.sim.cache import META, cache_rules
    from idol_rl.sim.scorer import SCORER_RULES

    ds, anchors = dataset
    out = build_metric_cache(ds, anchors, version="v1", batch_size=5, out=tmp_path / "c")
    want = load_metric_cache(out)["candidates", "score"].clone()
    assert cache_rules(out) == SCORER_RULES
    meta = json.loads((out / META).read_text())
    meta.pop("rules")  # a cache written before the rules were recorded
    (out / META).write_text(json.dumps(meta))
    assert cache_rules(out) == 1
    with pytest.raises(MetricCacheError, match=f"scorer rules 1, this idol-rl scores under rules {SCORER_RULES}"):
        load_metric_cache(out)
    build_metric_cache(ds, anchors, version="v1", batch_size=5, out=out, overwrite=True)
    assert torch.equal(load_metric_cache(out)["candidates", "score"], want)


def test_cache_records_the_traffic_and_refuses_the_other(tmp_path):
    from idol_rl.data.dataset import save_scenes
    from idol_rl.sim.cache import (
        META,
        MetricCacheError,
        build_metric_cache,
        cache_traffic,
        default_cache_dir,
        load_metric_cache,
    )

    scenes = traffic_scenes()
    save_scenes(scenes, tmp_path / "ds", {"world": "test", "split": "train"})
    torch.save(traffic_candidates()[0], tmp_path / "anchors.pt")
    ds, anchors = tmp_path / "ds", tmp_path / "anchors.pt"
    log = build_metric_cache(ds, anchors, version="v2", batch_size=2)
    reactive = build_metric_cache(ds, anchors, version="v2", traffic="reactive", batch_size=2)
    assert log == default_cache_dir(ds, anchors, "v2") and reactive == default_cache_dir(ds, anchors, "v2", "reactive") != log
    assert cache_traffic(log) == "log" and cache_traffic(reactive) == "reactive"
    assert json.loads((reactive / META).read_text())["traffic_config"]["headway_time"] == 1.5
    direct = PDMScorer("v2", traffic="reactive")(scenes, traffic_candidates())
    torch.testing.assert_close(load_metric_cache(reactive, traffic="reactive")["candidates", "score"], direct["epdms"])
    with pytest.raises(MetricCacheError, match="scored against reactive traffic, this run scores against log traffic"):
        load_metric_cache(reactive, traffic="log")
    with pytest.raises(MetricCacheError, match="scored against log traffic, this run scores against reactive traffic"):
        load_metric_cache(log, traffic="reactive")
    # A cache written before the traffic was recorded replayed the log.
    meta = json.loads((log / META).read_text())
    meta.pop("traffic")
    (log / META).write_text(json.dumps(meta))
    assert cache_traffic(log) == "log"
    load_metric_cache(log, traffic="log")
    with pytest.raises(ValueError, match="reactive traffic is a NAVSIM v2 feature"):
        build_metric_cache(ds, anchors, version="v1", traffic="reactive")


def test_cli_cache_traffic(tmp_path, capsys):
    from idol_rl.cli import main
    from idol_rl.data.dataset import save_scenes
    from idol_rl.sim.cache import cache_traffic, default_cache_dir

    save_scenes(traffic_scenes(), tmp_path / "ds", {"world": "test", "split": "train"})
    torch.save(traffic_candidates()[0], tmp_path / "anchors.pt")
    args = ["cache", f"dataset={tmp_path / 'ds'}", f"anchors={tmp_path / 'anchors.pt'}", "version=v2", "progress=false"]
    assert main(args + ["traffic=reactive"]) == 0
    assert "reactive traffic" in capsys.readouterr().out
    assert cache_traffic(default_cache_dir(tmp_path / "ds", tmp_path / "anchors.pt", "v2", "reactive")) == "reactive"
    assert main(args + ["traffic=idm"]) == 1
    assert "key 'traffic' must be one of ['log', 'reactive'], got 'idm'" in capsys.readouterr().err
