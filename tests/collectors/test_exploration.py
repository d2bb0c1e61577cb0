"""Exploring PlannerCandidatePolicy: G scored samples per candidate, seeded per batch (so a
MultiCandidateCollector's workers draw what one process draws), top-M."""

from __future__ import annotations

import copy
from functools import partial

import pytest
import torch

from idol_rl.collectors import CandidateCollector, PlannerCandidatePolicy
from idol_rl.data import load_scenes
from idol_rl.modules.exploration import TrajectoryGaussian
from idol_rl.sim import PDMScorer
from tests.collectors.test_multi import assert_same

NOISE = TrajectoryGaussian([0.5, 0.5, 0.05], degree=2)


def exploring_collector(path, planner, *, samples=3, top_m=None, seed=0, **kwargs) -> CandidateCollector:
    from idol_rl.sensors import load_features

    policy = PlannerCandidatePolicy(copy.deepcopy(planner), samples=samples, exploration=NOISE if samples else None,
                                    top_m=top_m, seed=seed)
    return CandidateCollector(load_scenes(path), policy, PDMScorer("v1"), features=load_features(path), keep_predictions=True,
                              seed=seed, **kwargs)


def test_samples_are_scored_with_the_candidates(small_feature_dataset, small_planner_and_features):
    planner, _ = small_planner_and_features
    make = partial(exploring_collector, small_feature_dataset, planner, batch_size=2, total_scenes=2, shuffle=False)
    out = next(iter(make()))
    k, g = 16, 3
    assert out["samples", "trajectory"].shape == (2, k, g, 8, 3)
    assert out["samples", "candidate"].tolist() == [list(range(k))] * 2
    for m in ("nc", "dac", "ep", "ttc", "comfort", "score"):
        assert out["samples", m].shape == (2, k, g)
    # the candidates' labels are the ones a collector without exploration writes
    plain = next(iter(make(samples=0)))
    for m in ("nc", "dac", "ep", "ttc", "comfort", "score", "trajectory"):
        torch.testing.assert_close(out["candidates", m], plain["candidates", m], rtol=0, atol=0)
    assert "samples" not in plain.keys()
    # each sample's labels are the scorer's on that trajectory, and its log-density is the behaviour policy's
    scenes = load_scenes(small_feature_dataset)[out["scene_index"]].to_tensordict()
    ref = PDMScorer("v1")(scenes, out["samples", "trajectory"].flatten(1, 2))
    torch.testing.assert_close(out["samples", "score"], ref["pdms"].reshape(2, k, g), rtol=0, atol=1e-6)
    mean = out["plan", "trajectory"][:, :, None]
    torch.testing.assert_close(out["samples", "log_prob"], NOISE.log_prob(out["samples", "trajectory"], mean))
    assert (out["samples", "trajectory"] - mean).abs().amax() > 0.1  # explored


def test_exploration_is_seeded(small_feature_dataset, small_planner_and_features):
    planner, _ = small_planner_and_features
    make = partial(exploring_collector, small_feature_dataset, planner, samples=2, batch_size=2, total_scenes=4)
    a, b, other = (list(make(seed=s)) for s in (0, 0, 1))
    for x, y in zip(a, b, strict=True):
        assert_same(x, y)
    assert not torch.equal(a[0]["samples", "trajectory"], other[0]["samples", "trajectory"])
    # batch n's noise depends on (seed, n) only: the second batch alone, collected by a fresh collector
    fresh = make(seed=0)
    assert_same(fresh.collect(a[1]["scene_index"], draw=1), a[1])


def test_top_m_explores_the_best_scored_candidates(small_feature_dataset, small_planner_and_features):
    planner, _ = small_planner_and_features
    out = next(iter(exploring_collector(small_feature_dataset, planner, samples=2, top_m=3, batch_size=2, total_scenes=2)))
    assert out["samples", "trajectory"].shape == (2, 3, 2, 8, 3)
    torch.testing.assert_close(out["samples", "candidate"], out["plan", "score"].topk(3, dim=-1).indices)


def test_bad_exploration_options(small_planner_and_features):
    planner, _ = small_planner_and_features
    with pytest.raises(ValueError, match="exploration"):
        PlannerCandidatePolicy(planner, samples=2)
    with pytest.raises(ValueError, match="top_m"):
        PlannerCandidatePolicy(planner, samples=2, exploration=NOISE, top_m=0)
    with pytest.raises(ValueError, match="sigma"):
        TrajectoryGaussian([0.5, 0.0, 0.1])
