import math

import pytest
import torch

from idol_rl.data.keys import METRICS_V1, METRICS_V2
from idol_rl.objectives import SimRewardLoss
from tests.objectives.common import B, LossContract, make_batch

KEYS = {
    "metric_logit": ("plan", "metric_logit"),
    "metric_label": "candidates",
    "label_valid": ("candidates", "label_valid"),
    "candidate_trajectory": ("candidates", "trajectory"),
    "anchor": ("plan", "anchor"),
    "trajectory": ("plan", "trajectory"),
}


class TestSimRewardLoss(LossContract):
    loss_cls = SimRewardLoss
    loss_kwargs = {"candidates": "anchor"}
    default_keys = KEYS
    predicted = tuple(("plan", "metric_logit", m) for m in METRICS_V1)


class TestSimRewardLossV2Online(LossContract):
    """v2 metric set, Hydra-MDP weights, labels of the planner's own candidates."""

    loss_cls = SimRewardLoss
    loss_kwargs = {
        "candidates": "candidate",
        "metrics": "v2",
        "metric_weights": {"nc": 3, "dac": 3, "ttc": 4, "ep": 2, "ddc": 1, "lk": 2, "tlc": 3},
    }
    default_keys = KEYS
    predicted = tuple(("plan", "metric_logit", m) for m in METRICS_V2)

    def make_batch(self, seed: int = 0):
        batch = make_batch(seed)
        batch["candidates", "trajectory"] = batch["plan", "trajectory"].clone()
        return batch


def _binary_entropy(p: torch.Tensor) -> torch.Tensor:
    return -(torch.xlogy(p, p) + torch.xlogy(1 - p, 1 - p))


def _set_logits(batch, fn, metrics=METRICS_V1):
    for m in metrics:
        batch["plan", "metric_logit", m] = fn(batch["candidates", m])


def test_perfect_prediction_costs_the_label_entropy():
    batch = make_batch()
    batch["candidates", "label_valid"] = torch.ones(3, 6, dtype=torch.bool)
    _set_logits(batch, lambda y: torch.logit(y.clamp(1e-6, 1 - 1e-6)))
    out = SimRewardLoss(candidates="anchor")(batch)
    entropy = sum(_binary_entropy(batch["candidates", m]).mean() for m in METRICS_V1)
    assert out["loss_sim"].item() == pytest.approx(entropy.item(), abs=1e-4)
    assert out["sim_kl"].item() == pytest.approx(0.0, abs=1e-5)
    # NC = 0.5 stays a soft target: the perfect logit there is 0, not +-inf
    nudged = batch.clone()
    _set_logits(nudged, lambda y: torch.logit(y.clamp(1e-6, 1 - 1e-6)) + 0.3)
    assert SimRewardLoss(candidates="anchor")(nudged)["loss_sim"] > out["loss_sim"]


def test_perfect_prediction_of_hard_labels_costs_about_zero():
    batch = make_batch()
    for m in METRICS_V1:
        batch["candidates", m] = (batch["candidates", m] > 0.5).float()
    _set_logits(batch, lambda y: 30.0 * (2 * y - 1))
    out = SimRewardLoss(candidates="anchor")(batch)
    assert out["loss_sim"].item() < 1e-10
    assert out["sim_bce_nc"].item() < 1e-10


def test_uninformed_heads_cost_log2_per_metric_times_weight():
    batch = make_batch()
    _set_logits(batch, torch.zeros_like, METRICS_V2)
    weights = {"nc": 3.0, "dac": 3.0, "ttc": 4.0, "ep": 2.0, "ddc": 1.0, "lk": 2.0, "tlc": 3.0}
    out = SimRewardLoss(candidates="anchor", metrics="v2", metric_weights=weights)(batch)
    total_weight = sum(weights.values()) + 2.0  # hc and ec keep weight 1
    assert out["loss_sim"].item() == pytest.approx(total_weight * math.log(2), rel=1e-6)


def test_metric_sets_read_their_metrics():
    v1 = SimRewardLoss(candidates="anchor")
    v2 = SimRewardLoss(candidates="anchor", metrics="v2")
    custom = SimRewardLoss(candidates="anchor", metrics=["nc", "ep"])
    assert v1.metrics == METRICS_V1 and v2.metrics == METRICS_V2 and custom.metrics == ("nc", "ep")
    assert ("plan", "metric_logit", "ddc") in v2.in_keys and ("plan", "metric_logit", "ddc") not in v1.in_keys
    assert ("plan", "metric_logit", "comfort") not in v2.in_keys
    with pytest.raises(ValueError, match="metrics"):
        SimRewardLoss(candidates="anchor", metrics="v3")
    with pytest.raises(ValueError, match="metrics"):
        SimRewardLoss(candidates="anchor", metrics=["nc", "speed"])
    with pytest.raises(ValueError, match="ddc"):
        SimRewardLoss(candidates="anchor", metric_weights={"ddc": 1.0})  # not in v1


