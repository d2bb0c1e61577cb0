"""Reward fine-tuning: BatchNorm statistics frozen, parameter groups, every fine-tuning term end to end on a tiny world."""

from __future__ import annotations

import json

import pytest
import torch
from omegaconf import OmegaConf

from idol_rl.cli import main
from idol_rl.trainers.finetune import freeze_batchnorm, parameter_groups
from tests.modules.helpers import build, make_obs
from tests.trainers.test_pretrain import FINETUNE

BN_STATS = ("running_mean", "running_var")


def _stats(planner) -> dict[str, torch.Tensor]:
    return {n: b.clone() for n, b in planner.named_buffers() if n.endswith(BN_STATS)}


@pytest.mark.parametrize("frozen", [True, False])
def test_batchnorm_running_statistics_stay_frozen_while_the_weights_train(frozen):
    torch.set_num_threads(1)
    planner = build()
    before, weights = _stats(planner), {n: p.detach().clone() for n, p in planner.named_parameters()}
    assert before, "the backbone has BatchNorm layers"
    opt = torch.optim.AdamW(planner.parameters(), lr=1e-3)
    for step in range(3):
        planner.train()
        if frozen:
            assert freeze_batchnorm(planner) == len(before) // 2
        out = planner(make_obs(planner.config, 2, seed=step))
        loss = out["plan", "offset"].square().mean() + out["plan", "score"].logsumexp(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = _stats(planner)
    changed = [n for n in before if not torch.equal(before[n], after[n])]
    assert (changed == []) if frozen else len(changed) == len(before)
    backbone_bn = [n for n, p in planner.named_parameters() if "bn" in n and n.startswith("backbone")]
    assert backbone_bn and any(not torch.equal(weights[n], dict(planner.named_parameters())[n]) for n in backbone_bn)


def test_parameter_groups_freeze_at_lr_zero():
    planner = build()
    groups = parameter_groups(planner, OmegaConf.create({"lr": 0.0, "offset_lr": 1e-3, "selection_lr": 1e-2}))
    assert [(g["name"], g["lr"]) for g in groups] == [("selection", 1e-2), ("offset", 1e-3)]
    trainable = [n for n, p in planner.named_parameters() if p.requires_grad]
    assert {n.split(".")[0] for n in trainable} == {"selection", "planning"}
    assert all(n.startswith(("selection.", "planning.offset_head.")) for n in trainable)
    with pytest.raises(ValueError, match="nothing would train"):
        parameter_groups(build(), OmegaConf.create({"lr": 0.0, "offset_lr": 0.0, "selection_lr": 0.0}))


def test_finetune_with_every_reward_term(pretrained, tmp_path):
    ft = tmp_path / "ft"
    terms = ["loss.weights.group_offset=1.0", "loss.weights.group_selection=1.0", "loss.weights.ref=0.5",
             "loss.group_offset.clip_epsilon=0.2", "collector.exploration.samples=2", "collector.exploration.top_m=4",
             "train.selection_lr=0.05", "train.offset_lr=1e-3"]
    assert main(["finetune", f"checkpoint={pretrained}", f"run_dir={ft}", "collector.workers=0", *FINETUNE, *terms]) == 0
    report = json.loads((ft / "report.json").read_text())
    assert {"idol (pretrained)", "idol (fine-tuned)"} <= set(report)
    moved = json.loads((ft / "weight_change.json").read_text())
    assert moved["batchnorm_running_stats_max"] == 0.0 and moved["selection_max"] > 0 and moved["max"] >= moved["mean"] > 0
    pre = torch.load(pretrained / "checkpoint.pt", weights_only=True)["model"]
    post = torch.load(ft / "checkpoint.pt", weights_only=True)["model"]
    for name in pre:
        if name.endswith(BN_STATS):
            assert torch.equal(pre[name], post[name]), name
    logged = {p.stem for p in (ft / "csv").rglob("*.csv")}
    assert {"loss_group_offset", "loss_group_selection", "loss_ref_kl", "loss_ref_bc", "max"} <= logged, logged
    # exploration off with the offset term on is refused with the key to change
    assert main(["finetune", f"checkpoint={pretrained}", f"run_dir={tmp_path / 'bad'}", *FINETUNE,
                 "loss.weights.group_offset=1.0", "collector.exploration.samples=0"]) == 1
