"""Step 4: the inverse dynamics model (what changed between imagined states)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.modules.common import LATENT_IDM_GLOBAL, LATENT_IDM_SPATIAL, LATENT_ROLLOUT_BEV, StepModule, mlp


class ResidualMLPBlock(nn.Module):
    """x + MLP(LN(x)), per token."""

    def __init__(self, d: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.mlp = mlp(d, hidden, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mlp(self.norm(x))


class InverseDynamicsModel(StepModule):
    """Lightweight per-cell MLP over windows of consecutive imagined states.

    For each window w = (B^(w), .., B^(w+T-1)) of T = ``frames`` states (T = 2: the
    adjacent pairs of the paper), the per-cell features enter a fusion MLP to d, then
    ``residual_blocks`` residual MLP blocks keep the G x G layout: the spatial dynamics map
    S^(w); its mean over the cells, through a LayerNorm and a linear layer, is the global
    dynamics g^(w). S and g are averaged over the U + 2 - T windows.

    ``transition`` chooses what the MLP sees (the paper's transition-modelling ablation):
    ``idm`` the T states concatenated on channels, ``latent_difference`` the T - 1
    consecutive differences B^(u+1) - B^(u), ``future_state_only`` the last state only.

    ``global_output=False`` (the refinement's global branch is off) drops g and its head.

    in_keys: ("latent", "rollout_bev") [B, K, U + 1, N, d].
    out_keys: ("latent", "idm_spatial") [B, K, N, d], ("latent", "idm_global") [B, K, d].
    """

    def __init__(self, d_model: int, frames: int, transition: str, hidden: int, residual_blocks: int,
                 global_output: bool = True, *, in_keys=(LATENT_ROLLOUT_BEV,), out_keys=None) -> None:
        if out_keys is None:
            out_keys = (LATENT_IDM_SPATIAL, LATENT_IDM_GLOBAL) if global_output else (LATENT_IDM_SPATIAL,)
        super().__init__(in_keys, out_keys)
        self.frames = frames
        self.transition = transition
        in_dim = {"idm": frames, "latent_difference": frames - 1, "future_state_only": 1}[transition] * d_model
        self.fusion = mlp(in_dim, hidden, d_model)
        self.blocks = nn.Sequential(*(ResidualMLPBlock(d_model, hidden) for _ in range(residual_blocks)))
        self.global_head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, d_model)) if global_output else None

    def transition_input(self, window: torch.Tensor) -> torch.Tensor:
        """[M, T, N, d] window of states -> [M, N, in_dim] MLP input."""
        if self.transition == "idm":
            parts = window.unbind(1)
        elif self.transition == "latent_difference":
            parts = (window[:, 1:] - window[:, :-1]).unbind(1)
        else:
            parts = (window[:, -1],)
        return torch.cat(parts, dim=-1)

    def infer(self, rollout_bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, k, s, n, d = rollout_bev.shape
        states = rollout_bev.reshape(b * k, s, n, d)
        n_windows = s - self.frames + 1
        # All windows in one batch: [BK * W, T, N, d]
        windows = torch.stack([states[:, w : w + self.frames] for w in range(n_windows)], dim=1).flatten(0, 1)
        spatial = self.blocks(self.fusion(self.transition_input(windows)))  # [BK * W, N, d]
        glob = None
        if self.global_head is not None:
            glob = self.global_head(spatial.mean(dim=1)).reshape(b, k, n_windows, d).mean(dim=2)  # [B, K, d]
        spatial = spatial.reshape(b, k, n_windows, n, d).mean(dim=2)  # [B, K, N, d]
        return spatial, glob

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        spatial, glob = self.infer(tensordict.get(self.in_keys[0]))
        tensordict.set(self.out_keys[0], spatial)
        if glob is not None:
            tensordict.set(self.out_keys[1], glob)
        return tensordict
