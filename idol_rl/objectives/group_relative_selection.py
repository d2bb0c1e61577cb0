"""L_group_selection: the selection logit trained group-relatively over a scene's candidates."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.objectives.common import (
    IDOLLossModule,
    InputReader,
    Reduction,
    check_options,
    group_policy,
    key_name,
    masked_mean,
)

#: Where the reward of candidate k comes from: its own simulator score, or the mean / best
#: score of the exploration samples drawn around it.
REWARDS: tuple[str, ...] = ("candidate", "sample_mean", "sample_max")


class GroupRelativeSelectionLoss(IDOLLossModule):
    """Selection term of reward fine-tuning through the planner's own selection logit.

    The planner picks the arg-max of its score ``s_k`` (``("plan", "score")``: the fused
    score of the reward heads plus the weighted selection logit ``("plan",
    "selection_logit")``). This term treats ``pi = softmax(s / temperature)`` over the
    candidates of a scene (the group) as the selection policy, with the score *detached*
    except for the selection logit: its value is the planner's score, its gradient reaches
    only the selection logit (``(s - l).detach() + l``), so the metric heads stay calibrated
    probabilities and the selection changes through the logit alone. The loss
    is the exact expected advantage ``-sum_k pi_k A_k``, with ``A_k = (r_k - mean r) / (std r
    + eps)`` over the scene's valid candidates (GRPO's group normalisation); scenes whose
    candidates all score the same do not contribute.

    Keyword Args:
        reward (str): the reward of candidate k. ``"candidate"`` (default): its own simulator
            score ``("candidates", "score")``, the score of what selecting k executes.
            ``"sample_mean"`` / ``"sample_max"``: the mean / best score of the exploration
            samples around it (``("samples", "score")`` [B, M, G] with ``("samples",
            "candidate")`` [B, M]); candidates without samples are left out of the group.
        temperature (float): softmax temperature, > 0 (default 1.0).
        eps (float): added to the within-scene std, > 0 (default 1e-6).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes.

    Output entries: ``loss_group_selection``; diagnostics ``group_selection_selected_score``
    (reward of the arg-max candidate), ``group_selection_expected_score`` (``sum_k pi_k
    r_k``), ``group_selection_best_score`` (the oracle) and ``group_selection_logit_std``
    (spread of the selection logit across candidates), means over contributing scenes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import GroupRelativeSelectionLoss
        >>> logit = torch.zeros(1, 3, requires_grad=True)
        >>> score = torch.tensor([[2.0, 1.0, 0.0]], requires_grad=True)  # the heads prefer candidate 0
        >>> data = TensorDict({
        ...     "plan": {"score": score, "selection_logit": logit},
        ...     "candidates": {"score": torch.tensor([[0.2, 0.5, 0.9]]), "label_valid": torch.ones(1, 3, dtype=torch.bool)},
        ... }, batch_size=[])
        >>> out = GroupRelativeSelectionLoss()(data)
        >>> round(out["group_selection_selected_score"].item(), 3)  # what the planner picks today
        0.2
        >>> out["loss_group_selection"].backward()
        >>> logit.grad.argmin().item(), score.grad is None  # descent raises candidate 2's logit only
        (2, True)
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            selection_logit: the selection head's logit per candidate, ``[B, K]`` (the only entry with a gradient).
            score: the planner's selection score per candidate, ``[B, K]`` (detached).
            candidate_score: simulator score per candidate, ``[B, K]`` (``reward="candidate"``).
            label_valid: the candidate's labels exist, ``[B, K]`` bool.
            sample_score: simulator score of each exploration sample, ``[B, M, G]`` (``reward="sample_*"``).
            sample_candidate: the candidate of each group of samples, ``[B, M]`` int64 (``reward="sample_*"``).
        """

        selection_logit: NestedKey = ("plan", "selection_logit")
        score: NestedKey = ("plan", "score")
        candidate_score: NestedKey = ("candidates", "score")
        label_valid: NestedKey = ("candidates", "label_valid")
        sample_score: NestedKey = ("samples", "score")
        sample_candidate: NestedKey = ("samples", "candidate")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        reward: Literal["candidate", "sample_mean", "sample_max"] = "candidate",
        temperature: float = 1.0,
        eps: float = 1e-6,
        reduction: Reduction | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        check_options("reward", reward, REWARDS)
        for name, value in (("temperature", temperature), ("eps", eps)):
            if not float(value) > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self.reward, self.temperature, self.eps = reward, float(temperature), float(eps)
        self.out_keys = ["loss_group_selection", "group_selection_selected_score", "group_selection_expected_score",
                         "group_selection_best_score", "group_selection_logit_std"]

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys = [k.selection_logit, k.score]
        keys += [k.candidate_score, k.label_valid] if self.reward == "candidate" else [k.sample_score, k.sample_candidate]
        return keys

    def _rewards(self, read: InputReader) -> tuple[torch.Tensor, torch.Tensor]:
        """Reward [B, K] and validity [B, K] of each candidate."""
        k = self.tensor_keys
        if self.reward == "candidate":
            reward = read.get(k.candidate_score, ("B", "K")).detach()
            return reward, read.get(k.label_valid, ("B", "K"), kind="bool")
        samples = read.get(k.sample_score, ("B", "M", "G")).detach()  # [B, M, G]
        which = read.get(k.sample_candidate, ("B", "M"), kind="int")  # [B, M]
        n = read.sizes["K"]
        if bool(((which < 0) | (which >= n)).any()):
            raise ValueError(f"'{key_name(k.sample_candidate)}' holds indices outside [0, {n})")
        per_group = samples.mean(-1) if self.reward == "sample_mean" else samples.amax(-1)  # [B, M]
        reward = torch.zeros(which.shape[0], n, dtype=samples.dtype, device=samples.device).scatter(1, which, per_group)
        valid = torch.zeros(which.shape[0], n, dtype=torch.bool, device=samples.device).scatter(1, which, True)
        return reward, valid

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        logit = read.get(k.selection_logit, ("B", "K"))  # [B, K]
        score = read.get(k.score, ("B", "K")).detach()  # [B, K]
        reward, valid = self._rewards(read)  # [B, K]
        # the planner's score as value (it holds the logit), the selection logit's path as gradient
        policy = group_policy((score - logit.detach() + logit) / self.temperature, reward, valid, self.eps)
        contributing = policy.contributing
        return TensorDict(
            {
                "loss_group_selection": self.reduce_scenes(policy.per_scene, contributing),
                "group_selection_selected_score": masked_mean(policy.selected, contributing),
                "group_selection_expected_score": masked_mean(policy.expected, contributing),
                "group_selection_best_score": masked_mean(policy.best, contributing),
                "group_selection_logit_std": masked_mean(logit.detach().std(-1), contributing),
            },
            batch_size=[],
        )
