import torch

from idol_rl.objectives import ImitationRewardLoss, OffsetImitationLoss
from tests.objectives.common import LossContract, make_batch

KEYS = {
    "offset_imitation_logit": ("plan", "offset_imitation_logit"),
    "anchor": ("plan", "anchor"),
    "trajectory": ("plan", "trajectory"),
    "expert_trajectory": ("expert", "trajectory"),
}


class TestOffsetImitationLoss(LossContract):
    loss_cls = OffsetImitationLoss
    default_keys = KEYS
    predicted = (("plan", "offset_imitation_logit"),)


def test_same_soft_target_cross_entropy_as_the_imitation_reward():
    batch = make_batch()
    offset_im = OffsetImitationLoss(tau=0.5, squared=True)(batch)
    im = ImitationRewardLoss(tau=0.5, squared=True)
    im.set_keys(imitation_logit=("plan", "offset_imitation_logit"))
    reference = im(batch)
    pairs = {"loss_off_im": "loss_im", "off_im_accuracy": "im_accuracy", "off_im_kl": "im_kl"}
    for ours, theirs in pairs.items():
        torch.testing.assert_close(offset_im[ours], reference[theirs])


def test_reads_the_offset_branch_head_only():
    assert ("plan", "imitation_logit") not in OffsetImitationLoss().in_keys
    batch = make_batch().exclude(("plan", "imitation_logit"))
    assert set(OffsetImitationLoss()(batch).keys()) == {"loss_off_im", "off_im_accuracy", "off_im_kl"}
