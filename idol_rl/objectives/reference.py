"""L_ref: stay near the pretrained planner (KL of the selection, BC of the offsets)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.data.keys import PLAN_STEPS
from idol_rl.objectives.common import POSE_DIM, IDOLLossModule, InputReader, Reduction, check_options, masked_mean

NORMS: tuple[str, ...] = ("l1", "l2")


class ReferenceLoss(IDOLLossModule):
    """Trust region of reward fine-tuning: the pretrained planner (a frozen copy) as anchor.

    Two parts, each with its coefficient (a part of coefficient 0 is not computed and its
    keys are not read):

    * ``loss_ref_kl``: ``KL(pi_ref || pi)`` of the selection distributions,
      ``pi = softmax(("plan", "score") / temperature)`` of the planner being trained and
      ``pi_ref`` the same of the pretrained planner's score ``("reference", "score")``
      (detached) on the same scene.
    * ``loss_ref_bc``: behaviour cloning of the offsets to the pretrained ones, the mean over
      the K candidates and 24 values of ``|offset - reference offset|`` (``norm="l1"``, m / rad)
      or its square (``"l2"``). ReCogDrive's reward hacking of EP (the last waypoint reversing)
      stopped when the behaviour-cloning weight was raised.

    Keyword Args:
        kl_coef (float): coefficient of the KL part, >= 0 (default 1.0).
        bc_coef (float): coefficient of the offset part, >= 0 (default 1.0).
        temperature (float): softmax temperature of both selection distributions, > 0 (default 1.0).
        norm (str): ``"l1"`` (default) or ``"l2"`` for the offsets.
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes.

    Output entries: ``loss_ref_kl`` and / or ``loss_ref_bc`` (coefficient included);
    diagnostic ``ref_selection_changed`` (fraction of scenes whose arg-max differs from the
    pretrained planner's; with the KL part).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import ReferenceLoss
        >>> B, K = 2, 4
        >>> reference = {"score": torch.randn(B, K), "offset": torch.zeros(B, K, 8, 3)}
        >>> data = TensorDict({
        ...     "plan": {"score": reference["score"].clone().requires_grad_(True), "offset": torch.ones(B, K, 8, 3)},
        ...     "reference": reference,
        ... }, batch_size=[])
        >>> out = ReferenceLoss()(data)
        >>> abs(out["loss_ref_kl"].item()) < 1e-6, out["loss_ref_bc"].item()  # same selection, offsets 1 apart
        (True, 1.0)
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            score: the planner's selection score per candidate, ``[B, K]``.
            reference_score: the pretrained planner's score on the same scenes, ``[B, K]`` (detached).
            offset: predicted offset per candidate, ``[B, K, 8, 3]``.
            reference_offset: the pretrained planner's offsets, ``[B, K, 8, 3]`` (detached).
        """

        score: NestedKey = ("plan", "score")
        reference_score: NestedKey = ("reference", "score")
        offset: NestedKey = ("plan", "offset")
        reference_offset: NestedKey = ("reference", "offset")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        kl_coef: float = 1.0,
        bc_coef: float = 1.0,
        temperature: float = 1.0,
        norm: Literal["l1", "l2"] = "l1",
        reduction: Reduction | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        for name, value in (("kl_coef", kl_coef), ("bc_coef", bc_coef)):
            if not float(value) >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if not float(temperature) > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        check_options("norm", norm, NORMS)
        if float(kl_coef) == 0 and float(bc_coef) == 0:
            raise ValueError("kl_coef and bc_coef are both 0: disable the term by its weight in IDOLLoss instead")
        self.kl_coef, self.bc_coef, self.temperature, self.norm = float(kl_coef), float(bc_coef), float(temperature), norm
        self.out_keys = (["loss_ref_kl", "ref_selection_changed"] if self.kl_coef > 0 else []) + (
            ["loss_ref_bc"] if self.bc_coef > 0 else [])

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return ([k.score, k.reference_score] if self.kl_coef > 0 else []) + (
            [k.offset, k.reference_offset] if self.bc_coef > 0 else [])

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        out: dict[str, torch.Tensor] = {}
        if self.kl_coef > 0:
            score = read.get(k.score, ("B", "K"))  # [B, K]
            reference = read.get(k.reference_score, ("B", "K")).detach()
            log_pi = (score / self.temperature).log_softmax(-1)
            log_ref = (reference / self.temperature).log_softmax(-1)
            kl = (log_ref.exp() * (log_ref - log_pi)).sum(-1)  # [B]
            out["loss_ref_kl"] = self.kl_coef * self.reduce_scenes(kl)
            out["ref_selection_changed"] = masked_mean((score.detach().argmax(-1) != reference.argmax(-1)).float())
        if self.bc_coef > 0:
            offset = read.get(k.offset, ("B", "K", PLAN_STEPS, POSE_DIM))  # [B, K, 8, 3]
            reference = read.get(k.reference_offset, ("B", "K", PLAN_STEPS, POSE_DIM)).detach()
            gap = (offset - reference).abs() if self.norm == "l1" else (offset - reference).square()
            out["loss_ref_bc"] = self.bc_coef * self.reduce_scenes(gap.mean(dim=(1, 2, 3)))
        return TensorDict(out, batch_size=[])
