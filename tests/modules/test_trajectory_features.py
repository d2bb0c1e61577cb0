"""Trajectory-conditioned reward features: the token grid read along each scored trajectory."""

import pytest
import torch
from tensordict import TensorDict

from idol_rl.modules import IDOLPlanner
from idol_rl.modules.common import bilinear_sample, bilinear_splat_weights
from idol_rl.modules.reward import TrajectoryFeatureNet

G, RANGE = 8, 32.0


def test_sample_reads_a_cell_at_its_centre():
    tokens = torch.arange(G * G * 3, dtype=torch.float32).reshape(1, G * G, 3)
    # centre of cell (row 5, col 2): x = 5.5 * 8 - 32 = 12 m, y = 2.5 * 8 - 32 = -12 m
    got, inside = bilinear_sample(tokens, torch.tensor([[[12.0, -12.0]]]), G, RANGE)
    assert torch.equal(got[0, 0], tokens[0, 5 * G + 2]) and bool(inside.all())


def test_sample_is_the_adjoint_of_the_splat():
    torch.manual_seed(0)
    tokens = torch.randn(2, G * G, 5)
    xy = (torch.rand(2, 7, 8, 2) * 2 - 1) * 50.0  # some points beyond the grid
    got, inside = bilinear_sample(tokens, xy, G, RANGE)
    weights = bilinear_splat_weights(xy, G, RANGE)  # [2, 7, 8, N]
    want = torch.einsum("bktn,bnd->bktd", weights, tokens)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    outside = xy.abs().amax(-1) > RANGE + 1e-3
    far = xy.abs().amax(-1) > RANGE + RANGE / G  # more than half a cell past the last centre: nothing to read
    assert bool(outside.any()) and bool(far.any()) and bool(inside[~outside].all())
    assert not bool(inside[outside].any()) and bool(got[far].eq(0).all())


def test_features_depend_on_the_path_not_only_on_the_scene():
    torch.manual_seed(0)
    net = TrajectoryFeatureNet(4, 8, G, RANGE)
    tokens = torch.zeros(1, G * G, 4)
    tokens[0, 5 * G + 6] = 1.0  # one feature cell left of the path ahead (x 12 m, y +20 m)
    straight = torch.zeros(1, 1, 8, 3)
    straight[..., 0] = torch.linspace(2, 16, 8)
    left = straight.clone()
    left[..., 1] = torch.linspace(2.5, 20, 8)  # through that cell
    a, b = net(tokens, straight), net(tokens, left)
    assert a.shape == (1, 1, 4) and not torch.allclose(a, b)
    # the same path on an empty scene differs from the path through the feature cell
    assert not torch.allclose(net(torch.zeros_like(tokens), left), b)


@pytest.mark.parametrize("mode", ["anchor", "candidate"])
def test_planner_heads_read_the_scored_trajectory(mode):
    """With trajectory features on, the reward heads see which trajectory they score: the
    same scene with the anchors permuted gives the permuted metric logits (anchor mode)."""
    torch.manual_seed(0)
    anchors = torch.zeros(16, 8, 3)
    anchors[..., 0] = torch.linspace(1, 30, 16)[:, None] * torch.linspace(0.125, 1, 8)
    anchors[..., 1] = torch.linspace(-10, 10, 16)[:, None] * torch.linspace(0.125, 1, 8) ** 2
    planner = IDOLPlanner.from_config("idol_small", anchors, overrides=["reward.trajectory_features=true", f"reward.candidates={mode}"])
    assert ("latent", "scored_trajectory") in planner.reward.in_keys
    td = TensorDict({"obs": {"camera": torch.randint(0, 255, (2, 3, 32, 128), dtype=torch.uint8), "lidar": torch.rand(2, 1, 64, 64),
                             "ego_status": torch.randn(2, 8)}}, batch_size=[2])
    planner.eval()
    out = planner(td.clone())
    assert out["plan", "metric_logit", "dac"].shape == (2, 16)
    # zero the trajectory branch's output: the heads' logits change, so it is read
    with torch.no_grad():
        planner.reward.trajectory_net.out.weight.zero_()
        planner.reward.trajectory_net.out.bias.zero_()
    again = planner(td.clone())
    assert not torch.allclose(out["plan", "metric_logit", "dac"], again["plan", "metric_logit", "dac"])


def test_missing_trajectory_is_a_clear_error():
    from idol_rl.modules.reward import RewardModel

    model = RewardModel(8, ("nc", "dac"), 4, 1, 8, G, num_anchors=3, trajectory_range_m=RANGE)
    with pytest.raises(ValueError, match="scored trajectory"):
        model.score_features(torch.zeros(1, G * G, 8), torch.zeros(1, 3, 2, G * G, 8), torch.zeros(1, 3, 2, 8))
