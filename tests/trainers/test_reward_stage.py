"""The reward stage of pretraining: the reward model alone on the frozen trunk's outputs."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from idol_rl.objectives import SimRewardLoss
from idol_rl.trainers.reward_stage import reward_inputs, train_reward_stage
from tests.modules.helpers import build, make_obs

N = 6


def labelled(planner) -> TensorDict:
    """Metric-cache rows [N] of the planner's anchors (in shuffled order, as a buffer holds them):
    scene-dependent labels the heads can fit."""
    k = planner.anchors.shape[0]
    gen = torch.Generator().manual_seed(1)
    labels = {m: (torch.rand(N, k, generator=gen) > 0.5).float() for m in planner.metrics}
    order = torch.randperm(N, generator=gen)
    rows = TensorDict({"scene_index": torch.arange(N),
                       "candidates": {**labels, "label_valid": torch.ones(N, k, dtype=torch.bool),
                                      "trajectory": planner.anchors.expand(N, *planner.anchors.shape).clone()}}, batch_size=[N])
    return rows[order]


def cfg(**stage):
    return OmegaConf.create({"reward_stage": {"steps": 30, "lr": 3e-3, "batch_size": 4, **stage},
                             "train": {"weight_decay": 1e-4, "grad_clip": 1.0},
                             "loss": {"weights": {"sim": 1.0},
                                      "sim": {"candidates": "anchor", "metrics": "v1", "metric_weights": None, "match_atol": 1e-3}}})


def sim_loss(planner, obs, rows) -> float:
    planner.eval()
    with torch.no_grad():
        out = planner(obs.clone())
    rows = rows[rows["scene_index"].argsort()]
    td = TensorDict({"candidates": rows["candidates"].to_tensordict()}, batch_size=[])
    td.set(("plan", "anchor"), planner.anchors[None])
    for m in planner.metrics:
        td.set(("plan", "metric_logit", m), out["plan", "metric_logit", m])
    loss = SimRewardLoss(candidates="anchor")
    return float(loss(td)["loss_sim"])


def test_reward_inputs_reproduce_the_planners_own_head_outputs():
    planner = build(overrides=["reward.path_features=semantic"]).eval()
    obs = make_obs(planner.config, N)
    inputs = reward_inputs(planner, obs, None, batch_size=4)  # two batches, the last one short
    assert inputs.batch_size == torch.Size([N])
    with torch.no_grad():
        want = planner(obs.clone())
        got = planner.reward(inputs.clone())
    for m in planner.metrics:
        torch.testing.assert_close(got["plan", "metric_logit", m], want["plan", "metric_logit", m])


def test_stage_fits_the_labels_moves_only_the_reward_model_and_is_deterministic():
    planner = build(overrides=["reward.path_features=semantic"])
    obs, rows = make_obs(planner.config, N), labelled(planner)
    before = {k: v.clone() for k, v in planner.state_dict().items()}
    loss0 = sim_loss(planner, obs, rows)
    history = train_reward_stage(planner, obs, None, rows, cfg(), seed=0)
    assert len(history) == 30 and all(torch.isfinite(torch.tensor(h["loss_reward_stage"])) for h in history)
    assert sim_loss(planner, obs, rows) < loss0 - 0.05
    after = planner.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("reward.") for k in changed), sorted(changed)[:5]
    assert not any("running_" in k for k in changed)  # BatchNorm statistics frozen
    twin = build(overrides=["reward.path_features=semantic"])
    train_reward_stage(twin, obs, None, rows, cfg(), seed=0)
    for k, v in twin.state_dict().items():
        assert torch.equal(v, after[k]), k


def test_zero_steps_is_a_no_op_and_bad_settings_are_named():
    planner = build()
    obs, rows = make_obs(planner.config, N), labelled(planner)
    before = {k: v.clone() for k, v in planner.state_dict().items()}
    assert train_reward_stage(planner, obs, None, rows, cfg(steps=0), seed=0) == []
    assert all(torch.equal(v, planner.state_dict()[k]) for k, v in before.items())
    with pytest.raises(ValueError, match="lr"):
        train_reward_stage(planner, obs, None, rows, cfg(lr=0.0), seed=0)
    no_sim = cfg()
    no_sim.loss.weights.sim = 0.0
    with pytest.raises(ValueError, match="loss.weights.sim"):
        train_reward_stage(planner, obs, None, rows, no_sim, seed=0)
    with pytest.raises(ValueError, match="one each"):
        train_reward_stage(planner, obs, None, rows[:4], cfg(), seed=0)
