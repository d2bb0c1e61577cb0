"""Step 3: the latent BEV world model (imagined rollout of each candidate)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.data.keys import PLAN_DT, PLAN_STEPS
from idol_rl.modules.common import (
    LATENT_BEV,
    LATENT_QUERY_IN,
    LATENT_ROLLOUT_BEV,
    LATENT_ROLLOUT_QUERY,
    StepModule,
    bilinear_splat_weights,
    transformer_encoder,
)
from idol_rl.modules.encoders import ANCHOR_KEY


def future_pose_indices(steps: int) -> list[int]:
    """Plan-pose index of each imagined state u = 1..U: state u is at t = u * 4 s / U."""
    stride = PLAN_STEPS // steps
    return [u * stride - 1 for u in range(1, steps + 1)]


def future_times_s(steps: int) -> list[float]:
    """Times (s) of the imagined states u = 1..U; the future BEV targets must be at these."""
    return [(i + 1) * PLAN_DT for i in future_pose_indices(steps)]


class LatentWorldModel(StepModule):
    """Imagines U future latent BEV states for every candidate.

    Step u (u = 0..U-1) takes (e^(u), B^(u)), splats e^(u) onto the 4 BEV cells nearest
    the candidate's pose at time t_u (bilinear weights; t_0 = 0 is the ego origin, t_u for
    u >= 1 is the trajectory pose of state u, so the query is re-injected where the ego is
    imagined to be), prepends e^(u) as an extra token, and runs a transformer; output token
    0 is e^(u+1), the others B^(u+1). B^(0) is the backbone's BEV, shared by all K.

    in_keys: ("latent", "bev_tokens") [B, N, d]; ("latent", "query_in") [B, K, d];
    ("plan", "anchor") [B or 1, K, 8, 3] (the trajectory whose poses guide re-injection).
    out_keys: ("latent", "rollout_bev") [B, K, U + 1, N, d], ("latent", "rollout_query")
    [B, K, U + 1, d] (index 0 holds the inputs).
    """

    def __init__(self, d_model: int, steps: int, layers: int, heads: int, ffn: int, grid: int, lidar_range_m: float,
                 dropout: float, *, lidar_center_x_m: float = 0.0, in_keys=(LATENT_BEV, LATENT_QUERY_IN, ANCHOR_KEY),
                 out_keys=(LATENT_ROLLOUT_BEV, LATENT_ROLLOUT_QUERY)) -> None:
        super().__init__(in_keys, out_keys)
        self.steps = steps
        self.grid = grid
        self.lidar_range_m = float(lidar_range_m)
        self.lidar_center_x_m = float(lidar_center_x_m)
        self.pose_indices = future_pose_indices(steps)
        self.transformer = transformer_encoder(d_model, heads, ffn, layers, dropout)
        self.pos = nn.Parameter(torch.zeros(1, 1 + grid * grid, d_model))  # token 0 = ego query
        self.step_embedding = nn.Parameter(torch.zeros(steps, d_model))  # which imagined step this is
        nn.init.trunc_normal_(self.pos, std=0.02)
        nn.init.trunc_normal_(self.step_embedding, std=0.02)

    def injection_points(self, trajectory: torch.Tensor) -> torch.Tensor:
        """[B or 1, K, 8, 3] -> [B or 1, K, U, 2]: where step u injects (origin for u = 0)."""
        origin = trajectory.new_zeros(*trajectory.shape[:-2], 1, 2)
        later = trajectory[..., self.pose_indices[:-1], :2]  # poses of states 1..U-1
        return torch.cat([origin, later], dim=-2)

    def rollout(self, bev: torch.Tensor, query: torch.Tensor, trajectory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, k, d = query.shape
        n = bev.shape[1]
        weights = bilinear_splat_weights(self.injection_points(trajectory), self.grid, self.lidar_range_m,
                                         self.lidar_center_x_m)  # [B|1, K, U, N]
        weights = weights.expand(b, k, self.steps, n).reshape(b * k, self.steps, n)
        state = bev.unsqueeze(1).expand(b, k, n, d).reshape(b * k, n, d)  # [BK, N, d]
        e = query.reshape(b * k, d)
        states, queries = [state], [e]
        for u in range(self.steps):
            injected = state + weights[:, u, :, None] * e[:, None, :]  # [BK, N, d]
            tokens = torch.cat([(e + self.step_embedding[u])[:, None], injected], dim=1) + self.pos  # [BK, 1 + N, d]
            out = self.transformer(tokens)
            e, state = out[:, 0], out[:, 1:]
            states.append(state)
            queries.append(e)
        rollout_bev = torch.stack(states, dim=1).reshape(b, k, self.steps + 1, n, d)
        rollout_query = torch.stack(queries, dim=1).reshape(b, k, self.steps + 1, d)
        return rollout_bev, rollout_query

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        bev, query = self.rollout(*(tensordict.get(k) for k in self.in_keys))
        tensordict.set(self.out_keys[0], bev)
        tensordict.set(self.out_keys[1], query)
        return tensordict
