"""L_im and L_off-im: soft-target cross-entropy of a per-candidate score against the expert."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.data.keys import PLAN_STEPS
from idol_rl.objectives.common import (
    POSE_DIM,
    IDOLLossModule,
    InputReader,
    Reduction,
    check_options,
    flat_distance,
    masked_mean,
    soft_cross_entropy,
)

CANDIDATE_SOURCES: tuple[str, ...] = ("anchor", "candidate")


class ImitationRewardLoss(IDOLLossModule):
    """Imitation reward, L_im (MODEL_AND_LOSSES.md, "Objective").

    The target over the K candidates is ``q_k = softmax_k(-d_k / tau)``, with ``d_k`` the
    Euclidean distance of candidate k to the expert as flattened 24-D vectors (squared or
    not); the loss is the soft-target cross-entropy ``-sum_k q_k log softmax(logit)_k``.
    WoTE's form is ``squared=False, tau=1``; Hydra-MDP's ``squared=True, tau=0.5``.
    The minimum over the logits is the entropy of ``q`` (reported as ``<name>_kl`` = CE - H).

    Keyword Args:
        tau (float): temperature of the target, > 0 (default 1.0; m or m^2 like ``d``).
        squared (bool): use ``d_k^2`` instead of ``d_k`` (default False).
        candidates (str): which trajectories the logits score, i.e. what ``d_k`` is measured
            on: ``"anchor"`` (default; the frozen vocabulary ``("plan", "anchor")``) or
            ``"candidate"`` (the planner's own candidates anchor + offset, ``("plan", "trajectory")``,
            detached). The names match the planner's ``reward_candidates``.
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes.

    Output entries: ``loss_im``; diagnostics ``im_accuracy`` (fraction of scenes whose
    arg-max logit is the candidate nearest the expert) and ``im_kl`` (CE minus the target
    entropy, >= 0).

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import ImitationRewardLoss
        >>> B, K = 2, 16
        >>> data = TensorDict({
        ...     "plan": {"anchor": torch.randn(K, 8, 3),
        ...              "imitation_logit": torch.zeros(B, K, requires_grad=True)},
        ...     "expert": {"trajectory": torch.randn(B, 8, 3)},
        ... }, batch_size=[])
        >>> out = ImitationRewardLoss()(data)
        >>> math.isclose(out["loss_im"].item(), math.log(K), rel_tol=1e-6)  # uniform prediction
        True
        >>> out["loss_im"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            imitation_logit: imitation logit per candidate, ``[B, K]``.
            anchor: the anchor vocabulary, ``[K, 8, 3]``, ``[1, K, 8, 3]`` or ``[B, K, 8, 3]`` (``candidates="anchor"``).
            trajectory: the planner's candidates, ``[B, K, 8, 3]`` (``candidates="candidate"``).
            expert_trajectory: expert poses, ``[B, 8, 3]``.
        """

        imitation_logit: NestedKey = ("plan", "imitation_logit")
        anchor: NestedKey = ("plan", "anchor")
        trajectory: NestedKey = ("plan", "trajectory")
        expert_trajectory: NestedKey = ("expert", "trajectory")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    #: Which ``_AcceptedKeys`` field holds the logits, and the name of the term.
    _logit_field = "imitation_logit"
    term = "im"

    def __init__(
        self,
        *,
        tau: float = 1.0,
        squared: bool = False,
        candidates: Literal["anchor", "candidate"] = "anchor",
        reduction: Reduction | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        if not float(tau) > 0:
            raise ValueError(f"tau must be > 0, got {tau!r}")
        check_options("candidates", candidates, CANDIDATE_SOURCES)
        self.tau = float(tau)
        self.squared = bool(squared)
        self.candidates = candidates
        self.out_keys = [f"loss_{self.term}", f"{self.term}_accuracy", f"{self.term}_kl"]

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        source = k.anchor if self.candidates == "anchor" else k.trajectory
        return [getattr(k, self._logit_field), source, k.expert_trajectory]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        logits = read.get(getattr(k, self._logit_field), ("B", "K"))  # [B, K]
        if self.candidates == "anchor":
            candidates = read.anchors(k.anchor)  # [B, K, 8, 3]
        else:
            candidates = read.get(k.trajectory, ("B", "K", PLAN_STEPS, POSE_DIM)).detach()  # [B, K, 8, 3]
        expert = read.get(k.expert_trajectory, ("B", PLAN_STEPS, POSE_DIM)).detach()  # [B, 8, 3]
        distance = flat_distance(candidates, expert[:, None], squared=self.squared)  # [B, K]
        log_target = (-distance / self.tau).log_softmax(-1)  # [B, K]
        target = log_target.exp()
        per_scene = soft_cross_entropy(logits, target)  # [B]
        # From the log-softmax, not log(target): far candidates underflow to q = 0.
        entropy = -(target * log_target).sum(-1)  # [B]
        hit = (logits.argmax(-1) == distance.argmin(-1)).float()  # [B]
        return TensorDict(
            {
                f"loss_{self.term}": self.reduce_scenes(per_scene),
                f"{self.term}_accuracy": masked_mean(hit),
                f"{self.term}_kl": masked_mean(per_scene - entropy),
            },
            batch_size=[],
        )


class OffsetImitationLoss(ImitationRewardLoss):
    """Imitation-guided offset supervision, L_off-im (MODEL_AND_LOSSES.md, "Objective").

    The same soft-target cross-entropy as :class:`ImitationRewardLoss`, applied to the
    auxiliary score head on the planning decoder's per-anchor features
    ``("plan", "offset_imitation_logit")``. It guides the offset branch and is never used
    for selection. Same options; output entries ``loss_off_im``, ``off_im_accuracy``,
    ``off_im_kl``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import OffsetImitationLoss
        >>> B, K = 2, 8
        >>> data = TensorDict({
        ...     "plan": {"anchor": torch.randn(K, 8, 3),
        ...              "offset_imitation_logit": torch.randn(B, K, requires_grad=True)},
        ...     "expert": {"trajectory": torch.randn(B, 8, 3)},
        ... }, batch_size=[])
        >>> out = OffsetImitationLoss(tau=0.5, squared=True)(data)  # Hydra-MDP's target
        >>> sorted(out.keys())
        ['loss_off_im', 'off_im_accuracy', 'off_im_kl']
        >>> out["loss_off_im"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            offset_imitation_logit: offset-branch imitation logit per anchor, ``[B, K]``.
            anchor: the anchor vocabulary, ``[K, 8, 3]``, ``[1, K, 8, 3]`` or ``[B, K, 8, 3]`` (``candidates="anchor"``).
            trajectory: the planner's candidates, ``[B, K, 8, 3]`` (``candidates="candidate"``).
            expert_trajectory: expert poses, ``[B, 8, 3]``.
        """

        offset_imitation_logit: NestedKey = ("plan", "offset_imitation_logit")
        anchor: NestedKey = ("plan", "anchor")
        trajectory: NestedKey = ("plan", "trajectory")
        expert_trajectory: NestedKey = ("expert", "trajectory")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    _logit_field = "offset_imitation_logit"
    term = "off_im"
