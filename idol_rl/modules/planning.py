"""Step 6: the planning decoder and the offset head (candidate = anchor + offset)."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.data.keys import PLAN_STEPS
from idol_rl.modules.common import LATENT_BEV, LATENT_EGO, LATENT_PLAN_FEATURE, LATENT_QUERY_REFINED, StepModule, mlp
from idol_rl.modules.encoders import ANCHOR_KEY

OFFSET_KEY = ("plan", "offset")
TRAJECTORY_KEY = ("plan", "trajectory")
OFFSET_IMITATION_KEY = ("plan", "offset_imitation_logit")


class PlanningDecoder(StepModule):
    """Transformer decoder over the K refined queries (self-attention across candidates,
    cross-attention to the ego feature and the G * G current BEV tokens), then an MLP head
    to a per-anchor offset (8 poses x (dx, dy, dheading); dheading = pi * tanh(.)) and an
    auxiliary offset-imitation logit (trained by L_off-im, not used for selection).

    in_keys: ("latent", "query_refined") [B, K, d], ("latent", "bev_tokens") [B, N, d],
    ("latent", "ego_feature") [B, d], ("plan", "anchor") [B or 1, K, 8, 3].
    out_keys: ("plan", "offset") [B, K, 8, 3], ("plan", "trajectory") [B, K, 8, 3] (m, m, rad,
    current rear-axle frame), ("plan", "offset_imitation_logit") [B, K],
    ("latent", "plan_feature") [B, K, d].
    """

    def __init__(self, d_model: int, layers: int, heads: int, ffn: int, hidden: int, n_bev_tokens: int, dropout: float, *,
                 in_keys=(LATENT_QUERY_REFINED, LATENT_BEV, LATENT_EGO, ANCHOR_KEY),
                 out_keys=(OFFSET_KEY, TRAJECTORY_KEY, OFFSET_IMITATION_KEY, LATENT_PLAN_FEATURE)) -> None:
        super().__init__(in_keys, out_keys)
        layer = nn.TransformerDecoderLayer(d_model, heads, ffn, dropout, activation="gelu", batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.memory_pos = nn.Parameter(torch.zeros(1, 1 + n_bev_tokens, d_model))  # token 0 = ego feature
        nn.init.trunc_normal_(self.memory_pos, std=0.02)
        self.offset_head = mlp(d_model, hidden, PLAN_STEPS * 3)
        self.offset_imitation_head = mlp(d_model, hidden, 1)

    def plan(self, query: torch.Tensor, bev: torch.Tensor, ego: torch.Tensor, anchor: torch.Tensor):
        b, k, _ = query.shape
        memory = torch.cat([ego.unsqueeze(1), bev], dim=1) + self.memory_pos  # [B, 1 + N, d]
        feature = self.decoder(query, memory)  # [B, K, d]
        raw = self.offset_head(feature).reshape(b, k, PLAN_STEPS, 3)
        offset = torch.cat([raw[..., :2], math.pi * torch.tanh(raw[..., 2:])], dim=-1)  # [B, K, 8, 3]
        trajectory = anchor.expand(b, k, PLAN_STEPS, 3) + offset  # [B, K, 8, 3]
        offset_imitation_logit = self.offset_imitation_head(feature).squeeze(-1)  # [B, K]
        return offset, trajectory, offset_imitation_logit, feature

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        outs = self.plan(*(tensordict.get(k) for k in self.in_keys))
        for key, value in zip(self.out_keys, outs, strict=True):
            tensordict.set(key, value)
        return tensordict
