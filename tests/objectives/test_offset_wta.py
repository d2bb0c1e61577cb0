import pytest
import torch
from tensordict import TensorDict

from idol_rl.objectives import OffsetWTALoss
from tests.objectives.common import LossContract, make_batch

KEYS = {
    "offset": ("plan", "offset"),
    "anchor": ("plan", "anchor"),
    "expert_trajectory": ("expert", "trajectory"),
    "candidate_score": ("candidates", "score"),
    "label_valid": ("candidates", "label_valid"),
}


class TestOffsetWTALoss(LossContract):
    loss_cls = OffsetWTALoss
    default_keys = KEYS
    predicted = (("plan", "offset"),)


class TestOffsetWTALossBestScore(LossContract):
    loss_cls = OffsetWTALoss
    loss_kwargs = {"winner": "best_score"}
    default_keys = KEYS
    predicted = (("plan", "offset"),)


def _scene(anchor: torch.Tensor, expert: torch.Tensor, offset: torch.Tensor, **candidates) -> TensorDict:
    data = {"plan": {"anchor": anchor, "offset": offset}, "expert": {"trajectory": expert}}
    if candidates:
        data["candidates"] = candidates
    return TensorDict(data, batch_size=[])


def test_winner_is_the_nearest_anchor_and_loss_is_the_l1_mean():
    expert = torch.zeros(1, 8, 3)
    expert[..., 0] = torch.arange(1.0, 9.0)  # x = 1..8 m
    anchor = torch.stack([expert[0] + 3.0, expert[0] + 0.5, expert[0] - 2.0])  # [3, 8, 3]
    offset = torch.full((1, 3, 8, 3), 7.0)
    offset[0, 1] = 0.1  # the winner's offset; the others are far off and must not matter
    out = OffsetWTALoss()(_scene(anchor, expert, offset))
    assert out["off_winner"].tolist() == [1]
    # target = expert - anchor_1 = -0.5 everywhere; |0.1 - (-0.5)| = 0.6 on all 24 values
    assert out["loss_off"].item() == pytest.approx(0.6)
    assert out["off_winner_distance"].item() == pytest.approx((24 * 0.25) ** 0.5)


def test_distance_is_the_flattened_24d_vector_heading_included():
    expert = torch.zeros(1, 8, 3)
    heading_off = torch.zeros(8, 3)
    heading_off[:, 2] = 3.0  # right position, heading 3 rad away: distance sqrt(8 * 9)
    x_off = torch.zeros(8, 3)
    x_off[:, 0] = 1.0  # 1 m behind on x, heading right: distance sqrt(8)
    out = OffsetWTALoss()(_scene(torch.stack([heading_off, x_off]), expert, torch.zeros(1, 2, 8, 3)))
    assert out["off_winner"].tolist() == [1]
    assert out["loss_off"].item() == pytest.approx(1.0 / 3.0)  # x only: 8 of 24 values off by 1


def test_best_score_winner_ignores_invalid_and_skips_unlabelled_scenes():
    anchor = torch.zeros(3, 8, 3)
    anchor[:, :, 0] = torch.tensor([0.0, 1.0, 2.0])[:, None]
    expert = torch.zeros(2, 8, 3)  # nearest anchor: 0
    score = torch.tensor([[0.2, 0.9, 1.0], [0.5, 0.6, 0.7]])
    valid = torch.tensor([[True, True, False], [False, False, False]])
    scene = _scene(anchor, expert, torch.zeros(2, 3, 8, 3), score=score, label_valid=valid)
    loss = OffsetWTALoss(winner="best_score", reduction="none")
    out = loss(scene)
    assert out["off_winner"][0].item() == 1  # 1.0 is invalid, 0.9 wins
    # scene 0: target x = 0 - 1 = -1 on 8 of 24 values; scene 1 has no valid label: 0
    torch.testing.assert_close(out["loss_off"], torch.tensor([1.0 / 3.0, 0.0]))
    mean = OffsetWTALoss(winner="best_score")(scene)["loss_off"]
    assert mean.item() == pytest.approx(1.0 / 3.0)  # the unlabelled scene does not dilute the mean
    nearest = OffsetWTALoss()(scene)
    assert nearest["off_winner"].tolist() == [0, 0]


def test_only_the_winner_offset_gets_gradient():
    batch = make_batch()
    offset = batch["plan", "offset"].clone().requires_grad_(True)
    batch["plan", "offset"] = offset
    out = OffsetWTALoss()(batch)
    out["loss_off"].backward()
    touched = offset.grad.abs().sum(dim=(-2, -1)) > 0  # [B, K]
    expected = torch.zeros_like(touched)
    expected[torch.arange(touched.shape[0]), out["off_winner"]] = True
    assert torch.equal(touched, expected)


@pytest.mark.parametrize("lead", [(1,), (3,)])
def test_batched_anchors_equal_broadcast_anchors(lead):
    batch = make_batch()
    batched = batch.clone()
    batched["plan", "anchor"] = batch["plan", "anchor"].expand(*lead, -1, -1, -1).clone()
    torch.testing.assert_close(OffsetWTALoss()(batch), OffsetWTALoss()(batched))


def test_mismatched_candidate_count_names_the_key():
    batch = make_batch()
    batch["plan", "anchor"] = batch["plan", "anchor"][:-1]
    with pytest.raises(ValueError, match=r"plan\.anchor.*K=6.*got \[5, 8, 3\]"):
        OffsetWTALoss()(batch)


def test_unknown_winner_rule_raises():
    with pytest.raises(ValueError, match="winner"):
        OffsetWTALoss(winner="closest")
