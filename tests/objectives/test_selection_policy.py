import math

import pytest
import torch
from tensordict import TensorDict

from idol_rl.objectives import SelectionPolicyLoss
from tests.objectives.common import LossContract, make_batch

KEYS = {
    "score": ("plan", "score"),
    "candidate_score": ("candidates", "score"),
    "label_valid": ("candidates", "label_valid"),
}


class TestSelectionPolicyLoss(LossContract):
    loss_cls = SelectionPolicyLoss
    default_keys = KEYS
    predicted = (("plan", "score"),)


def _scene(score, reward, valid=None) -> TensorDict:
    score = torch.as_tensor(score, dtype=torch.float32)
    reward = torch.as_tensor(reward, dtype=torch.float32)
    valid = torch.ones_like(reward, dtype=torch.bool) if valid is None else torch.as_tensor(valid)
    return TensorDict(
        {"plan": {"score": score}, "candidates": {"score": reward, "label_valid": valid}},
        batch_size=[],
    )


def test_advantages_by_hand():
    # rewards [0, 0.5, 1]: mean 0.5, population std sqrt(1/6), A = [-sqrt(1.5), 0, sqrt(1.5)]
    a = math.sqrt(1.5)
    uniform = SelectionPolicyLoss()(_scene([[0.0, 0.0, 0.0]], [[0.0, 0.5, 1.0]]))
    assert uniform["loss_policy"].item() == pytest.approx(0.0, abs=1e-6)
    assert uniform["policy_entropy"].item() == pytest.approx(math.log(3))
    assert uniform["policy_expected_score"].item() == pytest.approx(0.5)
    peaked = SelectionPolicyLoss()(_scene([[0.0, 0.0, 20.0]], [[0.0, 0.5, 1.0]]))
    assert peaked["loss_policy"].item() == pytest.approx(-a, rel=1e-4)  # the bound -max A
    assert peaked["policy_selected_score"].item() == 1.0 and peaked["policy_best_score"].item() == 1.0
    score = torch.tensor([[1.0, 0.0, -1.0]])
    pi = score.softmax(-1)[0]
    expected = -(pi[0] * -a + pi[2] * a)
    assert SelectionPolicyLoss()(_scene(score, [[0.0, 0.5, 1.0]]))["loss_policy"].item() == pytest.approx(
        expected.item(), rel=1e-5
    )


def test_gradient_ascends_the_advantage():
    score = torch.zeros(1, 3, requires_grad=True)
    SelectionPolicyLoss()(_scene(score, [[0.0, 0.5, 1.0]]))["loss_policy"].backward()
    assert score.grad[0, 2] < 0 < score.grad[0, 0]  # descent raises the best, lowers the worst
    assert score.grad.sum().abs() < 1e-6  # softmax: a shift of every score changes nothing


def test_temperature_sharpens_the_policy():
    reward = [[0.0, 0.5, 1.0]]
    cold = SelectionPolicyLoss(temperature=0.1)(_scene([[0.0, 0.0, 1.0]], reward))
    warm = SelectionPolicyLoss(temperature=10.0)(_scene([[0.0, 0.0, 1.0]], reward))
    assert cold["loss_policy"] < warm["loss_policy"] and cold["policy_entropy"] < warm["policy_entropy"]


def test_equal_rewards_and_lonely_candidates_carry_no_signal():
    score = torch.randn(3, 4, requires_grad=True)
    reward = torch.tensor([[0.7] * 4, [0.1, 0.9, 0.4, 0.2], [0.3, 0.8, 0.5, 0.1]])
    valid = torch.tensor([[True] * 4, [True] * 4, [False, True, False, False]])
    out = SelectionPolicyLoss(reduction="none")(_scene(score, reward, valid))
    assert out["loss_policy"][0] == 0 and out["loss_policy"][2] == 0 and out["loss_policy"][1] != 0
    mean = SelectionPolicyLoss()(_scene(score, reward, valid))["loss_policy"]
    assert mean.item() == pytest.approx(out["loss_policy"][1].item())
    mean.backward()
    assert (score.grad[0] == 0).all() and (score.grad[2] == 0).all()


def test_invalid_candidates_are_outside_the_policy():
    batch = make_batch()
    valid = batch["candidates", "label_valid"]
    reference = SelectionPolicyLoss()(batch)
    other = batch.clone()
    other["plan", "score"] = torch.where(valid, batch["plan", "score"], 50.0)
    other["candidates", "score"] = torch.where(valid, batch["candidates", "score"], torch.nan)
    torch.testing.assert_close(SelectionPolicyLoss()(other), reference)


def test_bad_options_raise():
    for kwargs in ({"temperature": 0.0}, {"eps": -1.0}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            SelectionPolicyLoss(**kwargs)
