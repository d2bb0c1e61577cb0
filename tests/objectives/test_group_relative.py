"""GroupRelativeOffsetLoss and GroupRelativeSelectionLoss: the contract, advantages by hand, learning on fixed batches."""

import math

import pytest
import torch
from tensordict import TensorDict

from idol_rl.modules.exploration import TrajectoryGaussian
from idol_rl.objectives import GroupRelativeOffsetLoss, GroupRelativeSelectionLoss
from idol_rl.objectives.common import group_advantage
from tests.objectives.common import LossContract, make_batch

OFFSET_KEYS = {
    "offset": ("plan", "offset"),
    "anchor": ("plan", "anchor"),
    "sample_trajectory": ("samples", "trajectory"),
    "sample_candidate": ("samples", "candidate"),
    "sample_score": ("samples", "score"),
    "sample_log_prob": ("samples", "log_prob"),
    "sample_label": "samples",
    "candidate_score": ("candidates", "score"),
}
SELECTION_KEYS = {
    "selection_logit": ("plan", "selection_logit"),
    "score": ("plan", "score"),
    "candidate_score": ("candidates", "score"),
    "label_valid": ("candidates", "label_valid"),
    "sample_score": ("samples", "score"),
    "sample_candidate": ("samples", "candidate"),
}


class TestGroupRelativeOffsetLoss(LossContract):
    loss_cls = GroupRelativeOffsetLoss
    default_keys = OFFSET_KEYS
    predicted = (("plan", "offset"),)


class TestGroupRelativeOffsetLossClippedWithSafetyRule(LossContract):
    loss_cls = GroupRelativeOffsetLoss
    loss_kwargs = {"clip_epsilon": 0.2, "safety_rule": True}
    default_keys = OFFSET_KEYS
    predicted = (("plan", "offset"),)


class TestGroupRelativeOffsetLossAgainstTheCandidate(LossContract):
    loss_cls = GroupRelativeOffsetLoss
    loss_kwargs = {"baseline": "candidate", "positive_only": True}
    default_keys = OFFSET_KEYS
    predicted = (("plan", "offset"),)
    lr = 0.005  # a regression toward samples 0.05 rad apart in heading: lr 0.05 overshoots it

    def make_batch(self, seed: int = 0):
        batch = make_batch(seed)
        batch["candidates", "score"] = 0.3 * batch["candidates", "score"]  # some samples beat their candidate in every scene
        return batch


class TestGroupRelativeSelectionLoss(LossContract):
    loss_cls = GroupRelativeSelectionLoss
    default_keys = SELECTION_KEYS
    predicted = (("plan", "selection_logit"),)

    def derive(self, step, batch):
        # the planner's score is its fused score plus the (weight 1) selection logit
        fused = batch["plan", "score"] - batch["plan", "selection_logit"]
        step.set(("plan", "score"), fused + step.get(("plan", "selection_logit")))


class TestGroupRelativeSelectionLossOnSamples(TestGroupRelativeSelectionLoss):
    loss_kwargs = {"reward": "sample_max", "temperature": 0.5}


# --- advantages by hand --------------------------------------------------------------------
def test_group_advantage_by_hand():
    reward = torch.tensor([[0.0, 0.5, 1.0, 0.5], [0.3, 0.3, 0.3, 0.3], [0.2, 0.9, 0.4, torch.nan]])
    valid = torch.isfinite(reward)
    advantage, std, count = group_advantage(reward, valid, 1e-4)
    s = math.sqrt(0.125)  # population std of [0, 0.5, 1, 0.5]
    torch.testing.assert_close(advantage[0], torch.tensor([-0.5, 0.0, 0.5, 0.0]) / (s + 1e-4))
    assert (advantage[1] == 0).all() and std[1].item() == 0  # equal rewards: no signal
    third = torch.tensor([0.2, 0.9, 0.4])
    torch.testing.assert_close(advantage[2, :3], (third - third.mean()) / (third.std(unbiased=False) + 1e-4))
    assert advantage[2, 3] == 0 and count[2].item() == 3


def _offset_scene(rewards, nc=None, dac=None) -> TensorDict:
    """One scene, one candidate at the origin, its G samples drifting sideways, 0.1 g m at t = 4 s (linear in time)."""
    g = len(rewards)
    samples = torch.zeros(1, 1, g, 8, 3)
    samples[..., 1] = 0.1 * torch.arange(g, dtype=torch.float32)[:, None] * torch.arange(1, 9) / 8
    labels = {"nc": torch.tensor(nc or [1.0] * g)[None, None], "dac": torch.tensor(dac or [1.0] * g)[None, None]}
    return TensorDict({
        "plan": {"anchor": torch.zeros(1, 8, 3), "offset": torch.zeros(1, 1, 8, 3, requires_grad=True)},
        "samples": {"trajectory": samples, "candidate": torch.zeros(1, 1, dtype=torch.long),
                    "score": torch.tensor(rewards)[None, None], **labels},
    }, batch_size=[])


