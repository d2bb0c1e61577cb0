"""The exploration distribution of reward fine-tuning: a Gaussian around each candidate.

A sampled trajectory of candidate k is ``anchor_k + offset_k + eps``, ``eps`` [8, 3] drawn
from a zero-mean Gaussian over the 8 poses of each component (x m, y m, heading rad; current
rear-axle frame). The components are independent; within a component the poses are
correlated in time (squared-exponential kernel of length ``correlation_s`` seconds), so a
sample is a smooth bend of the candidate a tracker can follow rather than per-pose jitter,
and the standard deviation may grow with the plan time (``ramp``: ``t / 4 s``), as a
deviation from the current pose can only build up over time.

The collector samples with it (:class:`idol_rl.collectors.PlannerCandidatePolicy`) and the
group-relative offset loss (:class:`idol_rl.objectives.GroupRelativeOffsetLoss`) takes the
log-density of the stored samples under the current offsets with it, as TorchRL's losses
take the log-probabilities of their policy's distributions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from idol_rl.data.keys import PLAN_DT, PLAN_STEPS

POSE_DIM = 3
#: Added to the time-correlation matrix: keeps it well conditioned (each pose keeps 1 %
#: of its variance independent of the others), so the log-density stays finite.
JITTER = 1e-2


class TrajectoryGaussian:
    """Gaussian over trajectory perturbations [..., 8, 3] (module docstring).

    Args:
        sigma: standard deviation per component (x m, y m, heading rad), one float for all
            three or three floats; at the last pose when ``ramp``. Each must be > 0.
        correlation_s: time length scale of the correlation between poses (s); 0: the poses
            are independent.
        ramp: the standard deviation grows linearly with the plan time, ``sigma * t / 4 s``.

    Examples:
        >>> import torch
        >>> from idol_rl.modules.exploration import TrajectoryGaussian
        >>> noise = TrajectoryGaussian([0.5, 0.5, 0.05], correlation_s=1.0)
        >>> mean = torch.zeros(2, 8, 3)
        >>> x = noise.sample(mean, 4, generator=torch.Generator().manual_seed(0))  # [2, 4, 8, 3]
        >>> noise.log_prob(x, mean[:, None]).shape
        torch.Size([2, 4])
    """

    def __init__(self, sigma: float | Sequence[float], *, correlation_s: float = 0.0, ramp: bool = False) -> None:
        sigma = [float(sigma)] * POSE_DIM if isinstance(sigma, int | float) else [float(s) for s in sigma]
        if len(sigma) != POSE_DIM or not all(s > 0 for s in sigma):
            raise ValueError(f"sigma: expected one or {POSE_DIM} values > 0 (x m, y m, heading rad), got {sigma}")
        if not float(correlation_s) >= 0:
            raise ValueError(f"correlation_s must be >= 0, got {correlation_s!r}")
        self.sigma, self.correlation_s, self.ramp = tuple(sigma), float(correlation_s), bool(ramp)
        t = PLAN_DT * torch.arange(1, PLAN_STEPS + 1, dtype=torch.float64)  # [8] s
        if self.correlation_s > 0:
            corr = torch.exp(-(t[:, None] - t[None]).square() / (2 * self.correlation_s**2))
            corr = (corr + JITTER * torch.eye(PLAN_STEPS, dtype=torch.float64)) / (1 + JITTER)
        else:
            corr = torch.eye(PLAN_STEPS, dtype=torch.float64)
        scale = t / t[-1] if self.ramp else torch.ones_like(t)  # [8]
        chol = scale[:, None] * torch.linalg.cholesky(corr)  # [8, 8], lower triangular
        # one factor per component: [3, 8, 8]
        self.scale_tril = (torch.tensor(sigma, dtype=torch.float64)[:, None, None] * chol).float()
        self._log_det = float(self.scale_tril.diagonal(dim1=-2, dim2=-1).log().sum())

    def sample(self, mean: torch.Tensor, samples: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """``samples`` draws around each mean [..., 8, 3] -> [..., samples, 8, 3]."""
        z = torch.randn((*mean.shape[:-2], samples, POSE_DIM, PLAN_STEPS), generator=generator).to(mean)  # [..., G, 3, 8]
        eps = (self.scale_tril.to(mean) @ z[..., None]).squeeze(-1)  # [..., G, 3, 8]
        return mean[..., None, :, :] + eps.transpose(-1, -2)

    def squared_mahalanobis(self, value: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """``|z|^2`` of trajectories ``value`` [..., 8, 3] around ``mean`` (broadcast), ``z`` the
        whitened deviation (24 values; its mean is 24 for samples of this distribution) -> [...]."""
        diff = (value - mean).transpose(-1, -2)  # [..., 3, 8]
        tril = self.scale_tril.to(diff).expand(*diff.shape, PLAN_STEPS)
        z = torch.linalg.solve_triangular(tril, diff[..., None], upper=False).squeeze(-1)  # [..., 3, 8]
        return z.square().sum(dim=(-2, -1))

    def log_prob(self, value: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Log-density of trajectories ``value`` [..., 8, 3] around ``mean`` (broadcast) -> [...]."""
        n = POSE_DIM * PLAN_STEPS
        return -0.5 * self.squared_mahalanobis(value, mean) - self._log_det - 0.5 * n * math.log(2 * math.pi)

    def __repr__(self) -> str:
        return f"TrajectoryGaussian(sigma={list(self.sigma)}, correlation_s={self.correlation_s}, ramp={self.ramp})"
