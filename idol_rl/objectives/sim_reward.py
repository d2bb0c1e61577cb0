"""L_sim: the sigmoid metric heads against the simulator's sub-scores of the same candidates."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.data.keys import ALL_METRICS, METRICS_V1, METRICS_V2, PLAN_STEPS
from idol_rl.objectives.common import (
    POSE_DIM,
    IDOLLossModule,
    InputReader,
    Reduction,
    check_options,
    join_key,
    key_name,
    masked_mean,
)
from idol_rl.objectives.imitation import CANDIDATE_SOURCES

#: Named metric sets: the scorer's v1 (PDMS) and v2 (EPDMS) sub-metrics, idol_rl.data.keys.
METRIC_SETS: dict[str, tuple[str, ...]] = {"v1": METRICS_V1, "v2": METRICS_V2}


def resolve_metrics(metrics: str | Sequence[str]) -> tuple[str, ...]:
    """A metric set by name (``"v1"``, ``"v2"``) or an explicit list of ALL_METRICS names."""
    if isinstance(metrics, str):
        check_options("metrics", metrics, METRIC_SETS)
        return METRIC_SETS[metrics]
    names = tuple(metrics)
    unknown = [m for m in names if m not in ALL_METRICS]
    if unknown or not names or len(set(names)) != len(names):
        raise ValueError(f"metrics must be distinct names from {ALL_METRICS}, got {names!r}")
    return names


def _binary_entropy(p: torch.Tensor) -> torch.Tensor:
    return -(torch.xlogy(p, p) + torch.xlogy(1 - p, 1 - p))


class SimRewardLoss(IDOLLossModule):
    """Simulator-metric reward, L_sim (MODEL_AND_LOSSES.md, "Objective").

    For each metric m of the set and each candidate k, the binary cross-entropy between the
    sigmoid head ``("plan", "metric_logit", m)`` and the simulator's sub-score
    ``("candidates", m)`` in [0, 1], used as a *soft* target (NC = 0.5 stays 0.5, EP is
    continuous). Per scene: ``sum_m w_m * mean_k BCE_mk`` over the candidates whose labels
    exist (``("candidates", "label_valid")``); with unit weights and every label valid the
    mean over scenes is WoTE's mean over batch x metrics x K times the number of metrics.
    A perfect prediction (logit = logit(label)) gives the labels' binary entropy, not 0;
    ``sim_kl`` reports the excess (BCE - entropy, 0 at the optimum).

    The labels must be the scores of the trajectories the heads score -- WoTE trains its
    heads on raw anchors and scores anchor + offset at test time (WoTE issue 27). So the
    caller says which, and the loss checks it.

    Keyword Args:
        candidates (str): required. ``"anchor"``: the labels are the metric cache of the
            frozen vocabulary ``("plan", "anchor")`` (imitation pretraining). ``"candidate"``:
            the labels are online scores of the planner's own candidates anchor + offset,
            ``("plan", "trajectory")`` (reward fine-tuning). The names match the planner's
            ``reward_candidates``, which must agree with this choice.
        metrics (str or list of str): ``"v1"`` (default: nc, dac, ep, ttc, comfort), ``"v2"``
            (nc, dac, ddc, tlc, ep, ttc, lk, hc, ec) or an explicit list of metric names.
        metric_weights (mapping, optional): weight per metric (default 1.0 each; Hydra-MDP:
            nc 3, dac 3, ttc 4, ep 2, ddc 1, lk 2, tlc 3). A metric of weight 0 is not read.
        match_atol (float or None): when a float (default 1e-3 m / rad), the labelled
            trajectories ``("candidates", "trajectory")`` must equal the ones named by
            ``candidates`` to within this maximum absolute difference on every valid
            candidate, else a ``ValueError``; ``None`` skips the check.
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes; scenes
            without a valid label do not contribute.

    Output entries: ``loss_sim``; diagnostics ``sim_bce_<m>`` (unweighted mean BCE per
    metric), ``sim_kl`` and ``sim_valid_fraction``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import SimRewardLoss
        >>> B, K = 2, 8
        >>> anchor = torch.randn(K, 8, 3)
        >>> labels = {m: torch.rand(B, K) for m in ("nc", "dac", "ep", "ttc", "comfort")}
        >>> data = TensorDict({
        ...     "plan": {"anchor": anchor, "metric_logit": {m: torch.zeros(B, K, requires_grad=True) for m in labels}},
        ...     "candidates": {"trajectory": anchor.expand(B, K, 8, 3), "label_valid": torch.ones(B, K, dtype=torch.bool), **labels},
        ... }, batch_size=[])
        >>> loss = SimRewardLoss(candidates="anchor", metric_weights={"nc": 3.0, "dac": 3.0})
        >>> out = loss(data)
        >>> round(out["loss_sim"].item(), 4)  # logit 0 -> BCE = log 2 for any label; weights 3+3+1+1+1
        6.2383
        >>> out["loss_sim"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            metric_logit: prefix of the head logits; metric m is read at ``(*prefix, m)``, ``[B, K]``.
            metric_label: prefix of the simulator sub-scores; metric m at ``(*prefix, m)``, ``[B, K]`` in [0, 1].
            label_valid: the candidate's labels exist, ``[B, K]`` bool.
            candidate_trajectory: the trajectories the labels were computed for, ``[B, K, 8, 3]`` (match check).
            anchor: the anchor vocabulary, ``[K, 8, 3]``, ``[1, K, 8, 3]`` or ``[B, K, 8, 3]`` (``candidates="anchor"`` check).
            trajectory: the planner's candidates, ``[B, K, 8, 3]`` (``candidates="candidate"`` check).
        """

        metric_logit: NestedKey = ("plan", "metric_logit")
        metric_label: NestedKey = "candidates"
        label_valid: NestedKey = ("candidates", "label_valid")
        candidate_trajectory: NestedKey = ("candidates", "trajectory")
        anchor: NestedKey = ("plan", "anchor")
        trajectory: NestedKey = ("plan", "trajectory")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        candidates: Literal["anchor", "candidate"],
        metrics: str | Sequence[str] = "v1",
        metric_weights: Mapping[str, float] | None = None,
        match_atol: float | None = 1e-3,
        reduction: Reduction | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        check_options("candidates", candidates, CANDIDATE_SOURCES)
        self.candidates = candidates
        self.metrics = resolve_metrics(metrics)
        weights = dict(metric_weights or {})
        unknown = sorted(set(weights) - set(self.metrics))
        if unknown:
            raise ValueError(f"metric_weights names {unknown}, which are not in the metric set {self.metrics}")
        self.metric_weights = {m: float(weights.get(m, 1.0)) for m in self.metrics}
        negative = {m: w for m, w in self.metric_weights.items() if not w >= 0}
        if negative:
            raise ValueError(f"metric weights must be >= 0, got {negative}")
        if not self.active_metrics:
            raise ValueError("every metric weight is 0: disable the term by its weight in IDOLLoss instead")
        if match_atol is not None and not float(match_atol) >= 0:
            raise ValueError(f"match_atol must be >= 0 or None, got {match_atol!r}")
        self.match_atol = None if match_atol is None else float(match_atol)
        self.out_keys = ["loss_sim", *(f"sim_bce_{m}" for m in self.active_metrics), "sim_kl", "sim_valid_fraction"]

    @property
    def active_metrics(self) -> tuple[str, ...]:
        """The metrics with a non-zero weight: the only ones read."""
        return tuple(m for m in self.metrics if self.metric_weights[m] > 0)

    def _reference_key(self) -> NestedKey:
        return self.tensor_keys.anchor if self.candidates == "anchor" else self.tensor_keys.trajectory

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys: list[NestedKey] = []
        for m in self.active_metrics:
            keys += [join_key(k.metric_logit, m), join_key(k.metric_label, m)]
        keys.append(k.label_valid)
        if self.match_atol is not None:
            keys += [k.candidate_trajectory, self._reference_key()]
        return keys

    def _check_candidates(self, read: InputReader, valid: torch.Tensor) -> None:
        k = self.tensor_keys
        labelled = read.get(k.candidate_trajectory, ("B", "K", PLAN_STEPS, POSE_DIM)).detach()  # [B, K, 8, 3]
        if self.candidates == "anchor":
            reference = read.anchors(k.anchor)
        else:
            reference = read.get(k.trajectory, ("B", "K", PLAN_STEPS, POSE_DIM)).detach()
        gap = (labelled - reference).abs().amax(dim=(-2, -1))  # [B, K]
        worst = torch.where(valid, gap, torch.zeros_like(gap)).max()
        if not worst <= self.match_atol:
            other = "candidate" if self.candidates == "anchor" else "anchor"
            raise ValueError(
                f"'{key_name(k.candidate_trajectory)}' differs from '{key_name(self._reference_key())}' by up to "
                f"{worst.item():.4g} (> match_atol={self.match_atol:g}): the simulator labels were computed for other "
                f"trajectories than the ones the metric heads score (candidates={self.candidates!r}); pass "
                f"candidates={other!r} if the labels belong to those, or match_atol=None to skip the check"
            )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        logits, labels = {}, {}
        for m in self.active_metrics:
            logits[m] = read.get(join_key(k.metric_logit, m), ("B", "K"))  # [B, K]
            labels[m] = read.get(join_key(k.metric_label, m), ("B", "K")).detach()  # [B, K]
        valid = read.get(k.label_valid, ("B", "K"), kind="bool")  # [B, K]
        if self.match_atol is not None:
            self._check_candidates(read, valid)
        n_valid = valid.sum(-1)  # [B]
        per_candidate = torch.zeros_like(valid, dtype=logits[self.active_metrics[0]].dtype)  # [B, K]
        diagnostics: dict[str, torch.Tensor] = {}
        kl = []
        for m in self.active_metrics:
            # Missing labels may hold anything (NaN included): replace them before the BCE,
            # whose gradient (sigmoid - label) would turn a NaN label into a NaN gradient.
            label = torch.where(valid, labels[m], torch.full_like(labels[m], 0.5))
            out_of_range = ((label < 0) | (label > 1) | label.isnan()) & valid
            if out_of_range.any():
                raise ValueError(
                    f"'{key_name(join_key(k.metric_label, m))}': labels must lie in [0, 1], got "
                    f"{labels[m][out_of_range][:4].tolist()} at valid candidates"
                )
            bce = F.binary_cross_entropy_with_logits(logits[m], label, reduction="none")  # [B, K]
            per_candidate = per_candidate + self.metric_weights[m] * bce
            diagnostics[f"sim_bce_{m}"] = masked_mean(bce, valid)
            kl.append(bce - _binary_entropy(label))
        per_candidate = torch.where(valid, per_candidate, torch.zeros_like(per_candidate))  # [B, K]
        per_scene = per_candidate.sum(-1) / n_valid.clamp_min(1)  # [B]
        return TensorDict(
            {
                "loss_sim": self.reduce_scenes(per_scene, n_valid > 0),
                **diagnostics,
                "sim_kl": masked_mean(torch.stack(kl), valid),
                "sim_valid_fraction": masked_mean(valid.float()),
            },
            batch_size=[],
        )
