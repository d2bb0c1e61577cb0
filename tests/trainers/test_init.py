"""Head initialisation from the metric cache (configs/pretrain.yaml ``init``)."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from idol_rl.modules import IDOLPlanner
from idol_rl.trainers.pretrain import init_heads, label_priors
from tests.modules.helpers import arc_anchors, make_obs


def cache_like_rows(anchors: torch.Tensor, n: int = 6) -> TensorDict:
    """Metric-cache rows [N]: anchor candidates, random labels (anchor 2 always off-road), experts near anchor 5."""
    k = anchors.shape[0]
    gen = torch.Generator().manual_seed(0)
    labels = {m: torch.rand(n, k, generator=gen) for m in ("nc", "dac", "ep", "ttc", "comfort")}
    labels["dac"][:, 2] = 0.0
    valid = torch.ones(n, k, dtype=torch.bool)
    valid[0, 4] = False
    labels["nc"][0, 4] = 100.0  # an invalid label is not averaged in
    return TensorDict({"candidates": {**labels, "label_valid": valid, "trajectory": anchors.expand(n, *anchors.shape).clone()},
                       "expert": {"trajectory": anchors[5].expand(n, 8, 3) + 0.1}}, batch_size=[n])


def config(**init):
    base = {"anchor_prior": True, "zero_output": True, "zero_offsets": True, "evidence_prior": False}
    return OmegaConf.create({"init": {**base, **init}, "loss": {"im": {"tau": 1.0, "squared": False}}})


def test_label_priors_are_per_anchor_means_over_valid_labels():
    anchors = arc_anchors(16)
    rows = cache_like_rows(anchors)
    means, imitation = label_priors(rows, ("nc", "dac"), tau=1.0, squared=False)
    torch.testing.assert_close(means["nc"][4], rows["candidates", "nc"][1:, 4].mean())
    torch.testing.assert_close(means["dac"][5:], rows["candidates", "dac"][:, 5:].mean(0))
    assert means["dac"][2] == 0 and imitation.argmax() == 5 and torch.isclose(imitation.sum(), torch.tensor(1.0))


def test_init_heads_untrained_planner_plans_the_prior_best_anchor():
    torch.manual_seed(0)
    planner = IDOLPlanner.from_config("idol_small", anchors=arc_anchors(16)).eval()
    rows = cache_like_rows(planner.anchors)
    init_heads(planner, rows, config())
    out = planner(make_obs(planner.config, 2))
    torch.testing.assert_close(out["plan", "trajectory"], out["plan", "anchor"])  # zero offsets: candidates = anchors
    means, imitation = label_priors(rows, planner.metrics, tau=1.0, squared=False)
    torch.testing.assert_close(torch.sigmoid(out["plan", "metric_logit", "dac"][0]), means["dac"].clamp(1e-3, 1 - 1e-3))
    assert (out["plan", "score"].argmax(-1) != 2).all()  # never the anchor that is off-road on every training scene
    # off: the default initialisation stays
    torch.manual_seed(0)
    plain = IDOLPlanner.from_config("idol_small", anchors=arc_anchors(16))
    reference = {k: v.clone() for k, v in plain.state_dict().items()}
    init_heads(plain, rows, config(anchor_prior=False, zero_output=False, zero_offsets=False))
    assert all(torch.equal(v, reference[k]) for k, v in plain.state_dict().items())
    with pytest.raises(ValueError, match="init.zero_output"):
        init_heads(plain, rows, config(anchor_prior=False))


def test_evidence_prior_learns_where_a_turning_anchor_is_on_the_road():
    """Scenes 0-7: road everywhere; scenes 8-15: road only up to 3 m left of the ego. An
    anchor's DAC label is 1 where its box stays on the road. The plain per-anchor prior
    ranks the anchors alike in every scene; the evidence prior, fitted on the BEV targets,
    reads that left-turning anchors leave the road in scenes 8-15 only."""
    from idol_rl.trainers.pretrain import target_path_evidence

    anchors = arc_anchors(16)
    # path_features semantic by default; the planned poses here (the tracked path: test_path_features.py)
    planner = IDOLPlanner.from_config("idol_small", anchors, overrides=["reward.path_tracking=false"])
    assert planner.config.reward.path_features == "semantic"
    n = 16
    (h, w), (y0, y1) = planner.config.geometry.bev_size, planner.config.geometry.bev_y_range_m
    target = torch.ones(n, h, w, dtype=torch.int64)  # road
    target[8:, :, int((3.0 - y0) / (y1 - y0) * w):] = 0  # background on y > 3 m (the ego box reaches y = +-1.15 m)
    features = TensorDict({"target": {"bev_semantic": target}}, batch_size=[n])
    evidence = target_path_evidence(planner, features)  # [N, K, 3]
    offroad = evidence[..., 0]
    assert bool((offroad[:8] < 0.01).all()) and bool((offroad[8:].amax(-1) > 0.99).all())
    labels = {m: (offroad < 0.5).float() for m in planner.metrics}
    rows = TensorDict({"candidates": {**labels, "label_valid": torch.ones(n, 16, dtype=torch.bool),
                                      "trajectory": anchors.expand(n, *anchors.shape).clone()},
                       "expert": {"trajectory": anchors[0].expand(n, 8, 3).clone()}}, batch_size=[n])
    init_heads(planner, rows, config(evidence_prior=True), features)
    i = planner.metrics.index("dac")
    w = planner.reward.evidence_heads.weight[i]
    assert w[0] < -2.0  # off-road evidence lowers the DAC logit
    logit = planner.reward.anchor_prior[1 + i] + evidence @ w  # [N, K]
    on, off = labels["dac"][8:] > 0.5, labels["dac"][8:] < 0.5
    assert bool(on.any() and off.any())
    assert logit[8:][on].min() > logit[8:][off].max()  # the fitted model separates the scenes the prior cannot
    with pytest.raises(ValueError, match="path_features=semantic"):
        init_heads(IDOLPlanner.from_config("idol_small", anchors, overrides=["reward.path_features=none"]), rows,
                   config(evidence_prior=True), features)
