"""CandidateCollector: output keys / shapes, scores equal the scorer's, weight updates, replay buffers."""

from __future__ import annotations

import gc

import pytest
import torch

from idol_rl.collectors import (
    AnchorVocabularyPolicy,
    CandidateCollector,
    PlannerCandidatePolicy,
    make_replay_buffer,
    nearest_candidate,
)
from idol_rl.data import load_scenes
from idol_rl.sim import PDMScorer


@pytest.fixture(scope="module")
def scenes(small_dataset):
    return load_scenes(small_dataset[0])


@pytest.fixture(scope="module")
def anchors(scenes):
    gen = torch.Generator().manual_seed(0)
    return scenes["expert", "trajectory"][:6].clone() + 0.3 * torch.randn(6, 8, 3, generator=gen)  # [K=6, 8, 3]


def test_anchor_collector_keys_shapes_and_scores(scenes, anchors):
    scorer = PDMScorer("v1")
    col = CandidateCollector(scenes, AnchorVocabularyPolicy(anchors), scorer, batch_size=4, total_scenes=6, shuffle=False)
    batches = list(col)
    col.shutdown()
    assert [b.batch_size[0] for b in batches] == [4, 2]
    out = torch.cat(batches)
    assert out["scene_index"].dtype == torch.int64 and out["scene_index"].tolist() == list(range(6))
    assert out["candidates", "trajectory"].shape == (6, 6, 8, 3)
    assert out["expert", "trajectory"].shape == (6, 8, 3)
    ref = scorer(scenes[:6].to_tensordict(), anchors[None].expand(6, 6, 8, 3))
    for m in scorer.metric_keys:
        assert out["candidates", m].shape == (6, 6)
        torch.testing.assert_close(out["candidates", m], ref[m], rtol=0, atol=0)
    torch.testing.assert_close(out["candidates", "score"], ref["pdms"], rtol=0, atol=0)
    assert out["candidates", "label_valid"].all()
    torch.testing.assert_close(out["plan", "future_index"], nearest_candidate(out["expert", "trajectory"], anchors))


def test_precomputed_pdm_closed_gives_the_same_labels(scenes, anchors):
    scorer = PDMScorer("v1")
    pdm = scorer.pdm_closed_states(scenes[:4].to_tensordict())  # [4, 41, 3]
    full = torch.cat([pdm, torch.zeros(scenes.shape[0] - 4, 41, 3)])
    make = lambda p: CandidateCollector(scenes, AnchorVocabularyPolicy(anchors), scorer, batch_size=4, total_scenes=4,  # noqa: E731
                                        shuffle=False, pdm_closed=p)
    a, b = next(iter(make(full))), next(iter(make(None)))
    for m in (*scorer.metric_keys, "score"):
        torch.testing.assert_close(a["candidates", m], b["candidates", m], rtol=0, atol=0)
    with pytest.raises(ValueError, match="pdm_closed"):
        make(pdm)


def test_extra_labels_keep_scorer_outputs_and_unknown_ones_are_refused(scenes, anchors):
    """extra_labels (the metric cache keeps "progress"): the scorer's own output under candidates,
    nothing else changed; a name the scorer does not output, or one taken, is refused by name."""
    scorer = PDMScorer("v1")
    make = lambda **kw: CandidateCollector(scenes, AnchorVocabularyPolicy(anchors), scorer, batch_size=3, total_scenes=3,  # noqa: E731
                                           shuffle=False, **kw)
    plain, extra = next(iter(make())), next(iter(make(extra_labels=("progress",))))
    ref = scorer(scenes[:3].to_tensordict(), anchors[None].expand(3, 6, 8, 3))
    assert torch.equal(extra["candidates", "progress"], ref["progress"]) and extra["candidates", "progress"].shape == (3, 6)
    assert "progress" not in plain["candidates"].keys()
    assert set(extra.keys(True, True)) - set(plain.keys(True, True)) == {("candidates", "progress")}
    for key in plain.keys(True, True):
        assert torch.equal(plain[key], extra[key]), key
    with pytest.raises(KeyError, match=r"extra_labels: the scorer's output has no \['speed'\]"):
        next(iter(make(extra_labels=("speed",))))
    with pytest.raises(ValueError, match=r"extra_labels: \['score'\] are written under candidates already"):
        make(extra_labels=("score",))


