"""ReferenceLoss: the contract, KL and behaviour cloning by hand, parts switched off by their coefficient."""

import pytest
import torch
from tensordict import TensorDict

from idol_rl.objectives import ReferenceLoss
from tests.objectives.common import LossContract, make_batch

KEYS = {
    "score": ("plan", "score"),
    "reference_score": ("reference", "score"),
    "offset": ("plan", "offset"),
    "reference_offset": ("reference", "offset"),
}


class TestReferenceLoss(LossContract):
    loss_cls = ReferenceLoss
    default_keys = KEYS
    predicted = (("plan", "score"), ("plan", "offset"))


class TestReferenceLossL2(LossContract):
    loss_cls = ReferenceLoss
    loss_kwargs = {"norm": "l2", "kl_coef": 0.5, "temperature": 2.0}
    default_keys = KEYS
    predicted = (("plan", "score"), ("plan", "offset"))


def test_kl_and_bc_by_hand():
    batch = make_batch()
    out = ReferenceLoss(kl_coef=2.0, bc_coef=3.0, temperature=0.5, norm="l2", reduction="none")(batch)
    log_pi = (batch["plan", "score"] / 0.5).log_softmax(-1)
    log_ref = (batch["reference", "score"] / 0.5).log_softmax(-1)
    torch.testing.assert_close(out["loss_ref_kl"], 2.0 * (log_ref.exp() * (log_ref - log_pi)).sum(-1))
    gap = (batch["plan", "offset"] - batch["reference", "offset"]).square().mean(dim=(1, 2, 3))
    torch.testing.assert_close(out["loss_ref_bc"], 3.0 * gap)
    same = batch.clone()
    same["plan", "score"] = batch["reference", "score"] + 1.0  # a shift of every score: the same policy
    assert ReferenceLoss()(same)["loss_ref_kl"].abs() < 1e-6 and ReferenceLoss()(same)["ref_selection_changed"] == 0


def test_zero_coefficient_removes_the_part_and_its_keys():
    loss = ReferenceLoss(kl_coef=0.0)
    assert ("plan", "score") not in loss.in_keys and loss.out_keys == ["loss_ref_bc"]
    batch = make_batch().exclude(("plan", "score"), ("reference", "score"))
    assert set(loss(batch).keys()) == {"loss_ref_bc"}
    assert ReferenceLoss(bc_coef=0.0).in_keys == [("plan", "score"), ("reference", "score")]


def test_gradient_pulls_toward_the_reference():
    offset = torch.zeros(1, 2, 8, 3, requires_grad=True)
    data = TensorDict({"plan": {"offset": offset}, "reference": {"offset": torch.ones(1, 2, 8, 3)}}, batch_size=[])
    ReferenceLoss(kl_coef=0.0)(data)["loss_ref_bc"].backward()
    assert (offset.grad < 0).all()


def test_bad_options_raise():
    for kwargs, match in (({"kl_coef": -1.0}, "kl_coef"), ({"kl_coef": 0.0, "bc_coef": 0.0}, "both 0"),
                          ({"temperature": 0.0}, "temperature"), ({"norm": "huber"}, "norm")):
        with pytest.raises(ValueError, match=match):
            ReferenceLoss(**kwargs)
