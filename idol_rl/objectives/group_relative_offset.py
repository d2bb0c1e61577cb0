"""L_group_offset: group-relative policy gradient of the offsets on scored exploration samples."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.data.keys import PLAN_STEPS
from idol_rl.modules.exploration import TrajectoryGaussian
from idol_rl.objectives.common import (
    POSE_DIM,
    IDOLLossModule,
    InputReader,
    Reduction,
    check_options,
    group_advantage,
    join_key,
    key_name,
    masked_mean,
)

BASELINES: tuple[str, ...] = ("group", "candidate")
#: The sub-metrics DiffusionDriveV2's rule reads: a sample with NC != 1 or DAC != 1 gets advantage -1.
SAFETY_METRICS: tuple[str, ...] = ("nc", "dac")


class GroupRelativeOffsetLoss(IDOLLossModule):
    """Group-relative (GRPO-style) offset term for reward fine-tuning.

    The collector draws G samples ``x_kg`` around M of the planner's candidates
    (``("samples", "trajectory")`` [B, M, G, 8, 3], candidate index ``("samples",
    "candidate")`` [B, M]) from the exploration Gaussian and scores each with the simulator
    (``("samples", "score")`` [B, M, G]). A group is one (scene, candidate): the advantage of
    a sample is its score normalised within its group, ``A = (r - mean_g r) / (std_g r + eps)``
    (population std; DiffusionDriveV2's intra-anchor normalisation). The policy of candidate
    k is the same Gaussian centred on the *current* prediction ``mu_k = anchor_k + offset_k``;
    the loss pushes it toward the better samples::

        plain:       - mean_{k, g} A_kg * log p(x_kg | mu_k)
        clipped:     - mean_{k, g} min(rho A, clip(rho, 1 - clip_epsilon, 1 + clip_epsilon) A),
                     rho = exp(log p(x_kg | mu_k) - log p_behaviour(x_kg))

    with ``p`` the exploration Gaussian (:class:`~idol_rl.modules.exploration.TrajectoryGaussian`:
    smooth polynomial bends, so the gradient in the offsets is smooth in time) and the
    behaviour log-density ``("samples", "log_prob")`` [B, M, G] (read only when clipped). In
    the plain form ``log p`` is taken without its constant (it does not depend on the
    offsets). The plain form suits samples from the current offsets; rows replayed from a
    buffer after the offsets moved need the clipped form (the plain one keeps pushing the mean
    away from bad samples without bound: measured, PDMS 75 -> 1 in 100 steps at lr 1e-3).
    Only the offsets receive a gradient (anchors, samples, scores and log-densities are
    detached; nothing reads a metric head). Groups whose samples all score the same carry no
    signal; scenes without such a group do not contribute.

    Keyword Args:
        sigma (float or 3 floats): the exploration Gaussian's standard deviation at the last
            pose (x m, y m, heading rad); must be the collector's. Default 0.5, 0.5, 0.05.
        degree (int): the polynomial degree of its bends (default 2); must be the collector's.
        baseline (str): what a sample's score is compared with. ``"group"`` (default, GRPO):
            the mean score of its group. ``"candidate"``: the score of the candidate it was
            drawn around, ``("candidates", "score")`` (a sample only has a positive advantage
            when it beats what selecting the candidate executes today; the samples of a
            Gaussian score below its mean on average, so the group mean praises samples
            worse than the candidate). The scale is the group std either way.
        positive_only (bool): DiffusionDriveV2's clamp of the advantages at >= 0 (before the
            safety rule): the loss becomes a weighted regression toward the better samples,
            bounded below even on rows replayed after the offsets moved. Default False.
        clip_epsilon (float or None): PPO clipping of the ratio to the behaviour policy;
            None (default): the plain policy gradient.
        safety_rule (bool): DiffusionDriveV2's rule, a sample with NC != 1 or DAC != 1 gets
            advantage -1 (reads ``("samples", "nc")`` and ``("samples", "dac")``); default False.
        eps (float): added to the group std, > 0 (default 1e-4, DiffusionDriveV2's).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes.

    Output entries: ``loss_group_offset``; diagnostics ``group_offset_sample_score`` (mean
    sample score), ``group_offset_gain`` (mean over groups of the best minus the mean sample
    score: what exploration finds), ``group_offset_mahalanobis`` (mean whitened distance
    ``|z|`` of the samples from the current means: about sqrt(3 degree) on-policy, more as
    the offsets move away from the behaviour means) and ``group_offset_clip_fraction``
    (clipped only), means over the groups whose samples do not all score the same.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import GroupRelativeOffsetLoss
        >>> B, K, G = 1, 2, 4
        >>> anchor = torch.zeros(K, 8, 3)
        >>> offset = torch.zeros(B, K, 8, 3, requires_grad=True)
        >>> samples = torch.zeros(B, K, G, 8, 3)
        >>> samples[..., 1] = torch.tensor([-1.0, -0.5, 0.5, 1.0])[:, None]  # lateral shifts of each candidate
        >>> score = torch.tensor([0.2, 0.4, 0.6, 0.8]).expand(B, K, G)  # the further left, the better
        >>> data = TensorDict({
        ...     "plan": {"anchor": anchor, "offset": offset},
        ...     "samples": {"trajectory": samples, "candidate": torch.arange(K)[None], "score": score},
        ... }, batch_size=[])
        >>> out = GroupRelativeOffsetLoss(sigma=0.5, degree=1)(data)
        >>> out["loss_group_offset"].backward()
        >>> bool((offset.grad[..., 1] < 0).all())  # descent moves every lateral offset to the left
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            offset: predicted offset per candidate, ``[B, K, 8, 3]`` (the only entry with a gradient).
            anchor: the anchor vocabulary, ``[K, 8, 3]``, ``[1, K, 8, 3]`` or ``[B, K, 8, 3]`` (detached).
            sample_trajectory: exploration samples, ``[B, M, G, 8, 3]`` (detached).
            sample_candidate: the candidate each group of samples was drawn around, ``[B, M]`` int64.
            sample_score: simulator score of each sample, ``[B, M, G]`` (the reward).
            sample_log_prob: behaviour log-density of each sample, ``[B, M, G]`` (``clip_epsilon`` only).
            sample_label: prefix of the samples' sub-metrics, ``(*prefix, m)`` ``[B, M, G]`` (``safety_rule`` only).
            candidate_score: simulator score per candidate, ``[B, K]`` (``baseline="candidate"`` only).
        """

        offset: NestedKey = ("plan", "offset")
        anchor: NestedKey = ("plan", "anchor")
        sample_trajectory: NestedKey = ("samples", "trajectory")
        sample_candidate: NestedKey = ("samples", "candidate")
        sample_score: NestedKey = ("samples", "score")
        sample_log_prob: NestedKey = ("samples", "log_prob")
        sample_label: NestedKey = "samples"
        candidate_score: NestedKey = ("candidates", "score")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        sigma: float | Sequence[float] = (0.5, 0.5, 0.05),
        degree: int = 2,
        baseline: Literal["group", "candidate"] = "group",
        positive_only: bool = False,
        clip_epsilon: float | None = None,
        safety_rule: bool = False,
        eps: float = 1e-4,
        reduction: Reduction | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        self.distribution = TrajectoryGaussian(sigma, degree=degree)
        self.sigma, self.degree = self.distribution.sigma, self.distribution.degree
        if clip_epsilon is not None and not 0 < float(clip_epsilon) < 1:
            raise ValueError(f"clip_epsilon must be in (0, 1) or None, got {clip_epsilon!r}")
        if not float(eps) > 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        self.clip_epsilon = None if clip_epsilon is None else float(clip_epsilon)
        check_options("baseline", baseline, BASELINES)
        self.baseline, self.positive_only = baseline, bool(positive_only)
        self.safety_rule, self.eps = bool(safety_rule), float(eps)
        self.out_keys = ["loss_group_offset", "group_offset_sample_score", "group_offset_gain", "group_offset_mahalanobis"]
        if self.clip_epsilon is not None:
            self.out_keys.append("group_offset_clip_fraction")

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys = [k.offset, k.anchor, k.sample_trajectory, k.sample_candidate, k.sample_score]
        if self.baseline == "candidate":
            keys.append(k.candidate_score)
        if self.clip_epsilon is not None:
            keys.append(k.sample_log_prob)
        if self.safety_rule:
            keys += [join_key(k.sample_label, m) for m in SAFETY_METRICS]
        return keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        offset = read.get(k.offset, ("B", "K", PLAN_STEPS, POSE_DIM))  # [B, K, 8, 3]
        anchor = read.anchors(k.anchor)  # [B, K, 8, 3]
        samples = read.get(k.sample_trajectory, ("B", "M", "G", PLAN_STEPS, POSE_DIM)).detach()  # [B, M, G, 8, 3]
        which = read.get(k.sample_candidate, ("B", "M"), kind="int")  # [B, M]
        reward = read.get(k.sample_score, ("B", "M", "G")).detach()  # [B, M, G]
        if bool(((which < 0) | (which >= offset.shape[1])).any()):
            raise ValueError(f"'{key_name(k.sample_candidate)}' holds indices outside [0, {offset.shape[1]})")
        pick = which[..., None, None].expand(-1, -1, PLAN_STEPS, POSE_DIM)
        mean = (anchor.gather(1, pick) + offset.gather(1, pick))[:, :, None]  # [B, M, 1, 8, 3]
        valid = torch.isfinite(reward)
        advantage, std, _ = group_advantage(reward, valid, self.eps)  # [B, M, G], [B, M, 1]
        if self.baseline == "candidate":
            own = read.get(k.candidate_score, ("B", "K")).detach().gather(1, which)[..., None]  # [B, M, 1]
            advantage = torch.where(valid, (reward - own) / (std + self.eps), torch.zeros_like(reward))
        if self.positive_only:
            advantage = advantage.clamp_min(0)
        spread = std.squeeze(-1) > 0  # [B, M]: the samples do not all score the same
        informative = spread & (advantage != 0).any(-1)  # [B, M]
        if self.safety_rule:
            unsafe = torch.zeros_like(valid)
            for m in SAFETY_METRICS:
                unsafe |= read.get(join_key(k.sample_label, m), ("B", "M", "G")).detach() != 1
            advantage = torch.where(unsafe, -torch.ones_like(advantage), advantage)
            informative = informative | unsafe.any(-1)
        distance = self.distribution.squared_mahalanobis(samples, mean)  # [B, M, G]
        if self.clip_epsilon is None:
            objective = advantage * -0.5 * distance  # log p without its constant
            clip_fraction = None
        else:
            behaviour = read.get(k.sample_log_prob, ("B", "M", "G")).detach()
            ratio = (self.distribution.log_prob(samples, mean) - behaviour).exp()
            low, high = 1 - self.clip_epsilon, 1 + self.clip_epsilon
            objective = torch.minimum(ratio * advantage, ratio.clamp(low, high) * advantage)
            clip_fraction = ((ratio < low) | (ratio > high)).float().mean(-1)  # [B, M]
        groups = informative.float()  # [B, M]
        per_group = -objective.mean(-1)  # [B, M]
        contributing = informative.any(-1)  # [B]
        per_scene = (per_group * groups).sum(-1) / groups.sum(-1).clamp_min(1)  # [B]
        finite_reward = torch.where(valid, reward, torch.zeros_like(reward))
        best = torch.where(valid, reward, torch.full_like(reward, -torch.inf)).amax(-1)
        mean_reward = finite_reward.sum(-1) / valid.sum(-1).clamp_min(1)
        out = {
            "loss_group_offset": self.reduce_scenes(per_scene, contributing),
            "group_offset_sample_score": masked_mean(mean_reward, spread),
            "group_offset_gain": masked_mean(best - mean_reward, spread),
            "group_offset_mahalanobis": masked_mean(distance.detach().sqrt().mean(-1), informative),
        }
        if clip_fraction is not None:
            out["group_offset_clip_fraction"] = masked_mean(clip_fraction, informative)
        return TensorDict(out, batch_size=[])
