"""RayCandidateCollector (issue 16): Ray actors give the multi-process collector's batches, bit for
bit, weight updates included (one ray.put per update); a worker killed mid-batch is restarted and
its batch redone exactly, or, without restarts, is an error naming it; a missing Ray is named."""

from __future__ import annotations

import gc
from functools import partial

import pytest
import torch

from idol_rl.collectors import MultiCandidateCollector, RayCandidateCollector
from idol_rl.data import load_scenes
from idol_rl.data.distributed import ShardError
from idol_rl.sim import PDMScorer
from tests.collectors.test_metric_cache_backends import KillOnceScorer
from tests.collectors.test_multi import anchor_collector, assert_same, planner_collector

pytestmark = pytest.mark.timeout(300)


def collect_all(collector, *, update_after: int | None = None, weights=None) -> list:
    """Every batch of ``collector``, pushing ``weights`` after batch ``update_after``; shut down after."""
    try:
        got = []
        for i, batch in enumerate(collector):
            got.append(batch)
            if i == update_after:
                collector.update_policy_weights_(weights)
        return got
    finally:
        collector.shutdown()


@pytest.fixture(scope="module")
def pdm_closed(small_dataset):
    return PDMScorer("v1").pdm_closed(load_scenes(small_dataset[0]).to_tensordict())  # [24, 8, 3]


def test_ray_workers_equal_the_multi_process_collector_with_a_weight_update(local_ray, small_feature_dataset,
                                                                           small_planner_and_features, pdm_closed, monkeypatch):
    planner, _ = small_planner_and_features
    make = partial(planner_collector, small_feature_dataset, planner, 0.05, batch_size=2, total_scenes=10, shuffle=True, seed=1,
                   pdm_closed=pdm_closed)
    trained = {k: v + 0.01 if v.is_floating_point() else v for k, v in planner.state_dict().items()}
    multi = ray_collector = None
    try:
        multi = MultiCandidateCollector(make, num_workers=2)
        expected = collect_all(multi, update_after=0, weights=trained)
        # restarts allowed: an actor that Ray's memory monitor kills on a crowded machine redoes its batches exactly
        ray_collector = RayCandidateCollector(make, num_workers=2, max_retries=2)
        puts = []
        real_put = local_ray.put
        monkeypatch.setattr(local_ray, "put", lambda value, **kw: puts.append(type(value).__name__) or real_put(value, **kw))
        got = collect_all(ray_collector, update_after=0, weights=trained)
    finally:
        for c in (multi, ray_collector):
            if c is not None:
                c.shutdown()
        del multi, ray_collector
        gc.collect()
    # the collector function once, the initial weights once, the update once: not once per actor
    assert len(puts) == 3 and puts[0] == "CloudpickleWrapper", puts
    assert len(got) == len(expected) == 5
    for a, b in zip(got, expected, strict=True):
        assert_same(a, b)
    # batches 1 and 2 were in flight with the initial weights; 3 and 4 are the update's
    old = make()
    assert_same(got[1], old.collect(got[1]["scene_index"], draw=1))
    assert not torch.equal(got[3]["candidates", "trajectory"], old.collect(got[3]["scene_index"], draw=3)["candidates", "trajectory"])


@pytest.mark.parametrize("max_retries", [1, 0])
def test_a_worker_killed_mid_batch_is_restarted_or_named(local_ray, small_dataset, pdm_closed, tmp_path, max_retries):
    scenes = load_scenes(small_dataset[0])
    anchors = scenes["expert", "trajectory"][:4].clone() + 0.3  # [K=4, 8, 3]
    options = dict(batch_size=2, total_scenes=8, shuffle=True, seed=5, pdm_closed=pdm_closed)
    single = anchor_collector(small_dataset[0], anchors, **options)
    expected = list(single)
    victim = int(expected[2]["scene_index"][0])  # batch 2: the second one of worker 0
    assert int(scenes["meta", "scene_id"][victim]) == victim
    marker = tmp_path / "killed"
    from idol_rl.collectors import AnchorVocabularyPolicy, CandidateCollector

    def make():
        return CandidateCollector(load_scenes(small_dataset[0]), AnchorVocabularyPolicy(anchors),
                                  KillOnceScorer("v1", victim=victim, marker=str(marker)), **options)

    collector = RayCandidateCollector(make, num_workers=2, max_retries=max_retries)
    try:
        if max_retries == 0:
            with pytest.raises(RuntimeError, match=r"RayCandidateCollector: worker 0 died and was not restarted \(max_retries=0\)"):
                collect_all(collector)
        else:
            got = collect_all(collector)
            assert len(got) == len(expected)
            for a, b in zip(got, expected, strict=True):
                assert_same(a, b)
    finally:
        collector.shutdown()
        del collector
        gc.collect()
    assert marker.exists()


def test_missing_ray_is_named(small_dataset, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    anchors = load_scenes(small_dataset[0])["expert", "trajectory"][:2].clone()
    with pytest.raises(ShardError, match=r"backend=ray needs Ray: pip install 'idol-rl\[ray\]'"):
        RayCandidateCollector(partial(anchor_collector, small_dataset[0], anchors), num_workers=1)
