"""Aggregation of sub-metrics: PDMS (v1), EPDMS (v2), the human filter, two-stage scores.

SCORER.md section 3. Inputs are dicts / TensorDicts of same-shaped float tensors.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

#: multiplicative sub-metrics per version
MULTIPLIERS = {"v1": ("nc", "dac"), "v2": ("nc", "dac", "ddc", "tlc")}
#: weighted sub-metrics and their weights per version
WEIGHTS = {
    "v1": {"ep": 5.0, "ttc": 5.0, "comfort": 2.0},
    "v2": {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0, "ec": 2.0},
}
#: sub-metrics the v2 human filter may lift to 1
HUMAN_FILTERED = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")
AGGREGATE_KEY = {"v1": "pdms", "v2": "epdms"}


def multiplier(metrics: Mapping[str, torch.Tensor], version: str) -> torch.Tensor:
    """Product of the multiplicative sub-metrics."""
    out = None
    for k in MULTIPLIERS[version]:
        out = metrics[k] if out is None else out * metrics[k]
    return out


def aggregate(metrics: Mapping[str, torch.Tensor], version: str, *, with_ec: bool = True) -> torch.Tensor:
    """PDMS = NC DAC (5 EP + 5 TTC + 2 C) / 12 (v1);
    EPDMS = NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16 (v2), EC's weight
    dropped (divisor 14) when ``with_ec`` is False."""
    weights = dict(WEIGHTS[version])
    if version == "v2" and not with_ec:
        weights.pop("ec")
    total = sum(weights.values())
    weighted = sum(w * metrics[k] for k, w in weights.items()) / total
    return multiplier(metrics, version) * weighted


def ego_progress(
    version: str, progress: torch.Tensor, product: torch.Tensor, ref_progress: torch.Tensor, ref_product: torch.Tensor, threshold: float = 5.0
) -> torch.Tensor:
    """EP of proposals normalised by max(reference, proposal) of raw progress x product.

    Args:
        progress, product: [...] raw progress (m) and multiplicative product per proposal.
        ref_progress, ref_product: the same for the reference proposal (PDM-Closed),
            broadcastable to ``progress``.
    """
    own = progress * product
    norm = torch.maximum(own, ref_progress * ref_product)
    safe = norm.clamp_min(1e-12)
    if version == "v2":
        ep = (progress / safe).clamp(0.0, 1.0)
        return torch.where(norm > threshold, ep, torch.ones_like(ep))
    ep = own / safe
    fallback = torch.where(product == 0, torch.zeros_like(ep), torch.ones_like(ep))
    return torch.where(norm > threshold, ep, fallback)


def human_filter(metrics: Mapping[str, torch.Tensor], human: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """v2 human filter: a sub-metric that is exactly 0 for the logged human trajectory is set
    to 1 for the agent (NC = 0.5 is not lifted). ``human`` tensors broadcast to ``metrics``."""
    out = dict(metrics)
    for k in HUMAN_FILTERED:
        if k in out and k in human:
            out[k] = torch.where(human[k] == 0, torch.ones_like(out[k]), out[k])
    return out


def two_stage_weights(distance: torch.Tensor, valid: torch.Tensor | None = None, sigma2: float = 0.1, eps: float = 1e-12) -> torch.Tensor:
    """Weights of stage-2 scenes ([..., F]) from the distance (m) between the stage-1 plan's
    endpoint and each stage-2 start state: w ~ exp(-d^2 / (2 sigma2)), normalised over the
    family (last dim); uniform over the valid ones when the sum is ~0."""
    w = torch.exp(-(distance**2) / (2.0 * sigma2))
    if valid is None:
        valid = torch.ones_like(w, dtype=torch.bool)
    w = torch.where(valid, w, torch.zeros_like(w))
    total = w.sum(-1, keepdim=True)
    uniform = valid.to(w.dtype) / valid.sum(-1, keepdim=True).clamp_min(1)
    return torch.where(total > eps, w / total.clamp_min(eps), uniform)


def two_stage_score(
    stage1: torch.Tensor,
    stage2: torch.Tensor,
    distance: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    previous: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Two-stage (navhard-style) group value: S1 x sum_f(w_f S2_f), averaged over {now,
    previous} when the previous frame's (stage1, stage2, distance) is given.

    Shapes: stage1 [...], stage2 and distance [..., F], valid [..., F].
    """
    now = stage1 * (two_stage_weights(distance, valid) * stage2).sum(-1)
    if previous is None:
        return now
    p1, p2, pd = previous
    prev = p1 * (two_stage_weights(pd, valid) * p2).sum(-1)
    return (now + prev) / 2
