"""The shared step bookkeeping of the training loops (idol_rl/trainers/loop.py)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from idol_rl.trainers.common import make_optimizer
from idol_rl.trainers.loop import StepLog, optimizer_step, restore_training, scalar_diagnostics


class RecordingLogger:
    def __init__(self):
        self.rows: list[tuple[str, float, int]] = []

    def log_scalar(self, name, value, step):
        self.rows.append((name, value, step))


def _model_and_optimizer(lr=0.1):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    frozen = torch.nn.Linear(3, 1)
    frozen.requires_grad_(False)
    opt = torch.optim.SGD(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    return model, frozen, opt, sched


def _losses(model, x):
    out = model(x)
    return TensorDict({"loss_a": out.pow(2).mean(), "loss_b": 0.5 * out.abs().mean(), "unweighted_a": out.pow(2).mean().detach(),
                       "gain": torch.tensor(0.25), "count": torch.tensor(3)}, batch_size=[])


def test_optimizer_step_is_the_hand_written_update_with_clipping_and_gradient_reduction():
    x = torch.randn(4, 3)
    model, frozen, opt, sched = _model_and_optimizer()
    reference = torch.nn.Linear(3, 2)
    reference.load_state_dict(model.state_dict())
    ref_opt = torch.optim.SGD(reference.parameters(), lr=0.1)

    calls = []

    def halve():  # stands in for the ranks' average: it runs after backward, before the clipping
        calls.append([p.grad.clone() for p in model.parameters()])
        for p in model.parameters():
            p.grad.mul_(0.5)

    losses = _losses(model, x)
    total = optimizer_step(losses, opt, sched, [*model.parameters(), *frozen.parameters()], grad_clip=0.01, reduce_gradients=halve)
    assert torch.allclose(total, losses["loss_a"] + losses["loss_b"])
    assert len(calls) == 1 and all(g.abs().sum() > 0 for g in calls[0])
    assert frozen.weight.grad is None  # a parameter that does not train takes no part

    ref = _losses(reference, x)
    (ref["loss_a"] + ref["loss_b"]).backward()
    for p in reference.parameters():
        p.grad.mul_(0.5)
    torch.nn.utils.clip_grad_norm_(reference.parameters(), 0.01)
    ref_opt.step()
    for a, b in zip(model.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_optimizer_step_without_clipping_steps_the_schedule():
    model, *_ = _model_and_optimizer()
    opt, sched = make_optimizer(model, OmegaConf.create({"lr": 0.1, "weight_decay": 0.0, "warmup_steps": 2, "min_lr_ratio": 0.1}), 10)
    assert sched.get_last_lr()[0] == pytest.approx(0.05)  # warm-up: step 0 at half the lr
    lrs = []
    for _ in range(3):
        before = [p.detach().clone() for p in model.parameters()]
        optimizer_step(_losses(model, torch.randn(4, 3)), opt, sched, model.parameters(), grad_clip=0.0)
        assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
        lrs.append(sched.get_last_lr()[0])
    assert lrs == pytest.approx([0.1, 0.1, 0.1 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 8)))])


def test_scalar_diagnostics_keep_the_float_side_outputs_only():
    model, *_ = _model_and_optimizer()
    assert scalar_diagnostics(_losses(model, torch.randn(4, 3))) == {"gain": 0.25}


def test_step_log_records_every_step_and_logs_every_log_every_and_the_last():
    model, _, _, sched = _model_and_optimizer()
    history = [{"loss_a": 9.0, "loss_b": 9.0, "loss_total": 18.0}]  # a resumed run's first step
    logger = RecordingLogger()
    asked = []
    log = StepLog(history, steps=5, start=1, logger=logger, log_every=2, sched=sched, progress=False, desc="test")
    for step in range(2, 6):
        losses = _losses(model, torch.randn(4, 3))
        total = losses["loss_a"] + losses["loss_b"]
        terms = log.record(step, losses, total, 4, scalars=lambda s=step: asked.append(s) or {"buffer_rows": 7})
        assert terms == {"loss_a": losses["loss_a"].item(), "loss_b": losses["loss_b"].item(), "loss_total": total.item()}
    log.close()
    assert len(history) == 5 and history[-1] == terms
    assert asked == [2, 4, 5]  # the scalars are computed only for the steps logged
    logged = {step: {name for name, _, s in logger.rows if s == step} for _, _, step in logger.rows}
    assert sorted(logged) == [2, 4, 5]
    assert logged[5] == {"train/loss_a", "train/loss_b", "train/loss_total", "train/gain", "train/lr", "train/scenes_per_s",
                         "train/buffer_rows"}
    assert "train/unweighted_a" not in logged[5] and "train/count" not in logged[5]


def test_step_log_running_average_and_no_logger():
    model, _, _, sched = _model_and_optimizer()
    history: list = []
    log = StepLog(history, steps=3, start=0, logger=None, log_every=1, sched=sched, progress=False, desc="test")
    values = []
    for step in range(1, 4):
        losses = _losses(model, torch.randn(4, 3))
        values.append(float(losses["loss_a"] + losses["loss_b"]))
        log.record(step, losses, losses["loss_a"] + losses["loss_b"], 4)
    log.close()
    expected = values[0]
    for v in values[1:]:
        expected = 0.9 * expected + 0.1 * v
    assert log.running["loss_total"] == pytest.approx(expected)
    assert [h["loss_total"] for h in history] == pytest.approx(values)


def test_restore_training_continues_as_if_uninterrupted_and_applies_accepted_changes():
    cfg = OmegaConf.create({"lr": 0.1, "weight_decay": 0.01, "warmup_steps": 1, "min_lr_ratio": 0.1})
    x = torch.randn(4, 3)

    def fresh(lr=0.1):
        torch.manual_seed(0)
        model = torch.nn.Linear(3, 2)
        return (model, *make_optimizer(model, OmegaConf.merge(cfg, {"lr": lr}), 6))

    model, opt, sched = fresh()
    for _ in range(3):
        optimizer_step(_losses(model, x), opt, sched, model.parameters(), grad_clip=0.0)
    # a copy, as a checkpoint on disk is: the optimiser's state tensors change in place at each step
    state = copy.deepcopy({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                           "step": 3, "history": [{"loss_total": 1.0}]})
    for _ in range(3):
        optimizer_step(_losses(model, x), opt, sched, model.parameters(), grad_clip=0.0)

    again, opt2, sched2 = fresh()
    step, history = restore_training(state, again, opt2, sched2, resume_changes=False)
    assert step == 3 and history == [{"loss_total": 1.0}] and history is not state["history"]
    for _ in range(3):
        optimizer_step(_losses(again, x), opt2, sched2, again.parameters(), grad_clip=0.0)
    for a, b in zip(model.parameters(), again.parameters(), strict=True):
        assert torch.equal(a, b)

    # resume_changes: the optimiser as built now (lr 0.2) replaces the checkpoint's hyper-parameters
    changed, opt3, sched3 = fresh(lr=0.2)
    restore_training({**state, "last": state["model"]}, changed, opt3, sched3, resume_changes=True, weights="last")
    assert opt3.param_groups[0]["initial_lr"] == pytest.approx(0.2)
    assert opt3.param_groups[0]["lr"] == sched3.get_last_lr()[0] == pytest.approx(0.2 * sched3.lr_lambdas[0](3))
    unchanged, opt4, sched4 = fresh(lr=0.2)
    restore_training(state, unchanged, opt4, sched4, resume_changes=False)  # the checkpoint's lr stays
    assert opt4.param_groups[0]["lr"] == pytest.approx(0.1 * sched4.lr_lambdas[0](3))
