"""RewardModel.init_prior: heads start at the per-anchor label prior; an untrained planner selects by it."""

from __future__ import annotations

import pytest
import torch

from tests.modules.helpers import build, make_obs


def test_untrained_heads_start_at_the_prior_and_select_by_it():
    planner = build("idol_small", seed=2).eval()
    k = planner.anchors.shape[0]
    gen = torch.Generator().manual_seed(0)
    means = {m: torch.rand(k, generator=gen) * 0.98 + 0.01 for m in planner.metrics}
    means["dac"][5] = 0.999  # anchor 5: on-road on (nearly) every training scene ...
    means["dac"][3] = 0.001  # ... anchor 3: off-road on nearly every one
    imitation = torch.softmax(torch.randn(k, generator=gen), 0)
    planner.reward.init_prior(means, imitation)
    out = planner(make_obs(planner.config, 3))
    for m in planner.metrics:  # the same prior for every scene, whatever the inputs
        torch.testing.assert_close(torch.sigmoid(out["plan", "metric_logit", m]), means[m].clamp(1e-3, 1 - 1e-3).expand(3, k))
    torch.testing.assert_close(torch.softmax(out["plan", "imitation_logit"], -1), imitation.expand(3, k))
    best = planner.score_fusion.fuse(torch.log(imitation)[None], {m: torch.logit(v.clamp(1e-3, 1 - 1e-3))[None] for m, v in means.items()})
    assert (out["plan", "score"].argmax(-1) == best.argmax(-1)).all()
    assert (out["plan", "score"].argmax(-1) != 3).all()
    # the prior is a parameter: it is trained and saved with the model
    assert "reward.anchor_prior" in planner.state_dict()


def test_prior_without_zeroing_keeps_the_heads_and_checks_shapes():
    planner = build("idol_small", seed=2).eval()
    k = planner.anchors.shape[0]
    before = planner.reward.metric_heads["nc"][-1].weight.clone()
    planner.reward.init_prior({m: torch.full((k,), 0.5) for m in planner.metrics}, None, zero_output=False)
    assert torch.equal(planner.reward.metric_heads["nc"][-1].weight, before)
    assert torch.equal(planner.reward.anchor_prior[0], torch.zeros(k))  # no imitation prior given
    with pytest.raises(ValueError, match=r"metric_means\['nc'\]: expected shape \[16\]"):
        planner.reward.init_prior({m: torch.full((k + 1,), 0.5) for m in planner.metrics})
    with pytest.raises(ValueError, match="lacks"):
        planner.reward.init_prior({"nc": torch.full((k,), 0.5)})
