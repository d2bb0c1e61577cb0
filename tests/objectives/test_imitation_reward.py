import math

import pytest
import torch
from tensordict import TensorDict

from idol_rl.objectives import ImitationRewardLoss
from tests.objectives.common import LossContract, make_batch

KEYS = {
    "imitation_logit": ("plan", "imitation_logit"),
    "anchor": ("plan", "anchor"),
    "trajectory": ("plan", "trajectory"),
    "expert_trajectory": ("expert", "trajectory"),
}


class TestImitationRewardLoss(LossContract):
    loss_cls = ImitationRewardLoss
    default_keys = KEYS
    predicted = (("plan", "imitation_logit"),)


class TestImitationRewardLossHydraMDP(LossContract):
    """Hydra-MDP's target (squared distances, tau 0.5) on the planner's own candidates."""

    loss_cls = ImitationRewardLoss
    loss_kwargs = {"squared": True, "tau": 0.5, "candidates": "candidate"}
    default_keys = KEYS
    predicted = (("plan", "imitation_logit"),)


def _two_anchor_scene(logits: torch.Tensor) -> TensorDict:
    anchor = torch.zeros(2, 8, 3)
    anchor[1, 0, 0] = 2.0  # anchor 1 is 2 m from the expert at one pose: d = [0, 2]
    return TensorDict(
        {"plan": {"anchor": anchor, "imitation_logit": logits}, "expert": {"trajectory": torch.zeros(1, 8, 3)}},
        batch_size=[],
    )


def test_uniform_prediction_costs_log_k():
    batch = make_batch()
    batch["plan", "imitation_logit"] = torch.full((3, 6), 0.7)
    for options in ({}, {"squared": True, "tau": 0.5}):
        assert ImitationRewardLoss(**options)(batch)["loss_im"].item() == pytest.approx(math.log(6))


@pytest.mark.parametrize(("squared", "tau", "q1"), [(False, 1.0, 1 / (1 + math.e**2)), (True, 0.5, 1 / (1 + math.e**8))])
def test_target_by_hand(squared, tau, q1):
    # d = [0, 2]: WoTE q = softmax([0, -2]); Hydra-MDP q = softmax([0, -4 / 0.5])
    logits = torch.tensor([[0.3, -1.1]])
    out = ImitationRewardLoss(squared=squared, tau=tau)(_two_anchor_scene(logits))
    log_p = logits.log_softmax(-1)[0]
    expected = -((1 - q1) * log_p[0] + q1 * log_p[1])
    assert out["loss_im"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert out["im_accuracy"].item() == 1.0


def test_optimum_is_the_target_entropy():
    q1 = 1 / (1 + math.e**2)
    entropy = -((1 - q1) * math.log(1 - q1) + q1 * math.log(q1))
    perfect = torch.tensor([[math.log(1 - q1), math.log(q1)]])
    out = ImitationRewardLoss()(_two_anchor_scene(perfect))
    assert out["loss_im"].item() == pytest.approx(entropy, rel=1e-5)
    assert out["im_kl"].item() == pytest.approx(0.0, abs=1e-6)
    worse = ImitationRewardLoss()(_two_anchor_scene(perfect + torch.tensor([[0.0, 0.5]])))
    assert worse["loss_im"] > out["loss_im"] and worse["im_kl"] > 0


def test_far_candidates_do_not_make_nan():
    logits = torch.zeros(1, 2, requires_grad=True)
    scene = _two_anchor_scene(logits)
    scene["plan", "anchor"] = scene["plan", "anchor"] * 1e4  # q_1 underflows to 0
    out = ImitationRewardLoss(squared=True, tau=0.5)(scene)
    out["loss_im"].backward()
    assert torch.isfinite(out["im_kl"]) and torch.isfinite(logits.grad).all()


def test_candidates_plan_measures_distance_on_the_planner_trajectories():
    batch = make_batch()
    on_plan = ImitationRewardLoss(candidates="candidate")(batch)
    moved = batch.clone()
    moved["plan", "anchor"] = batch["plan", "trajectory"][0]  # only the broadcast form is an anchor
    moved["plan", "trajectory"] = batch["plan", "trajectory"][:1].expand(3, -1, -1, -1).clone()
    torch.testing.assert_close(ImitationRewardLoss(candidates="candidate")(moved), ImitationRewardLoss()(moved))
    assert not torch.allclose(on_plan["loss_im"], ImitationRewardLoss()(batch)["loss_im"])


def test_bad_options_raise():
    with pytest.raises(ValueError, match="tau"):
        ImitationRewardLoss(tau=0.0)
    with pytest.raises(ValueError, match="candidates"):
        ImitationRewardLoss(candidates="offsets")