def test_shuffled_order_is_seeded_and_resumable(scenes, anchors):
    def run(state=None, n=3):
        col = CandidateCollector(scenes, AnchorVocabularyPolicy(anchors[:2]), PDMScorer("v1"), batch_size=2, total_scenes=-1, seed=5)
        if state is not None:
            col.load_state_dict(state)
        it = iter(col)
        idx = [next(it)["scene_index"].tolist() for _ in range(n)]
        return idx, col.state_dict()

    full, _ = run(n=4)
    first, state = run(n=2)
    rest, _ = run(state, n=2)
    assert first + rest == full
    assert sorted(sum(full[:12], [])) == sorted(set(sum(full[:12], [])))  # no repeats within an epoch


def test_planner_policy_and_weight_update(scenes, small_planner_and_features):
    planner, features = small_planner_and_features
    policy = PlannerCandidatePolicy(planner, noise_std=0.0)
    col = CandidateCollector(scenes, policy, PDMScorer("v1"), features=features, batch_size=2, total_scenes=2, keep_predictions=True)
    out = next(iter(col))
    torch.testing.assert_close(out["candidates", "trajectory"], out["plan", "trajectory"])
    assert ("plan", "metric_logit", "nc") in out.keys(True)
    import copy

    trained = copy.deepcopy(planner)
    with torch.no_grad():
        for p in trained.parameters():
            p.add_(0.01)
    col.update_policy_weights_(trained)
    for a, b in zip(planner.parameters(), trained.parameters(), strict=True):
        assert torch.equal(a, b)
    col.shutdown()


@pytest.mark.parametrize("storage,sampler", [("memmap", "uniform"), ("tensor", "prioritized")])
def test_buffer_write_sample_persist_reload(tmp_path, scenes, anchors, storage, sampler):
    cfg = {"storage": storage, "capacity": 16, "sampler": sampler, "alpha": 0.7, "beta": 0.5, "batch_size": 4, "dir": None}
    # shuffled: the buffer's storage positions are not the scene rows (it overwrites "index" with them)
    col = CandidateCollector(scenes, AnchorVocabularyPolicy(anchors), PDMScorer("v1"), batch_size=4, total_scenes=8, shuffle=True, seed=3)
    rb = make_replay_buffer(cfg, run_dir=tmp_path)
    for batch in col:
        rb.extend(batch)
    col.shutdown()
    assert len(rb) == 8
    torch.manual_seed(0)
    sample = rb.sample()
    assert sample.batch_size[0] == 4 and sample["scene_index"].dtype == torch.int64
    assert sorted(rb[:8]["scene_index"].tolist()) != list(range(8))
    # every sampled row holds the labels of its own scene
    ref = CandidateCollector(scenes, AnchorVocabularyPolicy(anchors), PDMScorer("v1")).collect(sample["scene_index"])
    torch.testing.assert_close(sample["candidates", "score"], ref["candidates", "score"])
    torch.testing.assert_close(sample["expert", "trajectory"], scenes["expert", "trajectory"][sample["scene_index"]])
    if sampler == "prioritized":
        sample.set("td_error", torch.full((4,), 5.0))
        rb.update_tensordict_priority(sample)
    rb.dumps(tmp_path / "saved")
    rb2 = make_replay_buffer(cfg, run_dir=tmp_path / "other")
    rb2.loads(tmp_path / "saved")
    assert len(rb2) == 8
    torch.testing.assert_close(rb2[:8]["candidates", "score"], rb[:8]["candidates", "score"])
    assert rb2[:8]["scene_index"].tolist() == rb[:8]["scene_index"].tolist()
    if sampler == "prioritized":
        # the updated priorities are persisted (the C++ sum tree draws with its own generator)
        prio = [[buf._sampler._sum_tree[i] for i in range(8)] for buf in (rb, rb2)]
        assert prio[0] == prio[1] and max(prio[0]) > min(prio[0])
    else:
        torch.manual_seed(1)
        a = rb.sample()["scene_index"]
        torch.manual_seed(1)
        assert torch.equal(a, rb2.sample()["scene_index"])
    del rb, rb2
    gc.collect()


def test_bad_input(scenes, anchors):
    with pytest.raises(ValueError, match="anchors"):
        AnchorVocabularyPolicy(anchors[..., :2])
    with pytest.raises(ValueError, match="batch_size"):
        CandidateCollector(scenes, AnchorVocabularyPolicy(anchors), PDMScorer("v1"), batch_size=0)
    with pytest.raises(ValueError, match="buffer"):
        make_replay_buffer({"storage": "memmap"})
