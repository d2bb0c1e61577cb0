import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from idol_rl.data.keys import NUM_BEV_CLASSES
from idol_rl.objectives import BEVSemanticLoss
from tests.objectives.common import LossContract, make_batch

KEYS = {
    "bev_logits": ("plan", "bev_logits"),
    "bev_target": ("target", "bev_semantic"),
    "bev_future_logits": ("plan", "bev_future_logits"),
    "bev_future_target": ("target", "bev_semantic_future"),
}
PREDICTED = (("plan", "bev_logits"), ("plan", "bev_future_logits"))


class TestBEVSemanticLoss(LossContract):
    loss_cls = BEVSemanticLoss
    default_keys = KEYS
    predicted = PREDICTED


class TestBEVSemanticFocalLoss(LossContract):
    loss_cls = BEVSemanticLoss
    loss_kwargs = {"focal_gamma": 2.0, "current_weight": 1.0, "future_weight": 1.0}
    default_keys = KEYS
    predicted = PREDICTED


def test_uniform_logits_cost_log_c():
    batch = make_batch()
    batch["plan", "bev_logits"] = torch.zeros_like(batch["plan", "bev_logits"])
    batch["plan", "bev_future_logits"] = torch.zeros_like(batch["plan", "bev_future_logits"])
    out = BEVSemanticLoss()(batch)
    assert out["map_current"].item() == pytest.approx(math.log(NUM_BEV_CLASSES))
    assert out["loss_map"].item() == pytest.approx(10.0 * math.log(NUM_BEV_CLASSES))  # WoTE weights
    assert out["loss_map_future"].item() == pytest.approx(0.1 * math.log(NUM_BEV_CLASSES))


def test_cross_entropy_matches_torch():
    batch = make_batch()
    out = BEVSemanticLoss(current_weight=1.0, future_weight=1.0)(batch)
    ce = F.cross_entropy(batch["plan", "bev_logits"], batch["target", "bev_semantic"])
    future = batch["plan", "bev_future_logits"].flatten(0, 1)
    ce_future = F.cross_entropy(future, batch["target", "bev_semantic_future"].flatten(0, 1))
    assert out["loss_map"].item() == pytest.approx(ce.item(), rel=1e-6)
    assert out["loss_map_future"].item() == pytest.approx(ce_future.item(), rel=1e-6)


def _one_pixel(p_target: float) -> TensorDict:
    # two classes with logits making p(class 0) = p_target, the rest -inf-ish
    logits = torch.full((1, NUM_BEV_CLASSES, 1, 1), -1e4)
    logits[0, 0] = math.log(p_target)
    logits[0, 1] = math.log(1 - p_target)
    return TensorDict(
        {"plan": {"bev_logits": logits}, "target": {"bev_semantic": torch.zeros(1, 1, 1, dtype=torch.long)}},
        batch_size=[],
    )


@pytest.mark.parametrize("p", [0.5, 0.9])
def test_focal_by_hand_and_below_cross_entropy(p):
    kwargs = {"current_weight": 1.0, "future_weight": 0.0}
    ce = BEVSemanticLoss(**kwargs)(_one_pixel(p))["loss_map"].item()
    focal = BEVSemanticLoss(focal_gamma=2.0, **kwargs)(_one_pixel(p))["loss_map"].item()
    assert ce == pytest.approx(-math.log(p), rel=1e-5)
    assert focal == pytest.approx(-((1 - p) ** 2) * math.log(p), rel=1e-5)
    assert focal < ce
    gamma0 = BEVSemanticLoss(focal_gamma=0.0, **kwargs)(_one_pixel(p))["loss_map"].item()
    assert gamma0 == ce


def test_ignore_index_pixels_are_not_supervised():
    batch = make_batch()
    logits = batch["plan", "bev_logits"].clone().requires_grad_(True)
    batch["plan", "bev_logits"] = logits
    target = batch["target", "bev_semantic"].clone()
    target[:, 0] = 255
    batch["target", "bev_semantic"] = target
    loss = BEVSemanticLoss(ignore_index=255, future_weight=0.0)
    out = loss(batch)
    out["loss_map"].backward()
    assert (logits.grad[:, :, 0] == 0).all() and (logits.grad[:, :, 1:] != 0).any()
    kept = F.cross_entropy(batch["plan", "bev_logits"][:, :, 1:], target[:, 1:])
    assert out["map_current"].item() == pytest.approx(kept.item(), rel=1e-6)
    with pytest.raises(ValueError, match=r"target\.bev_semantic.*255"):
        BEVSemanticLoss(future_weight=0.0)(batch)  # 255 is not a class under ignore_index=-100


def test_zero_future_weight_drops_the_future_term():
    batch = make_batch().exclude(("plan", "bev_future_logits"), ("target", "bev_semantic_future"))
    loss = BEVSemanticLoss(future_weight=0.0)
    assert ("plan", "bev_future_logits") not in loss.in_keys
    assert set(loss(batch).keys()) == {"loss_map", "map_current", "map_accuracy"}
    with pytest.raises(ValueError, match="both 0"):
        BEVSemanticLoss(current_weight=0.0, future_weight=0.0)


def test_weights_scale_each_map():
    batch = make_batch()
    one = BEVSemanticLoss(current_weight=1.0, future_weight=1.0)(batch)
    other = BEVSemanticLoss(current_weight=2.5, future_weight=0.3)(batch)
    assert other["loss_map"].item() == pytest.approx(2.5 * one["loss_map"].item(), rel=1e-6)
    assert other["loss_map_future"].item() == pytest.approx(0.3 * one["loss_map_future"].item(), rel=1e-6)
    torch.testing.assert_close(other["map_future"], one["map_future"])


def test_target_must_be_integer_classes():
    batch = make_batch()
    batch["target", "bev_semantic"] = batch["target", "bev_semantic"].float()
    with pytest.raises(TypeError, match=r"target\.bev_semantic"):
        BEVSemanticLoss()(batch)
    batch = make_batch()
    batch["target", "bev_semantic"] = batch["target", "bev_semantic"][:, :-1]
    with pytest.raises(ValueError, match=r"target\.bev_semantic.*H=4"):
        BEVSemanticLoss()(batch)
