"""MultiCandidateCollector: 2 workers give the single-process collector's batches (bit for bit),
resume with the batches in flight, and receive weights through update_policy_weights_."""

from __future__ import annotations

import copy
import gc
from functools import partial

import pytest
import torch

from idol_rl.collectors import (
    AnchorVocabularyPolicy,
    CandidateCollector,
    MultiCandidateCollector,
    PlannerCandidatePolicy,
)
from idol_rl.data import load_scenes
from idol_rl.sim import PDMScorer


def anchor_collector(path, anchors, **kwargs) -> CandidateCollector:
    return CandidateCollector(load_scenes(path), AnchorVocabularyPolicy(anchors), PDMScorer("v1"), **kwargs)


def planner_collector(path, planner, noise_std, **kwargs) -> CandidateCollector:
    from idol_rl.sensors import load_features

    policy = PlannerCandidatePolicy(copy.deepcopy(planner), noise_std=noise_std)
    return CandidateCollector(load_scenes(path), policy, PDMScorer("v1"), features=load_features(path), keep_predictions=True, **kwargs)


def assert_same(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key


@pytest.fixture(scope="module")
def pdm_closed(small_dataset):
    """PDM-Closed of the 24 scenes, computed once (the collectors reuse it, as fine-tuning does)."""
    return PDMScorer("v1").pdm_closed(load_scenes(small_dataset[0]).to_tensordict())  # [24, 8, 3]


def test_two_workers_equal_single_process_and_resume(small_dataset, pdm_closed):
    scenes = load_scenes(small_dataset[0])
    gen = torch.Generator().manual_seed(0)
    anchors = scenes["expert", "trajectory"][:5].clone() + 0.3 * torch.randn(5, 8, 3, generator=gen)  # [K=5, 8, 3]
    make = partial(anchor_collector, small_dataset[0], anchors, batch_size=2, total_scenes=9, shuffle=True, seed=5,
                   pdm_closed=pdm_closed)
    single = make()
    expected = list(single)
    single.shutdown()
    assert [b.batch_size[0] for b in expected] == [2, 2, 2, 2, 1]  # cut at 9 scenes
    multi = MultiCandidateCollector(make, num_workers=2)
    try:
        it = iter(multi)
        got = [next(it) for _ in range(2)]
        state = multi.state_dict()  # the 2 batches in flight are kept in the state
        assert len(state["pending"]) == 2
        got += list(it)
    finally:
        multi.shutdown()
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert_same(a, b)
    # a resumed collector yields the pending batches first, then continues the order
    resumed = MultiCandidateCollector(make, num_workers=1)
    try:
        resumed.load_state_dict(state)
        rest = list(resumed)
    finally:
        resumed.shutdown()
    assert len(rest) == 3
    for a, b in zip(rest, expected[2:], strict=True):
        assert_same(a, b)
    del multi, resumed
    gc.collect()


def test_planner_workers_get_weight_updates(small_feature_dataset, small_planner_and_features, pdm_closed):
    planner, _ = small_planner_and_features
    make = partial(planner_collector, small_feature_dataset, planner, 0.05, batch_size=2, total_scenes=8, shuffle=True, seed=1,
                   pdm_closed=pdm_closed)
    trained = copy.deepcopy(planner)
    with torch.no_grad():
        for p in trained.parameters():
            p.add_(0.01)
    old = make()
    expected_old = list(old)  # perturbed candidates (seeded per batch) of the initial weights
    multi = MultiCandidateCollector(make, num_workers=2)
    try:
        it = iter(multi)
        got = [next(it)]  # batch 0; batches 1 and 2 are in flight with the initial weights
        multi.update_policy_weights_(trained)  # reaches the workers before batch 3
        got += list(it)
    finally:
        multi.shutdown()
    for i in range(3):
        assert_same(got[i], expected_old[i])
    new = make()
    new.update_policy_weights_(trained)
    assert_same(got[3], new.collect(got[3]["scene_index"], draw=3))
    assert not torch.equal(got[3]["candidates", "trajectory"], expected_old[3]["candidates", "trajectory"])
    for a, b in zip(multi.reference.policy.planner.parameters(), trained.parameters(), strict=True):
        assert torch.equal(a, b)
    old.shutdown()
    new.shutdown()
    del multi, old, new
    gc.collect()
