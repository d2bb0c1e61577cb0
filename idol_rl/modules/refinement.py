"""Step 5: closed-loop query refinement with the inverse-dynamics features."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.modules.common import (
    LATENT_ATTENTION,
    LATENT_IDM_GLOBAL,
    LATENT_IDM_SPATIAL,
    LATENT_QUERY0,
    LATENT_QUERY_IN,
    LATENT_QUERY_REFINED,
    ModulatedLayerNorm,
    StepModule,
    mlp,
)


class ReAnchor(StepModule):
    """Re-anchoring for iterations l >= 1: e_in^(l) = MLN_cl(e^(0), e_bar^(l-1)).

    The refined query conditions a modulated LayerNorm of the original query, so every
    iteration restarts from the candidate's own query and cannot drift from its anchor.

    in_keys: ("latent", "ego_query") [B, K, d], ("latent", "query_refined") [B, K, d].
    out_keys: ("latent", "query_in") [B, K, d].
    """

    def __init__(self, d_model: int, *, in_keys=(LATENT_QUERY0, LATENT_QUERY_REFINED), out_keys=(LATENT_QUERY_IN,)) -> None:
        super().__init__(in_keys, out_keys)
        self.mln = ModulatedLayerNorm(d_model, d_model)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.mln(tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])))
        return tensordict


class GlobalFusion(nn.Module):
    """Fuses the global dynamics g into the query: ``additive`` e + W g, ``concat_mlp``
    e + MLP([e, g]), ``mln`` MLN(e, g) (paper default)."""

    def __init__(self, d_model: int, mode: str) -> None:
        super().__init__()
        self.mode = mode
        if mode == "additive":
            self.net = nn.Linear(d_model, d_model)
        elif mode == "concat_mlp":
            self.net = mlp(2 * d_model, d_model, d_model)
        else:
            self.net = ModulatedLayerNorm(d_model, d_model)

    def forward(self, e: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        if self.mode == "additive":
            return e + self.net(g)
        if self.mode == "concat_mlp":
            return e + self.net(torch.cat([e, g], dim=-1))
        return self.net(e, g)


class ClosedLoopRefinement(StepModule):
    """One refinement iteration: e_tilde = LN(e_in + CrossAttn(e_in, S + P, S)) (spatial
    branch; P a learned embedding of the G x G cells, so the query can attend by place),
    e_bar = fuse(e_tilde, g) (global branch); a branch switched off is the identity and
    has no parameters.

    in_keys: ("latent", "query_in") [B, K, d], ("latent", "idm_spatial") [B, K, N, d],
    ("latent", "idm_global") [B, K, d] (only with the global branch).
    out_keys: ("latent", "query_refined") [B, K, d], ("latent", "refinement_attention")
    [B, K, N] (cross-attention weights averaged over heads; zeros without the spatial
    branch).
    """

    def __init__(self, d_model: int, heads: int, spatial_branch: bool, global_branch: bool, global_fusion: str,
                 n_tokens: int, dropout: float, *, in_keys=None, out_keys=(LATENT_QUERY_REFINED, LATENT_ATTENTION)) -> None:
        if in_keys is None:
            in_keys = (LATENT_QUERY_IN, LATENT_IDM_SPATIAL) + ((LATENT_IDM_GLOBAL,) if global_branch else ())
        super().__init__(in_keys, out_keys)
        self.cross_attention = nn.MultiheadAttention(d_model, heads, dropout=dropout, batch_first=True) if spatial_branch else None
        self.norm = nn.LayerNorm(d_model) if spatial_branch else None
        self.key_pos = None
        if spatial_branch:
            self.key_pos = nn.Parameter(torch.zeros(1, n_tokens, d_model))
            nn.init.trunc_normal_(self.key_pos, std=0.02)
        self.global_fusion = GlobalFusion(d_model, global_fusion) if global_branch else None

    def refine(self, query: torch.Tensor, spatial: torch.Tensor, glob: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        b, k, d = query.shape
        n = spatial.shape[2]
        e = query
        if self.cross_attention is not None:
            q = query.reshape(b * k, 1, d)
            mem = spatial.reshape(b * k, n, d)
            attended, weights = self.cross_attention(q, mem + self.key_pos, mem, need_weights=True, average_attn_weights=True)
            e = self.norm(q + attended).reshape(b, k, d)
            attention = weights.reshape(b, k, n)
        else:
            attention = spatial.new_zeros(b, k, n)
        if self.global_fusion is not None:
            e = self.global_fusion(e, glob)
        return e, attention

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        e, attention = self.refine(*(tensordict.get(k) for k in self.in_keys))
        tensordict.set(self.out_keys[0], e)
        tensordict.set(self.out_keys[1], attention)
        return tensordict