def test_offset_loss_is_the_advantage_weighted_log_density():
    data = _offset_scene([0.0, 0.5, 1.0, 0.5])
    loss = GroupRelativeOffsetLoss(sigma=0.5, degree=1)
    value = loss(data)["loss_group_offset"]
    advantage = torch.tensor([-0.5, 0.0, 0.5, 0.0]) / (math.sqrt(0.125) + 1e-4)
    distance = (0.1 * torch.arange(4.0) / 0.5).square()  # the drift coefficient in units of sigma 0.5
    torch.testing.assert_close(value, (advantage * 0.5 * distance).mean())


def test_safety_rule_gives_unsafe_samples_minus_one():
    rewards = [0.9, 0.5, 0.6, 0.4]
    plain = GroupRelativeOffsetLoss(sigma=0.5, degree=1)
    ruled = GroupRelativeOffsetLoss(sigma=0.5, degree=1, safety_rule=True)
    data = _offset_scene(rewards, nc=[1.0, 1.0, 0.5, 1.0], dac=[1.0, 0.0, 1.0, 1.0])
    a, _, _ = group_advantage(torch.tensor(rewards), torch.ones(4, dtype=torch.bool), 1e-4)
    expected = torch.where(torch.tensor([False, True, True, False]), torch.tensor(-1.0), a)
    distance = (0.1 * torch.arange(4.0) / 0.5).square()
    torch.testing.assert_close(ruled(data)["loss_group_offset"], (expected * 0.5 * distance).mean())
    assert not torch.allclose(ruled(data)["loss_group_offset"], plain(data)["loss_group_offset"])


def test_candidate_baseline_and_positive_clamp():
    data = _offset_scene([0.2, 0.5, 0.6, 0.9])
    data["candidates"] = {"score": torch.tensor([[0.55]])}
    loss = GroupRelativeOffsetLoss(sigma=0.5, degree=1, baseline="candidate", positive_only=True)
    std = torch.tensor([0.2, 0.5, 0.6, 0.9]).std(unbiased=False)
    advantage = (torch.tensor([0.2, 0.5, 0.6, 0.9]) - 0.55).clamp_min(0) / (std + 1e-4)  # only the two above the candidate
    distance = (0.1 * torch.arange(4.0) / 0.5).square()
    torch.testing.assert_close(loss(data)["loss_group_offset"], (advantage * 0.5 * distance).mean())
    data["candidates", "score"] = torch.tensor([[0.95]])  # no sample beats the candidate: nothing to learn
    out = GroupRelativeOffsetLoss(degree=1, baseline="candidate", positive_only=True, reduction="none")(data)
    assert out["loss_group_offset"].item() == 0.0


def test_clipped_ratio_matches_the_plain_gradient_on_policy():
    batch = make_batch()
    grads = []
    for kwargs in ({}, {"clip_epsilon": 0.2}):
        offset = batch["plan", "offset"].clone().requires_grad_(True)
        step = batch.clone()
        step["plan", "offset"] = offset
        GroupRelativeOffsetLoss(**kwargs)(step)["loss_group_offset"].backward()
        grads.append(offset.grad)
    torch.testing.assert_close(grads[0], grads[1])  # ratio 1: d(rho A) = A d log N


def test_offset_steps_on_a_fixed_batch_raise_the_expected_reward():
    """Reward -|y - 1| (1 m to the left is best): a few steps on one batch of scored samples move
    the offsets left and raise the expected reward of fresh samples."""
    noise = TrajectoryGaussian(0.5, degree=2)
    gen = torch.Generator().manual_seed(0)
    b, k, g = 4, 3, 16
    anchor = torch.zeros(k, 8, 3)
    offset = torch.nn.Parameter(torch.zeros(b, k, 8, 3))

    def reward(x):  # [..., 8, 3] -> [...]
        return -(x[..., 1] - 1.0).abs().mean(-1)

    def expected_reward():
        fresh = noise.sample(anchor + offset.detach(), 256, generator=torch.Generator().manual_seed(1))
        return reward(fresh).mean().item()

    drawn = noise.sample(anchor + offset.detach(), g, generator=gen)  # [B, K, G, 8, 3]
    data = TensorDict({"plan": {"anchor": anchor},
                       "samples": {"trajectory": drawn, "candidate": torch.arange(k).expand(b, k), "score": reward(drawn)}},
                      batch_size=[])
    loss = GroupRelativeOffsetLoss(sigma=0.5, degree=2)
    opt = torch.optim.Adam([offset], lr=0.02)
    before = expected_reward()
    for _ in range(20):
        step = data.copy()
        step["plan", "offset"] = offset
        value = loss(step)["loss_group_offset"]
        opt.zero_grad()
        value.backward()
        opt.step()
    assert offset[..., 1].mean() > 0.05
    assert expected_reward() > before + 0.05, (before, expected_reward())