def test_metric_weights_scale_terms_and_zero_weight_removes_the_metric():
    batch = make_batch()
    base = SimRewardLoss(candidates="anchor")(batch)
    weighted = SimRewardLoss(candidates="anchor", metric_weights={"nc": 3.0, "ttc": 0.0})
    assert ("plan", "metric_logit", "ttc") not in weighted.in_keys
    heads = {m: batch["plan", "metric_logit", m].clone().requires_grad_(True) for m in ("nc", "ttc")}
    for m, head in heads.items():
        batch["plan", "metric_logit", m] = head
    out = weighted(batch)
    out["loss_sim"].backward()
    assert heads["ttc"].grad is None and heads["nc"].grad is not None  # a zero-weight head gets no gradient
    # with every scene having the same number of valid candidates the weights act linearly
    expected = base["loss_sim"] + 2.0 * base["sim_bce_nc"] - base["sim_bce_ttc"]
    assert out["loss_sim"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert "sim_bce_ttc" not in out.keys()
    with pytest.raises(ValueError, match="every metric weight is 0"):
        SimRewardLoss(candidates="anchor", metrics=["nc"], metric_weights={"nc": 0.0})


def test_missing_labels_are_masked():
    batch = make_batch()
    valid = batch["candidates", "label_valid"]
    logits = {m: batch["plan", "metric_logit", m].clone().requires_grad_(True) for m in METRICS_V1}
    for m in METRICS_V1:
        batch["plan", "metric_logit", m] = logits[m]
    reference = SimRewardLoss(candidates="anchor")(batch)["loss_sim"]
    garbage = batch.clone()
    for m in METRICS_V1:
        garbage["candidates", m] = torch.where(valid, batch["candidates", m], torch.full_like(valid, torch.nan, dtype=torch.float32))
        garbage["plan", "metric_logit", m] = torch.where(valid, logits[m], 100.0 * torch.ones_like(logits[m]))
    garbage["candidates", "trajectory"] = torch.where(valid[..., None, None], batch["candidates", "trajectory"], 50.0)
    out = SimRewardLoss(candidates="anchor")(garbage)["loss_sim"]
    assert out.item() == pytest.approx(reference.item(), rel=1e-6)
    out.backward()
    for m in METRICS_V1:
        assert torch.isfinite(logits[m].grad).all()
        assert (logits[m].grad[~valid] == 0).all() and (logits[m].grad[valid] != 0).all()


def test_scene_without_labels_contributes_nothing():
    batch = make_batch()
    valid = batch["candidates", "label_valid"].clone()
    valid[0] = False
    batch["candidates", "label_valid"] = valid
    per_scene = SimRewardLoss(candidates="anchor", reduction="none")(batch)["loss_sim"]
    assert per_scene[0] == 0 and (per_scene[1:] > 0).all()
    mean = SimRewardLoss(candidates="anchor")(batch)["loss_sim"]
    assert mean.item() == pytest.approx(per_scene[1:].mean().item(), rel=1e-6)
    batch["candidates", "label_valid"] = torch.zeros(B, 6, dtype=torch.bool)
    assert SimRewardLoss(candidates="anchor")(batch)["loss_sim"].item() == 0.0


def test_labels_must_belong_to_the_scored_candidates():
    batch = make_batch()  # labels of the anchors (metric cache)
    SimRewardLoss(candidates="anchor")(batch)
    with pytest.raises(ValueError, match=r"candidates\.trajectory.*plan\.trajectory.*candidates='anchor'"):
        SimRewardLoss(candidates="candidate")(batch)
    online = batch.clone()
    online["candidates", "trajectory"] = batch["plan", "trajectory"] + 5e-4  # within match_atol
    SimRewardLoss(candidates="candidate")(online)
    with pytest.raises(ValueError, match=r"plan\.anchor.*match_atol"):
        SimRewardLoss(candidates="anchor")(online)
    SimRewardLoss(candidates="anchor", match_atol=None)(online)  # the check is off
    assert ("candidates", "trajectory") not in SimRewardLoss(candidates="anchor", match_atol=None).in_keys
    with pytest.raises(ValueError, match=r"plan\.anchor"):
        SimRewardLoss(candidates="anchor", match_atol=1e-4)(online)
    with pytest.raises(TypeError, match="candidates"):
        SimRewardLoss()  # no default: the caller says which candidates the labels belong to


def test_labels_out_of_range_raise():
    batch = make_batch()
    batch["candidates", "ep"] = batch["candidates", "ep"] + 1.0
    with pytest.raises(ValueError, match=r"candidates\.ep.*\[0, 1\]"):
        SimRewardLoss(candidates="anchor")(batch)
