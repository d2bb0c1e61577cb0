"""L_policy: the fused selection score as a softmax policy, with group-relative advantages."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.objectives.common import (
    IDOLLossModule,
    InputReader,
    Reduction,
    group_policy,
    masked_log_softmax,
    masked_mean,
)


class SelectionPolicyLoss(IDOLLossModule):
    """Selection-policy term for reward fine-tuning (issue 6; GRPO-style advantages).

    The fused score ``s_k`` (``("plan", "score")``) defines a softmax policy over the
    candidates of a scene, ``pi_k = softmax_k(s_k / temperature)``, restricted to the
    candidates with valid labels. Rewards are the simulator scores (PDMS / EPDMS) of the
    candidates, ``("candidates", "score")``; advantages are normalised within the scene
    (the group is the scene's K candidates): ``A_k = (r_k - mean r) / (std r + eps)``,
    population mean and std over the valid candidates. Since every candidate is scored, the
    expectation over the policy is exact, no sampling: the loss is
    ``-sum_k pi_k A_k``, bounded below by ``-max_k A_k``, whose gradient is the policy
    gradient of the expected advantage. Scenes with fewer than two valid candidates, or
    whose candidates all score the same, carry no signal and do not contribute.

    Keyword Args:
        temperature (float): softmax temperature of the policy, > 0 (default 1.0).
        eps (float): added to the within-scene std, > 0 (default 1e-6).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes.

    Output entries: ``loss_policy``; diagnostics ``policy_entropy`` (nats),
    ``policy_expected_score`` (``sum_k pi_k r_k``), ``policy_selected_score`` (score of
    the arg-max candidate) and ``policy_best_score`` (the oracle), means over contributing
    scenes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import SelectionPolicyLoss
        >>> data = TensorDict({
        ...     "plan": {"score": torch.zeros(1, 3, requires_grad=True)},
        ...     "candidates": {"score": torch.tensor([[0.0, 0.5, 1.0]]),
        ...                    "label_valid": torch.ones(1, 3, dtype=torch.bool)},
        ... }, batch_size=[])
        >>> out = SelectionPolicyLoss()(data)
        >>> abs(out["loss_policy"].item()) < 1e-6  # uniform policy: the advantages average to 0
        True
        >>> out["loss_policy"].backward()
        >>> data["plan", "score"].grad.argmin().item()  # descent raises the best candidate's score
        2
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            score: fused selection score per candidate, ``[B, K]`` (the policy's logits).
            candidate_score: simulator score per candidate, ``[B, K]`` (the reward, detached).
            label_valid: the candidate's labels exist, ``[B, K]`` bool.
        """

        score: NestedKey = ("plan", "score")
        candidate_score: NestedKey = ("candidates", "score")
        label_valid: NestedKey = ("candidates", "label_valid")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, *, temperature: float = 1.0, eps: float = 1e-6, reduction: Reduction | None = None) -> None:
        super().__init__(reduction=reduction)
        for name, value in (("temperature", temperature), ("eps", eps)):
            if not float(value) > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self.temperature = float(temperature)
        self.eps = float(eps)
        self.out_keys = [
            "loss_policy",
            "policy_entropy",
            "policy_expected_score",
            "policy_selected_score",
            "policy_best_score",
        ]

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.score, k.candidate_score, k.label_valid]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        score = read.get(k.score, ("B", "K"))  # [B, K]
        reward = read.get(k.candidate_score, ("B", "K")).detach()  # [B, K]
        valid = read.get(k.label_valid, ("B", "K"), kind="bool")  # [B, K]
        policy = group_policy(score / self.temperature, reward, valid, self.eps)
        contributing, pi_d = policy.contributing, policy.pi
        log_pi_d = masked_log_softmax(score.detach() / self.temperature, valid)  # diagnostics only (pi * log_pi is NaN at -inf)
        entropy = -torch.where(valid, pi_d * log_pi_d, torch.zeros_like(pi_d)).sum(-1)
        return TensorDict(
            {
                "loss_policy": self.reduce_scenes(policy.per_scene, contributing),
                "policy_entropy": masked_mean(entropy, contributing),
                "policy_expected_score": masked_mean(policy.expected, contributing),
                "policy_selected_score": masked_mean(policy.selected, contributing),
                "policy_best_score": masked_mean(policy.best, contributing),
            },
            batch_size=[],
        )
