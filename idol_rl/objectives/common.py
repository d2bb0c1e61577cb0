"""Shared machinery of the idol-rl losses.

Every loss of :mod:`idol_rl.objectives` is a :class:`torchrl.objectives.LossModule` that
reads named TensorDict entries, reduces a *per-scene* loss over the batch of scenes and
returns a TensorDict of ``loss_*`` entries plus detached diagnostics under other names.
This module holds what they share:

* :class:`IDOLLossModule`, the base class: keyword-only ``reduction`` (``"mean"``,
  ``"sum"`` or ``"none"``), the reduction over scenes, ``in_keys`` computed from the
  current ``tensor_keys`` (so :meth:`set_keys` is honoured everywhere).
* :class:`InputReader`, which reads entries and checks them against symbolic shapes, so
  that bad input fails with an error naming the key, the expected and the actual shape.
* trajectory distances on the flattened 24-D (8 poses x (x, y, heading)) vectors, and the
  soft-target cross-entropy shared by the two imitation terms.

Reduction contract: a loss first computes one value per scene, ``[B]``; scenes that hold
nothing to supervise (no valid label, no valid pixel) are *non-contributing*. ``"none"``
returns the ``[B]`` vector with zeros at non-contributing scenes, ``"sum"`` its sum and
``"mean"`` the sum divided by the number of contributing scenes (0 when there is none,
so that a batch without labels gives a zero, gradient-free term rather than NaN).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Literal, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from idol_rl.data.keys import PLAN_STEPS

REDUCTIONS: tuple[str, ...] = ("mean", "sum", "none")
Reduction = Literal["mean", "sum", "none"]

#: Per-pose components: x (m), y (m), heading (rad).
POSE_DIM = 3

Shape = Sequence[int | str]


def key_name(key: NestedKey) -> str:
    """The dotted name of a nested key, as ``idol_rl.data.KeySpec.name`` writes it."""
    return ".".join(key) if isinstance(key, tuple) else str(key)


def join_key(prefix: NestedKey, name: str) -> tuple[str, ...]:
    """``prefix`` + ``name`` as a nested key (used for per-metric keys)."""
    prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
    return (*prefix, name)


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """The sum of the ``loss_*`` entries of a loss output, the quantity to back-propagate."""
    terms = [value for key, value in losses.items() if isinstance(key, str) and key.startswith("loss_")]
    if not terms:
        raise ValueError(f"no loss_* entry in the loss output (entries: {sorted(map(str, losses.keys()))})")
    return torch.stack(torch.broadcast_tensors(*terms)).sum(0)


def _format_shape(shape: Iterable[int | str]) -> str:
    return "[" + ", ".join(str(d) for d in shape) + "]"


class InputReader:
    """Reads entries of one input TensorDict and checks their shapes and dtypes.

    Shapes are symbolic: ints are fixed sizes, strings are symbols (``"B"`` scenes,
    ``"K"`` candidates, ...) bound by the first entry that uses them and checked on every
    later one. Errors name the key, the expected shape (with the bound values) and the
    shape seen.
    """

    def __init__(self, tensordict: TensorDictBase) -> None:
        self.tensordict = tensordict
        self.sizes: dict[str, int] = {}

    def _describe(self, shape: Shape) -> str:
        bound = [f"{s}={self.sizes[s]}" for s in dict.fromkeys(d for d in shape if isinstance(d, str)) if s in self.sizes]
        return _format_shape(shape) + (f" with {', '.join(bound)}" if bound else "")

    def _matches(self, value: torch.Tensor, shape: Shape) -> bool:
        if value.ndim != len(shape):
            return False
        sizes = dict(self.sizes)
        for want, got in zip(shape, value.shape, strict=True):
            if isinstance(want, str):
                if sizes.setdefault(want, got) != got:
                    return False
            elif want != got:
                return False
        return True

    def get(
        self,
        key: NestedKey,
        shape: Shape | Sequence[Shape],
        kind: Literal["float", "int", "bool"] = "float",
    ) -> torch.Tensor:
        """The entry at ``key``, checked against ``shape`` (or one of several shapes)."""
        value = self.tensordict.get(key, default=None)
        if value is None:
            raise KeyError(f"missing input entry '{key_name(key)}' (key {key!r})")
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"'{key_name(key)}': expected a tensor, got {type(value).__name__}")
        shapes = list(shape) if shape and isinstance(shape[0], (tuple, list)) else [shape]
        for candidate in shapes:
            if self._matches(value, candidate):
                for want, got in zip(candidate, value.shape, strict=True):
                    if isinstance(want, str):
                        self.sizes[want] = got
                break
        else:
            expected = " or ".join(self._describe(s) for s in shapes)
            raise ValueError(f"'{key_name(key)}': expected shape {expected}, got {_format_shape(value.shape)}")
        ok = {
            "float": value.is_floating_point(),
            "int": not value.is_floating_point() and not value.is_complex() and value.dtype != torch.bool,
            "bool": value.dtype == torch.bool,
        }[kind]
        if not ok:
            raise TypeError(f"'{key_name(key)}': expected a {kind} tensor, got dtype {value.dtype}")
        return value

    def anchors(self, key: NestedKey) -> torch.Tensor:
        """Anchors ``[K, 8, 3]`` or ``[1, K, 8, 3]`` (one vocabulary for the batch) or ``[B, K, 8, 3]``, detached.

        Returned as ``[B, K, 8, 3]`` (a broadcast view when the vocabulary is shared); ``B``
        must already be bound by an earlier entry.
        """
        shapes = [("K", PLAN_STEPS, POSE_DIM), ("B", "K", PLAN_STEPS, POSE_DIM), (1, "K", PLAN_STEPS, POSE_DIM)]
        value = self.get(key, shapes).detach()
        return value.expand(self.sizes["B"], *value.shape[-3:])


def flat_distance(a: torch.Tensor, b: torch.Tensor, *, squared: bool = False) -> torch.Tensor:
    """Euclidean distance of trajectories as flattened 24-D vectors (8 poses x (x, y, heading)).

    Mixes metres and radians, as WoTE / Hydra-MDP's anchor distances do; the heading is
    not wrapped (plans stay well inside (-pi, pi) in the current rear-axle frame).
    ``a`` and ``b`` broadcast over their leading dimensions: ``[..., 8, 3] -> [...]``.
    """
    sq = (a - b).square().sum(dim=(-2, -1))
    return sq if squared else sq.sqrt()


def soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``-sum_k target_k log softmax(logits)_k`` over the last dimension: ``[..., K] -> [...]``."""
    return -(target * logits.log_softmax(-1)).sum(-1)


