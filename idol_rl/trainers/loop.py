"""The step bookkeeping the training loops share (``pretrain``, ``finetune``).

Each loop keeps what is its own (where a batch comes from, what runs after a step: an EMA,
the buffer's priorities, the collector's weights, val checks) and hands the rest to these:
:func:`optimizer_step` (one update from a TensorDict of ``loss_*`` terms), :class:`StepLog`
(the per-step history, the progress bar's running averages and the logger's scalars) and
:func:`restore_training` (a resumed run's weights, optimiser, schedule, step and history), as
TorchRL's sota-implementations keep one ``update(batch)`` beside their loop.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from idol_rl.objectives import total_loss
from idol_rl.trainers.common import Throughput, log_scalars, reapply_hyperparameters


def optimizer_step(losses: TensorDictBase, opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LRScheduler,
                   params: Iterable[torch.nn.Parameter], *, grad_clip: float,
                   reduce_gradients: Callable[[], None] | None = None) -> torch.Tensor:
    """One update: the sum of the ``loss_*`` entries of ``losses``, its gradients, then
    ``reduce_gradients()`` (the ranks' average under DDP), the global norm of the gradients of
    ``params`` clipped to ``grad_clip`` (0: not clipped; parameters without a gradient take no
    part), the optimiser's step and the schedule's. Returns the summed loss."""
    total = total_loss(losses)
    opt.zero_grad(set_to_none=True)
    total.backward()
    if reduce_gradients is not None:
        reduce_gradients()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_([p for p in params if p.requires_grad], grad_clip)
    opt.step()
    sched.step()
    return total


def restore_training(state: dict, model: torch.nn.Module, opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LambdaLR,
                     *, resume_changes: bool, weights: str = "model") -> tuple[int, list[dict[str, float]]]:
    """A checkpoint's training state put back: the weights ``state[weights]`` (strict), the
    optimiser's and the schedule's states, then, with ``resume_changes``, the hyper-parameters
    of the optimiser as built now (the configuration's accepted changes; the same values: no
    change). Returns the step and the loss history to continue from. The RNG state is the
    caller's to restore, after whatever else it loads."""
    fresh = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
    model.load_state_dict(state[weights], strict=True)
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    if resume_changes:
        reapply_hyperparameters(opt, sched, fresh)
    return int(state["step"]), list(state.get("history", []))


def scalar_diagnostics(losses: TensorDictBase) -> dict[str, float]:
    """The loss terms' scalar side outputs (e.g. ``group_selection_selected_score``): every
    floating-point entry of one element that is neither a ``loss_*`` nor an ``unweighted_*`` term."""
    return {k: float(v) for k, v in losses.items() if not k.startswith(("loss_", "unweighted_"))
            and v.numel() == 1 and v.is_floating_point()}


class StepLog:
    """The record of a training loop's steps.

    Each :meth:`record` appends the step's ``loss_*`` terms and ``loss_total`` to ``history``
    (the list a loop writes to ``losses.json`` and its checkpoint, so it is kept whole across
    resumes), shows their running averages (0.9 / 0.1) on the progress bar, and every
    ``log_every`` steps and at the last one sends to ``logger`` (``None``: nothing) the terms,
    the losses' scalar diagnostics, the learning rate of the first group, the samples per second
    since the last log and any ``scalars`` given, under ``train/``.
    """

    def __init__(self, history: list[dict[str, float]], *, steps: int, start: int, logger, log_every: int,
                 sched: torch.optim.lr_scheduler.LRScheduler, progress: bool, desc: str):
        self.history, self.steps, self.logger, self.log_every, self.sched = history, steps, logger, log_every, sched
        self.running: dict[str, float] = {}
        self.meter = Throughput()
        self.bar = tqdm(total=steps, initial=start, disable=not progress, desc=desc)

    def record(self, step: int, losses: TensorDictBase, total: torch.Tensor, samples: int,
               scalars: Callable[[], dict[str, float]] | None = None) -> dict[str, float]:
        """The record of step ``step`` (counted from 1), whose batch held ``samples`` scenes;
        ``scalars()`` is called only when the step is logged. Returns the step's terms."""
        self.meter.add(samples)
        terms = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")}
        terms["loss_total"] = float(total.detach())
        self.history.append(terms)
        for k, v in terms.items():
            self.running[k] = v if k not in self.running else 0.9 * self.running[k] + 0.1 * v
        self.bar.update()
        self.bar.set_postfix({k.removeprefix("loss_"): f"{v:.3f}" for k, v in self.running.items()})
        if step % self.log_every == 0 or step == self.steps:
            log_scalars(self.logger, {**{f"train/{k}": v for k, v in terms.items()},
                                      **{f"train/{k}": v for k, v in scalar_diagnostics(losses).items()},
                                      "train/lr": self.sched.get_last_lr()[0], "train/scenes_per_s": self.meter.read(),
                                      **{f"train/{k}": v for k, v in (scalars() if scalars is not None else {}).items()}}, step)
        return terms

    def close(self) -> None:
        self.bar.close()
