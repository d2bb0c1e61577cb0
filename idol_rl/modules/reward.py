"""Step 7: the reward model (imitation and simulator sub-metric heads) and the fused score."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.modules.common import (
    LATENT_BEV,
    LATENT_ROLLOUT_BEV,
    LATENT_ROLLOUT_QUERY,
    LATENT_SCORED_TRAJECTORY,
    StepModule,
    bilinear_sample,
    mlp,
)

IMITATION_KEY = ("plan", "imitation_logit")
SCORE_KEY = ("plan", "score")
SELECTED_KEY = ("plan", "selected")


def metric_key(name: str) -> tuple[str, str, str]:
    """("plan", "metric_logit", <metric>): the logit of the sigmoid head of one sub-metric."""
    return ("plan", "metric_logit", name)


class BEVFeatureNet(nn.Module):
    """Small conv net on a G x G x d latent BEV (1x1 reduction, ``layers`` 3x3 convs),
    mean-pooled to one d-vector."""

    def __init__(self, d_model: int, channels: int, layers: int, grid: int) -> None:
        super().__init__()
        self.grid = grid
        convs: list[nn.Module] = [nn.Conv2d(d_model, channels, 1), nn.GELU()]
        for _ in range(layers):
            convs += [nn.Conv2d(channels, channels, 3, padding=1), nn.GELU()]
        self.net = nn.Sequential(*convs)
        self.out = nn.Linear(channels, d_model)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """[M, N, d] -> [M, d]."""
        m, n, d = tokens.shape
        x = tokens.transpose(1, 2).reshape(m, d, self.grid, self.grid)
        return self.out(self.net(x).mean(dim=(-2, -1)))


class TrajectoryFeatureNet(nn.Module):
    """Features of the latent BEV along a candidate's path (trajectory-conditioned features).

    A mean-pooled BEV says what the scene is, not whether candidate k's poses lie on the
    road: the heads then have to learn the interaction of a scene summary with an anchor
    code. Here each pose of the candidate reads the token grid where it is (bilinear, zero
    outside the grid: a pose beyond the LiDAR range reads nothing and is flagged), a shared
    MLP sees the sampled feature with the pose itself (x, y in units of the range, heading,
    the in-view flag), and the 8 per-pose features are max- and mean-pooled over time
    (a sub-metric such as DAC fails when any pose fails).
    """

    def __init__(self, d_model: int, hidden: int, grid: int, range_m: float) -> None:
        super().__init__()
        self.grid = grid
        self.range_m = float(range_m)
        self.pose_mlp = mlp(d_model + 4, hidden, d_model)
        self.out = nn.Linear(2 * d_model, d_model)

    def forward(self, tokens: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """tokens [B, N, d] (row-major G x G, rows x, columns y), trajectory [B or 1, K, T, 3]
        (metres / radians, current rear-axle frame) -> [B, K, d]."""
        b = tokens.shape[0]
        traj = trajectory.expand(b, *trajectory.shape[1:])  # [B, K, T, 3]
        sampled, inside = bilinear_sample(tokens, traj[..., :2], self.grid, self.range_m)  # [B, K, T, d], [B, K, T]
        pose = torch.cat([traj[..., :2] / self.range_m, traj[..., 2:3], inside.unsqueeze(-1).to(tokens.dtype)], dim=-1)
        h = self.pose_mlp(torch.cat([sampled, pose], dim=-1))  # [B, K, T, d]
        return self.out(torch.cat([h.amax(dim=2), h.mean(dim=2)], dim=-1))  # [B, K, d]


class RewardModel(StepModule):
    """Per-candidate reward features and heads (WoTE's design).

    Features of candidate k: the pooled conv features of the current BEV B^(0) and of the
    last imagined state B_k^(U) of the candidate's rollout, its ego query e_k (the query
    the rollout started from) and the rollout's final ego query e_k^(U), and, with
    ``trajectory_range_m`` set, the features of B^(0) along the scored trajectory's poses
    (:class:`TrajectoryFeatureNet`), concatenated and fused by an MLP. Heads (one MLP
    each): the imitation logit (softmax over K) and one sigmoid logit per simulator
    sub-metric of ``metrics``.

    in_keys: ("latent", "bev_tokens") [B, N, d], ("latent", "rollout_bev")
    [B, K, U + 1, N, d], ("latent", "rollout_query") [B, K, U + 1, d]; with trajectory
    features also ("latent", "scored_trajectory") [B or 1, K, 8, 3].
    out_keys: ("plan", "imitation_logit") [B, K], ("plan", "metric_logit", m) [B, K] for m in
    ``metrics``.
    """

    def __init__(self, d_model: int, metrics: Sequence[str], conv_channels: int, conv_layers: int, hidden: int, grid: int, *,
                 num_anchors: int | None = None, trajectory_range_m: float | None = None, in_keys=None, out_keys=None) -> None:
        self.metrics = tuple(metrics)
        if in_keys is None:
            in_keys = (LATENT_BEV, LATENT_ROLLOUT_BEV, LATENT_ROLLOUT_QUERY) + ((LATENT_SCORED_TRAJECTORY,) if trajectory_range_m else ())
        super().__init__(in_keys, out_keys if out_keys is not None else [IMITATION_KEY] + [metric_key(m) for m in self.metrics])
        self.bev_net = BEVFeatureNet(d_model, conv_channels, conv_layers, grid)
        self.trajectory_net = TrajectoryFeatureNet(d_model, hidden, grid, trajectory_range_m) if trajectory_range_m else None
        self.fuse = mlp((5 if self.trajectory_net is not None else 4) * d_model, hidden, d_model)
        self.imitation_head = mlp(d_model, hidden, 1)
        self.metric_heads = nn.ModuleDict({m: mlp(d_model, hidden, 1) for m in self.metrics})
        # Per-anchor bias of every head (row 0: imitation, row 1 + i: metric i), [1 + M, K]:
        # candidate k is anchor k (+ its offset), so the heads' bias may depend on the anchor.
        # Zero (no effect) unless set from the metric cache by init_prior.
        self.anchor_prior = None if num_anchors is None else nn.Parameter(torch.zeros(1 + len(self.metrics), int(num_anchors)))

    @torch.no_grad()
    def init_prior(self, metric_means: Mapping[str, torch.Tensor], imitation_prior: torch.Tensor | None = None, *,
                   zero_output: bool = True, eps: float = 1e-3) -> None:
        """Start every head at the prior of the training labels (empirical Bayes).

        ``metric_means[m]`` [K]: mean simulator label of metric m per anchor over the training
        scenes (the metric cache); the sigmoid head of m starts at ``logit(mean)`` (clamped to
        [eps, 1 - eps]). ``imitation_prior`` [K]: mean imitation target per anchor; the
        imitation head starts at its log (up to a constant: softmax = the prior). With
        ``zero_output`` the heads' last linear layers start at zero, so an untrained model
        scores every scene with the prior (it picks the anchor that is best on average, never
        one that is off-road on most training scenes) and training learns the deviation.
        """
        if self.anchor_prior is None:
            raise RuntimeError("RewardModel.init_prior: built without num_anchors (no per-anchor prior)")
        k = self.anchor_prior.shape[1]
        missing = sorted(set(self.metrics) - set(metric_means))
        if missing:
            raise ValueError(f"RewardModel.init_prior: metric_means lacks {missing}")
        rows = [imitation_prior] + [metric_means[m] for m in self.metrics]
        for i, row in enumerate(rows):
            if row is None:
                continue
            row = torch.as_tensor(row, dtype=torch.float32)
            if row.shape != (k,):
                name = "imitation_prior" if i == 0 else f"metric_means[{self.metrics[i - 1]!r}]"
                raise ValueError(f"RewardModel.init_prior: {name}: expected shape [{k}], got {list(row.shape)}")
            if i == 0:
                value = row.clamp_min(1e-12).log()
                value = value - value.mean()
            else:
                value = torch.logit(row.clamp(eps, 1 - eps))
            self.anchor_prior[i] = value
        if zero_output:
            for head in (self.imitation_head, *self.metric_heads.values()):
                nn.init.zeros_(head[-1].weight)
                nn.init.zeros_(head[-1].bias)

    def score_features(self, bev: torch.Tensor, rollout_bev: torch.Tensor, rollout_query: torch.Tensor,
                       trajectory: torch.Tensor | None = None):
        b, k = rollout_query.shape[:2]
        current = self.bev_net(bev).unsqueeze(1).expand(b, k, -1)  # [B, K, d]
        future = self.bev_net(rollout_bev[:, :, -1].flatten(0, 1)).reshape(b, k, -1)  # [B, K, d]
        parts = [current, future, rollout_query[:, :, 0], rollout_query[:, :, -1]]
        if self.trajectory_net is not None:
            if trajectory is None:
                raise ValueError("RewardModel: built with trajectory features, but no scored trajectory was given")
            parts.append(self.trajectory_net(bev, trajectory))  # [B, K, d]
        h = self.fuse(torch.cat(parts, dim=-1))  # [B, K, d]
        imitation = self.imitation_head(h).squeeze(-1)  # [B, K]
        metric_logits = {m: head(h).squeeze(-1) for m, head in self.metric_heads.items()}  # each [B, K]
        if self.anchor_prior is not None:
            if self.anchor_prior.shape[1] != k:
                raise ValueError(f"RewardModel: {k} candidates per scene, but the anchor prior has {self.anchor_prior.shape[1]}")
            imitation = imitation + self.anchor_prior[0]
            metric_logits = {m: v + self.anchor_prior[1 + i] for i, (m, v) in enumerate(metric_logits.items())}
        return imitation, metric_logits

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        imitation, metric_logits = self.score_features(*(tensordict.get(k) for k in self.in_keys))
        tensordict.set(self.out_keys[0], imitation)
        for m, key in zip(self.metrics, self.out_keys[1:], strict=True):
            tensordict.set(key, metric_logits[m])
        return tensordict


class ScoreFusion(StepModule):
    """Fused selection score and the selected trajectory (no parameters).

    score_k = imitation * log softmax_k(imitation_logit) + sum_m log_weights[m] * log s_m
    + sum_weight * log(sum_m sum_coefficients[m] * s_m), s_m = sigmoid(metric logit m).
    WoTE's v1 form: imitation 0.1, log {nc: 0.5, dac: 0.5}, sum_weight 1, sum {ttc: 5,
    comfort: 2, ep: 5}; Hydra-MDP's v2 form: 0.03, {tlc: 0.1, nc: 0.1, dac: 0.9, ddc: 0.2},
    6, {ttc: 7, ep: 7, lk: 3}. The selected trajectory is the candidate of highest score.

    in_keys: ("plan", "imitation_logit"), ("plan", "metric_logit", m) for the metrics the
    weights name, ("plan", "trajectory") [B, K, 8, 3].
    out_keys: ("plan", "score") [B, K], ("plan", "selected") [B, 8, 3].
    """

    def __init__(self, imitation: float, log_weights: Mapping[str, float], sum_weight: float,
                 sum_coefficients: Mapping[str, float], *, trajectory_key=("plan", "trajectory")) -> None:
        self.imitation = float(imitation)
        self.log_weights = {m: float(w) for m, w in log_weights.items()}
        self.sum_weight = float(sum_weight)
        self.sum_coefficients = {m: float(c) for m, c in sum_coefficients.items()}
        names = sorted(set(self.log_weights) | set(self.sum_coefficients))
        super().__init__([IMITATION_KEY, *(metric_key(m) for m in names), trajectory_key], [SCORE_KEY, SELECTED_KEY])
        self._names = names

    def fuse(self, imitation_logit: torch.Tensor, metric_logits: Mapping[str, torch.Tensor]) -> torch.Tensor:
        score = self.imitation * F.log_softmax(imitation_logit, dim=-1)  # [B, K]
        for m, w in self.log_weights.items():
            score = score + w * F.logsigmoid(metric_logits[m])
        if self.sum_coefficients:
            total = sum(c * torch.sigmoid(metric_logits[m]) for m, c in self.sum_coefficients.items())
            score = score + self.sum_weight * torch.log(total.clamp_min(1e-6))
        return score

    @staticmethod
    def select(score: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        best = score.argmax(dim=-1)  # [B]
        return trajectory[torch.arange(trajectory.shape[0], device=trajectory.device), best]  # [B, 8, 3]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        score = self.fuse(tensordict.get(IMITATION_KEY), {m: tensordict.get(metric_key(m)) for m in self._names})
        tensordict.set(SCORE_KEY, score)
        tensordict.set(SELECTED_KEY, self.select(score, tensordict.get(self.in_keys[-1])))
        return tensordict