def check_options(name: str, value: object, allowed: Iterable[object]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


class IDOLLossModule(LossModule):
    """Base class of the idol-rl losses (see the module docstring for the reduction contract).

    Subclasses define ``_AcceptedKeys``, ``_read_keys()`` (the keys their options make them
    read, from the current ``tensor_keys``) and set ``self.out_keys`` in ``__init__``.
    """

    def __init__(self, *, reduction: Reduction | None = None) -> None:
        reduction = "mean" if reduction is None else reduction
        check_options("reduction", reduction, REDUCTIONS)
        super().__init__()
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: the reward terms are supervised, not bootstrapped.
        pass

    def _read_keys(self) -> list[NestedKey]:
        raise NotImplementedError

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every input entry the loss reads with its current options and keys."""
        return list(dict.fromkeys(self._read_keys()))

    @in_keys.setter
    def in_keys(self, value) -> None:
        raise AttributeError(f"{type(self).__name__}.in_keys follows set_keys(); remap keys with set_keys()")

    def reduce_scenes(self, per_scene: torch.Tensor, contributing: torch.Tensor | None = None) -> torch.Tensor:
        """Reduce a ``[B]`` per-scene loss with ``self.reduction`` (module docstring)."""
        if contributing is not None:
            # Select rather than multiply: a non-contributing scene may hold NaN (0 / 0).
            per_scene = torch.where(contributing, per_scene, torch.zeros_like(per_scene))
        if self.reduction == "none":
            return per_scene
        total = per_scene.sum()
        if self.reduction == "sum":
            return total
        count = per_scene.numel() if contributing is None else contributing.sum().clamp_min(1)
        return total / count


def group_advantage(reward: torch.Tensor, valid: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Group-relative advantages over the last dimension (GRPO): ``(r - mean) / (std + eps)``.

    Mean and population std over the ``valid`` members of each group (``[..., N]`` bool);
    invalid members get advantage 0 (their reward may be NaN). Returns ``(advantage [..., N],
    std [..., 1], count [..., 1])``; a group with fewer than two valid members or a zero std
    carries no signal (its advantages are 0).
    """
    reward = torch.where(valid, reward, torch.zeros_like(reward))
    count = valid.sum(-1, keepdim=True)
    mean = reward.sum(-1, keepdim=True) / count.clamp_min(1)
    centred = torch.where(valid, reward - mean, torch.zeros_like(reward))
    std = (centred.square().sum(-1, keepdim=True) / count.clamp_min(1)).sqrt()
    return centred / (std + eps), std, count


class GroupPolicy(NamedTuple):
    """A softmax policy over a group's candidates scored by group-relative advantages."""

    per_scene: torch.Tensor  #: [B] -sum_k pi_k A_k, the exact expected advantage (with its gradient)
    contributing: torch.Tensor  #: [B] bool: at least two valid candidates and a non-zero reward std
    pi: torch.Tensor  #: [B, K] policy (detached)
    expected: torch.Tensor  #: [B] expected reward sum_k pi_k r_k (detached)
    selected: torch.Tensor  #: [B] reward of the arg-max candidate
    best: torch.Tensor  #: [B] the best valid reward (the oracle)


def group_policy(logits: torch.Tensor, reward: torch.Tensor, valid: torch.Tensor, eps: float) -> GroupPolicy:
    """``pi = softmax(logits)`` over the ``valid`` candidates [B, K] and the loss ``-sum_k pi_k A_k``
    with the group-relative advantages of ``reward`` (:func:`group_advantage`): every candidate
    is scored, so the expectation over the policy is exact (no sampling); its gradient is the
    policy gradient of the expected advantage, bounded below by ``-max_k A_k``."""
    reward = torch.where(valid, reward, torch.zeros_like(reward))  # missing rewards may be NaN
    advantage, std, count = group_advantage(reward, valid, eps)  # [B, K], [B, 1], [B, 1]
    log_pi = masked_log_softmax(logits, valid)  # [B, K]
    pi = log_pi.exp()
    selected = reward.gather(1, log_pi.detach().argmax(-1, keepdim=True)).squeeze(1)
    best = torch.where(valid, reward, torch.full_like(reward, -torch.inf)).amax(-1)
    contributing = (count.squeeze(-1) > 1) & (std.squeeze(-1) > 0)
    return GroupPolicy(-(pi * advantage).sum(-1), contributing, pi.detach(), (pi.detach() * reward).sum(-1), selected, best)


def masked_log_softmax(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``log_softmax`` over the ``valid`` entries of the last dimension (-inf elsewhere; a row
    with no valid entry gives the uniform log-probabilities instead of NaN)."""
    logits = torch.where(valid, logits, torch.full_like(logits, -torch.inf))
    logits = torch.where(valid.any(-1, keepdim=True), logits, torch.zeros_like(logits))
    return logits.log_softmax(-1)


def masked_mean(value: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Detached mean of ``value`` over ``mask`` (0 when the mask is empty): for diagnostics."""
    value = value.detach().float()
    if mask is None:
        return value.mean() if value.numel() else value.new_zeros(())
    mask = mask.expand_as(value)
    return torch.where(mask, value, torch.zeros_like(value)).sum() / mask.sum().clamp_min(1)


def as_plain_dict(config: Mapping | None, where: str) -> dict:
    """A plain ``dict`` from a mapping or an OmegaConf ``DictConfig`` (resolved)."""
    if config is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf
    except ImportError:  # pragma: no cover - omegaconf ships with hydra-core
        DictConfig = ()  # noqa: N806
    if DictConfig and isinstance(config, DictConfig):
        config = OmegaConf.to_container(config, resolve=True)
    if not isinstance(config, Mapping):
        raise TypeError(f"{where}: expected a mapping, got {type(config).__name__}")
    if any(isinstance(key, bool) for key in config):
        raise ValueError(f"{where}: a key is the boolean {sorted(k for k in config if isinstance(k, bool))}; YAML 1.1 reads a bare off / on / no / yes as a boolean: quote the key (\"off\":)")
    return dict(config)
