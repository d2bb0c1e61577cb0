"""PDMScorer contract: shapes, batching invariance, properties, bad input, EC, human filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idol_rl.data.validate import SceneValidationError
from idol_rl.sim import PDMClosedPlanner, PDMScorer, aggregate, two_stage_score, two_stage_weights
from tests.sim.builders import constant_plan, random_plans, random_scene, stack_scenes, straight_road

SETTINGS = settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


def _batch(seed: int, b: int = 3, k: int = 6):
    rng = np.random.default_rng(seed)
    builders = [random_scene(rng, i) for i in range(b)]
    scenes = stack_scenes(builders)
    plans = torch.stack([random_plans(rng, k, float(s)) for s in scenes["world", "ego", "velocity"][:, 15, 0]])
    return scenes, plans


@pytest.mark.parametrize("version", ["v1", "v2"])
@SETTINGS
@given(seed=st.integers(0, 10_000))
def test_metrics_in_unit_interval_and_aggregate_recomputes(version, seed):
    scenes, plans = _batch(seed)
    scorer = PDMScorer(version)
    out = scorer(scenes, plans)
    assert out.batch_size == torch.Size([3, 6])
    for key in scorer.metric_keys + (scorer.aggregate_key,):
        v = out[key]
        assert torch.isfinite(v).all() and (v >= 0).all() and (v <= 1).all(), key
    for key in scorer.metric_keys:
        if key != "ep":
            assert set(out[key].unique().tolist()) <= {0.0, 0.5, 1.0}, key
    metrics = {k: out[k].double() for k in scorer.metric_keys}
    recomputed = aggregate(metrics, version, with_ec=False)
    torch.testing.assert_close(out[scorer.aggregate_key].double(), recomputed, atol=1e-6, rtol=0)
    m = metrics
    if version == "v1":
        manual = m["nc"] * m["dac"] * (5 * m["ep"] + 5 * m["ttc"] + 2 * m["comfort"]) / 12
    else:  # no previous plan: EC's weight drops out
        manual = m["nc"] * m["dac"] * m["ddc"] * m["tlc"] * (5 * m["ep"] + 5 * m["ttc"] + 2 * m["lk"] + 2 * m["hc"]) / 14
    torch.testing.assert_close(out[scorer.aggregate_key].double(), manual, atol=1e-6, rtol=0)


@pytest.mark.parametrize("version", ["v1", "v2"])
@SETTINGS
@given(seed=st.integers(0, 10_000))
def test_batching_does_not_change_results(version, seed):
    scenes, plans = _batch(seed, b=2, k=3)
    scorer = PDMScorer(version)
    pdm = scorer.pdm_closed_states(scenes)
    prev = plans.flip(1)
    kw = {"previous_trajectory": prev} if version == "v2" else {}
    full = scorer(scenes, plans, pdm_closed=pdm, **kw)
    for b in range(2):
        for k in range(3):
            kw1 = {"previous_trajectory": prev[b : b + 1, k : k + 1]} if version == "v2" else {}
            one = scorer(scenes[b : b + 1], plans[b : b + 1, k : k + 1], pdm_closed=pdm[b : b + 1], **kw1)
            for key in scorer.metric_keys + (scorer.aggregate_key,):
                assert torch.allclose(one[key][0, 0], full[key][b, k], atol=1e-6), (key, b, k)


def test_expert_scores_higher_than_random_on_average():
    rng = np.random.default_rng(7)
    scenes = stack_scenes([random_scene(rng, i) for i in range(8)])
    scorer = PDMScorer("v2")
    pdm = scorer.pdm_closed_states(scenes)
    expert = scorer(scenes, scenes["expert", "trajectory"][:, None], pdm_closed=pdm)["epdms"]
    random = scorer(scenes, torch.stack([random_plans(rng, 16, 8.0) for _ in range(8)]), pdm_closed=pdm)["epdms"]
    assert expert.mean() > random.mean() + 0.1


def test_outputs_states_and_pdm_closed():
    scenes = stack_scenes([straight_road(10.0), straight_road(5.0)])
    scorer = PDMScorer("v1")
    plans = torch.stack([constant_plan(10.0), constant_plan(5.0)])[None].expand(2, -1, -1, -1)
    out = scorer(scenes, plans, return_states=True)
    assert out["states"].shape == (2, 2, 41, 11)
    assert out["pdm_closed_trajectory"].shape == (2, 2, 8, 3)
    assert out["pdm_closed_reference"].shape == (2, 2, 41, 3)
    planner = PDMClosedPlanner(scorer=scorer)
    torch.testing.assert_close(planner(scenes), out["pdm_closed_trajectory"][:, 0])
    states = scorer.pdm_closed_states(scenes)
    torch.testing.assert_close(states, out["pdm_closed_reference"][:, 0])
    again = scorer(scenes, plans, pdm_closed=states)
    for key in scorer.metric_keys + ("pdms",):
        assert torch.equal(again[key], out[key])  # deterministic, and the given PDM-Closed is used
    # its 8 poses are still accepted (interpolated like a candidate: rules 2's normaliser)
    plan = scorer(scenes, plans, pdm_closed=planner(scenes))
    torch.testing.assert_close(plan["pdm_closed_trajectory"], out["pdm_closed_trajectory"])
    # the first simulated state is the logged one at t = 0
    torch.testing.assert_close(out["states"][:, :, 0, 3], scenes["world", "ego", "velocity"][:, None, 15, 0].expand(2, 2))


def test_extended_comfort_between_consecutive_plans():
    scenes = stack_scenes([straight_road(10.0)])
    scorer = PDMScorer("v2")
    plan = constant_plan(10.0)
    same = plan - torch.tensor([5.0, 0.0, 0.0])  # the same motion planned 0.5 s earlier (t = 0 .. 3.5 s)
    jerky = constant_plan(10.0, -6.0) - torch.tensor([5.0, 0.0, 0.0])
    out = scorer(scenes, plan[None, None].expand(1, 2, 8, 3), previous_trajectory=torch.stack([same, jerky])[None])
    assert out["ec"][0].tolist() == [1.0, 0.0]
    none = scorer(scenes, plan[None, None])
    assert none["ec"].item() == 1.0
    m = {k: none[k].double() for k in scorer.metric_keys}
    expected = m["nc"] * m["dac"] * m["ddc"] * m["tlc"] * (5 * m["ep"] + 5 * m["ttc"] + 2 * m["lk"] + 2 * m["hc"]) / 14
    torch.testing.assert_close(none["epdms"].double(), expected, atol=1e-6, rtol=0)
    m1 = {k: out[k][:, 1:].double() for k in scorer.metric_keys}
    torch.testing.assert_close(out["epdms"][:, 1:].double(), aggregate(m1, "v2"), atol=1e-6, rtol=0)


def test_human_filter_lifts_metrics_the_human_fails():
    bd = straight_road(10.0, lanes=1)
    bd.expert = constant_plan(10.0, heading=0.05).numpy()  # the logged human leaves the road
    scenes = stack_scenes([bd])
    plans = torch.stack([constant_plan(10.0, heading=0.05), constant_plan(10.0)])[None]
    plain = PDMScorer("v2", human_filter=False)(scenes, plans)
    lifted = PDMScorer("v2")(scenes, plans)  # on by default for v2, as NAVSIM's scorer config
    assert plain["dac"][0].tolist() == [0.0, 1.0]
    assert lifted["dac"][0].tolist() == [1.0, 1.0]
    assert lifted["epdms"][0, 0] > plain["epdms"][0, 0]
    # NAVSIM filters original scenes only: a synthetic (stage-2) scene keeps its metrics.
    stage2 = PDMScorer("v2")(scenes, plans, synthetic=torch.tensor([True]))
    assert stage2["dac"][0].tolist() == [0.0, 1.0]
    torch.testing.assert_close(stage2["epdms"], plain["epdms"])
    with pytest.raises(ValueError, match="synthetic"):
        PDMScorer("v2")(scenes, plans, synthetic=torch.tensor([1, 0]))


def test_two_stage_weights_and_score():
    d = torch.tensor([[0.0, 0.3, 5.0], [9.0, 9.0, 9.0]])
    w = two_stage_weights(d)
    torch.testing.assert_close(w.sum(-1), torch.ones(2))
    assert w[0, 0] > w[0, 1] > w[0, 2]
    torch.testing.assert_close(w[1], torch.full((3,), 1 / 3))  # all far: uniform
    s1, s2 = torch.tensor([0.5, 1.0]), torch.tensor([[1.0, 0.0, 0.0], [0.6, 0.6, 0.6]])
    torch.testing.assert_close(two_stage_score(s1, s2, d), s1 * (w * s2).sum(-1))
    prev = two_stage_score(s1, s2, d, previous=(torch.zeros(2), s2, d))
    torch.testing.assert_close(prev, s1 * (w * s2).sum(-1) / 2)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small():
    return stack_scenes([straight_road(10.0)])


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_poses_are_rejected(small, bad):
    plans = constant_plan(10.0)[None, None].clone()
    plans[0, 0, 3, 1] = bad
    with pytest.raises(ValueError, match=r"'trajectories': 1 non-finite"):
        PDMScorer("v1")(small, plans)


@pytest.mark.parametrize("shape", [(1, 8, 3), (1, 2, 7, 3), (1, 2, 8, 2), (2, 1, 8, 3)])
def test_wrong_shapes_are_rejected(small, shape):
    with pytest.raises(ValueError, match=r"'trajectories': expected shape \[B, K, 8, 3\]"):
        PDMScorer("v1")(small, torch.zeros(shape))


def test_bad_previous_and_pdm_closed_are_rejected(small):
    plans = constant_plan(10.0)[None, None]
    with pytest.raises(ValueError, match="previous_trajectory"):
        PDMScorer("v2")(small, plans, previous_trajectory=torch.zeros(1, 3, 8, 3))
    with pytest.raises(ValueError, match="v2 metric"):
        PDMScorer("v1")(small, plans, previous_trajectory=plans)
    with pytest.raises(ValueError, match="'pdm_closed'"):
        PDMScorer("v1")(small, plans, pdm_closed=torch.zeros(1, 8, 2))
    with pytest.raises(ValueError, match=r"'pdm_closed': expected shape \[B, 41, 3\] \(0.1 s states\) or \[B, 8, 3\]"):
        PDMScorer("v1")(small, plans, pdm_closed=torch.zeros(1, 40, 3))


def test_zero_candidates_give_an_empty_result(small):
    out = PDMScorer("v2")(small, torch.zeros(1, 0, 8, 3))
    assert out.batch_size == torch.Size([1, 0])
    assert out["epdms"].shape == (1, 0)


def test_scene_without_objects_lights_or_areas(small):
    assert small["world", "objects", "pose"].shape[1] == 0
    assert small["world", "lights", "polygon"].shape[1] == 0
    out = PDMScorer("v2")(small, constant_plan(10.0)[None, None])
    assert out["nc"].item() == 1.0 and out["ttc"].item() == 1.0 and out["tlc"].item() == 1.0


def test_bad_scenes_and_options_are_rejected(small):
    broken = small.clone()
    del broken["world", "route", "centerline"]
    with pytest.raises(SceneValidationError, match="world.route.centerline"):
        PDMScorer("v1")(broken, constant_plan(10.0)[None, None])
    with pytest.raises(ValueError, match="version"):
        PDMScorer("v3")
    with pytest.raises(ValueError, match="human filter"):
        PDMScorer("v1", human_filter=True)
    with pytest.raises(ValueError, match=r"batch size \[B\]"):
        PDMScorer("v1")(small[0], constant_plan(10.0)[None, None])


@pytest.mark.cuda  # selected by `pytest -m cuda` with the other GPU tests (tests/cuda.py)
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (torch sees none)")
def test_gpu_equals_cpu():
    scenes, plans = _batch(3, b=3, k=8)
    scorer = PDMScorer("v2")
    pdm = scorer.pdm_closed_states(scenes)
    cpu = scorer(scenes, plans, pdm_closed=pdm)
    gpu = scorer(scenes.cuda(), plans.cuda(), pdm_closed=pdm.cuda())
    for key in scorer.metric_keys + ("epdms",):
        torch.testing.assert_close(gpu[key].cpu(), cpu[key], atol=1e-5, rtol=0)