def test_candidate_indices_are_checked():
    data = _offset_scene([0.0, 1.0])
    data["samples", "candidate"] = torch.ones(1, 1, dtype=torch.long)  # one candidate only
    with pytest.raises(ValueError, match="samples.candidate"):
        GroupRelativeOffsetLoss()(data)


# --- selection ---------------------------------------------------------------------------
def _selection_scene(score, logit, reward) -> TensorDict:
    score, reward = torch.as_tensor(score), torch.as_tensor(reward)
    return TensorDict({"plan": {"score": score, "selection_logit": logit},
                       "candidates": {"score": reward, "label_valid": torch.ones_like(reward, dtype=torch.bool)}},
                      batch_size=[])


def test_selection_value_is_the_planners_policy_and_only_the_logit_learns():
    score = torch.tensor([[2.0, 1.0, 0.0]], requires_grad=True)
    logit = torch.tensor([[0.3, -0.2, 0.1]], requires_grad=True)
    out = GroupRelativeSelectionLoss()(_selection_scene(score, logit, [[0.2, 0.5, 0.9]]))
    pi = score.detach().softmax(-1)  # the score already holds the weighted logit: the value ignores the logit
    a = torch.tensor([0.2, 0.5, 0.9])
    a = (a - a.mean()) / (a.std(unbiased=False) + 1e-6)
    torch.testing.assert_close(out["loss_group_selection"], -(pi * a).sum())
    out["loss_group_selection"].backward()
    assert score.grad is None
    torch.testing.assert_close(logit.grad[0], -pi[0] * (a - (pi[0] * a).sum()))


def test_selection_steps_on_a_fixed_batch_pick_the_best_candidate():
    batch = make_batch()
    logit = torch.nn.Parameter(torch.zeros_like(batch["plan", "selection_logit"]))
    base = batch["plan", "score"]
    opt = torch.optim.Adam([logit], lr=0.2)
    loss = GroupRelativeSelectionLoss()
    first = None
    for _ in range(40):
        step = batch.copy()
        step["plan", "selection_logit"] = logit
        step["plan", "score"] = base + logit  # the planner adds the (weight 1) logit to its fused score
        out = loss(step)
        first = first or out["group_selection_expected_score"].item()
        opt.zero_grad()
        out["loss_group_selection"].backward()
        opt.step()
    assert out["group_selection_expected_score"] > first + 0.1
    torch.testing.assert_close(out["group_selection_selected_score"], out["group_selection_best_score"])


def test_selection_on_samples_leaves_unexplored_candidates_out():
    logit = torch.zeros(1, 3, requires_grad=True)
    data = TensorDict({"plan": {"score": torch.zeros(1, 3), "selection_logit": logit},
                       "samples": {"score": torch.tensor([[[0.1, 0.3], [0.8, 0.2]]]), "candidate": torch.tensor([[2, 0]])}},
                      batch_size=[])
    out = GroupRelativeSelectionLoss(reward="sample_max")(data)
    # rewards: candidate 0 -> 0.8, candidate 2 -> 0.3; candidate 1 has no samples
    assert out["group_selection_best_score"].item() == pytest.approx(0.8)
    assert out["loss_group_selection"].item() == pytest.approx(0.0, abs=1e-6)  # uniform over the two: A averages to 0
    out["loss_group_selection"].backward()
    assert logit.grad[0, 1] == 0 and logit.grad[0, 0] < 0 < logit.grad[0, 2]
    mean = GroupRelativeSelectionLoss(reward="sample_mean")(data)
    assert mean["group_selection_best_score"].item() == pytest.approx(0.5)


def test_bad_options_raise():
    for cls, kwargs in ((GroupRelativeOffsetLoss, {"clip_epsilon": 1.5}), (GroupRelativeOffsetLoss, {"eps": 0.0}),
                        (GroupRelativeOffsetLoss, {"sigma": [0.1, 0.1]}), (GroupRelativeSelectionLoss, {"reward": "best"}),
                        (GroupRelativeSelectionLoss, {"temperature": 0.0})):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            cls(**kwargs)
