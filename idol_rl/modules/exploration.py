"""The exploration distribution of reward fine-tuning: a smooth Gaussian around each candidate.

A sampled trajectory of candidate k is ``anchor_k + offset_k + eps``, ``eps`` [8, 3] a
zero-mean Gaussian *bend* of each component (x m, y m, heading rad; current rear-axle frame):
a polynomial in the plan time without constant term, ``eps_c(t) = sum_{j=1..degree} a_cj
(t / 4 s)^j``, so it starts at the current pose, grows with time and stays smooth: a
trajectory a tracker can follow, not per-pose jitter. The components are independent and
the coefficients too, ``a_cj ~ N(0, sigma_c^2 / degree)``, so the standard deviation at the
last pose (t = 4 s) is ``sigma_c``.

The density is the one of the coefficients: with ``P`` [8, degree] the powers of the plan
times, ``a = P^+ (x_c - mu_c)`` and ``log p(x | mu) = sum_c -|a_c|^2 degree / (2 sigma_c^2) -
degree log(sigma_c / sqrt(degree)) - degree / 2 log 2 pi``. It reads only the part of ``x - mu``
in the span of the polynomials, so its gradient in the mean is a smooth polynomial in time
(a full-rank time-correlated Gaussian's ``Sigma^-1 (x - mu)`` is dominated by the directions
it barely explores: measured, per-pose offsets alternating in sign after 10 steps).

The collector samples with it (:class:`idol_rl.collectors.PlannerCandidatePolicy`) and the
group-relative offset loss (:class:`idol_rl.objectives.GroupRelativeOffsetLoss`) takes the
log-density of the stored samples under the current offsets with it, as TorchRL's losses
take the log-probabilities of their policy's distributions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from idol_rl.data.keys import PLAN_STEPS

POSE_DIM = 3


class TrajectoryGaussian:
    """Smooth Gaussian over trajectory perturbations [..., 8, 3] (module docstring).

    Args:
        sigma: standard deviation at the last pose per component (x m, y m, heading rad),
            one float for all three or three floats, each > 0.
        degree: polynomial degree of the bend (1: a linear drift, 2: plus a quadratic, ...),
            1 <= degree <= 8; the samples span ``degree`` dimensions per component.

    Examples:
        >>> import torch
        >>> from idol_rl.modules.exploration import TrajectoryGaussian
        >>> noise = TrajectoryGaussian([0.5, 0.5, 0.05], degree=2)
        >>> mean = torch.zeros(2, 8, 3)
        >>> x = noise.sample(mean, 4, generator=torch.Generator().manual_seed(0))  # [2, 4, 8, 3]
        >>> noise.log_prob(x, mean[:, None]).shape
        torch.Size([2, 4])
    """

    def __init__(self, sigma: float | Sequence[float], *, degree: int = 2) -> None:
        sigma = [float(sigma)] * POSE_DIM if isinstance(sigma, int | float) else [float(s) for s in sigma]
        if len(sigma) != POSE_DIM or not all(s > 0 for s in sigma):
            raise ValueError(f"sigma: expected one or {POSE_DIM} values > 0 (x m, y m, heading rad), got {sigma}")
        if not 1 <= int(degree) <= PLAN_STEPS:
            raise ValueError(f"degree must be in [1, {PLAN_STEPS}], got {degree!r}")
        self.sigma, self.degree = tuple(sigma), int(degree)
        t = torch.arange(1, PLAN_STEPS + 1, dtype=torch.float64) / PLAN_STEPS  # [8], plan time / 4 s
        powers = torch.stack([t**j for j in range(1, self.degree + 1)], -1)  # [8, degree]
        self.powers, self.projection = powers.float(), torch.linalg.pinv(powers).float()  # [8, degree], [degree, 8]
        self.scale = (torch.tensor(sigma, dtype=torch.float64) / math.sqrt(self.degree)).float()  # [3], std of each coefficient

    def _coordinates(self, deviation: torch.Tensor) -> torch.Tensor:
        """Whitened coefficients ``P^+ d / scale`` [..., 3, degree] of deviations [..., 8, 3]."""
        return torch.einsum("...tc,dt->...cd", deviation, self.projection.to(deviation)) / self.scale.to(deviation)[:, None]

    def sample(self, mean: torch.Tensor, samples: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """``samples`` draws around each mean [..., 8, 3] -> [..., samples, 8, 3]. The draws are made
        on the generator's device (the CPU without one), so a mean on a GPU gets the same samples."""
        where = generator.device if generator is not None else torch.device("cpu")
        z = torch.randn((*mean.shape[:-2], samples, POSE_DIM, self.degree), generator=generator, device=where).to(mean)  # [..., G, 3, degree]
        eps = torch.einsum("...cd,td->...tc", z * self.scale.to(mean)[:, None], self.powers.to(mean))  # [..., G, 8, 3]
        return mean[..., None, :, :] + eps

    def squared_mahalanobis(self, value: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """``|z|^2`` of trajectories ``value`` [..., 8, 3] around ``mean`` (broadcast), ``z`` the
        whitened coefficients (``3 degree`` values; mean ``3 degree`` for samples of this
        distribution) -> [...]."""
        return self._coordinates(value - mean).square().sum(dim=(-2, -1))

    def log_prob(self, value: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Log-density on the bend subspace of trajectories ``value`` [..., 8, 3] around ``mean`` (broadcast) -> [...]."""
        n = POSE_DIM * self.degree
        log_det = self.degree * float(self.scale.log().sum())
        return -0.5 * self.squared_mahalanobis(value, mean) - log_det - 0.5 * n * math.log(2 * math.pi)

    def __repr__(self) -> str:
        return f"TrajectoryGaussian(sigma={list(self.sigma)}, degree={self.degree})"
