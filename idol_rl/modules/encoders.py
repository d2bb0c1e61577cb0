"""Steps 1b and 2: ego-status encoder, anchor encoder and the ego-query builder phi."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch

from idol_rl.data.keys import EGO_STATUS_DIM, PLAN_STEPS
from idol_rl.modules.common import LATENT_ANCHOR, LATENT_EGO, LATENT_QUERY0, StepModule, mlp, transformer_encoder

EGO_STATUS_KEY = ("obs", "ego_status")
ANCHOR_KEY = ("plan", "anchor")


class EgoStatusEncoder(StepModule):
    """Ego status (command one-hot (4), velocity (2) m/s, acceleration (2) m/s^2, body
    frame) -> feature z.

    in_keys: ("obs", "ego_status") [B, 8]. out_keys: ("latent", "ego_feature") [B, d].
    """

    def __init__(self, d_model: int, hidden: int, *, in_keys=(EGO_STATUS_KEY,), out_keys=(LATENT_EGO,)) -> None:
        super().__init__(in_keys, out_keys)
        self.net = mlp(EGO_STATUS_DIM, hidden, d_model)

    def encode(self, ego_status: torch.Tensor) -> torch.Tensor:
        return self.net(ego_status)  # [B, d]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.encode(tensordict.get(self.in_keys[0])))
        return tensordict


class AnchorEncoder(StepModule):
    """Trajectories -> per-trajectory features a_k: an MLP on each trajectory, then
    self-attention across the K trajectories of a scene (WoTE).

    Each pose (x, y, heading) enters as (x / s, y / s, cos heading, sin heading), s =
    ``position_scale_m``, so the heading wrap-around at +-pi is smooth.

    in_keys: ("plan", "anchor") [B or 1, K, 8, 3] (m, m, rad, current rear-axle frame).
    out_keys: ("latent", "anchor_feature") [B or 1, K, d].
    """

    def __init__(self, d_model: int, hidden: int, attention_layers: int, heads: int, ffn: int, position_scale_m: float,
                 dropout: float, *, in_keys=(ANCHOR_KEY,), out_keys=(LATENT_ANCHOR,)) -> None:
        super().__init__(in_keys, out_keys)
        self.position_scale_m = float(position_scale_m)
        self.mlp = mlp(PLAN_STEPS * 4, hidden, d_model)
        self.attention = transformer_encoder(d_model, heads, ffn, attention_layers, dropout) if attention_layers > 0 else None

    def encode(self, trajectory: torch.Tensor) -> torch.Tensor:
        xy = trajectory[..., :2] / self.position_scale_m
        h = trajectory[..., 2:3]
        feats = torch.cat([xy, torch.cos(h), torch.sin(h)], dim=-1).flatten(-2)  # [B, K, 32]
        a = self.mlp(feats)  # [B, K, d]
        return self.attention(a) if self.attention is not None else a

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.encode(tensordict.get(self.in_keys[0])))
        return tensordict


class EgoQueryBuilder(StepModule):
    """phi([z, a_k]): the candidate-specific ego query e_k^(0).

    in_keys: ("latent", "ego_feature") [B, d], ("latent", "anchor_feature") [B or 1, K, d].
    out_keys: ("latent", "ego_query") [B, K, d].
    """

    def __init__(self, d_model: int, hidden: int, *, in_keys=(LATENT_EGO, LATENT_ANCHOR), out_keys=(LATENT_QUERY0,)) -> None:
        super().__init__(in_keys, out_keys)
        self.net = mlp(2 * d_model, hidden, d_model)

    def build(self, ego_feature: torch.Tensor, anchor_feature: torch.Tensor) -> torch.Tensor:
        b, k = ego_feature.shape[0], anchor_feature.shape[-2]
        z = ego_feature.unsqueeze(1).expand(b, k, -1)  # [B, K, d]
        a = anchor_feature.expand(b, k, -1)  # [B, K, d]
        return self.net(torch.cat([z, a], dim=-1))  # [B, K, d]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.build(tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])))
        return tensordict
