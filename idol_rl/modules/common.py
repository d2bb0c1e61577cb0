"""Building blocks shared by the planner's steps, and the keys of its latent working state.

The ``LATENT_*`` keys name the intermediate tensors the step modules pass to each other
inside :class:`~idol_rl.modules.IDOLPlanner`; they live in the planner's working
TensorDict only and are not part of the scene contract (the planner writes ``plan`` keys).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

# Working-state keys (shapes with B scenes, K candidates, N = G * G BEV tokens, d channels).
LATENT_BEV = ("latent", "bev_tokens")  # [B, N, d] current latent BEV B^(0)
LATENT_EGO = ("latent", "ego_feature")  # [B, d] ego-status feature z
LATENT_ANCHOR = ("latent", "anchor_feature")  # [B, K, d] a_k
LATENT_QUERY0 = ("latent", "ego_query")  # [B, K, d] e^(0) = phi([z, a_k])
LATENT_QUERY_IN = ("latent", "query_in")  # [B, K, d] e_in^(l), the query rolled out and refined
LATENT_QUERY_REFINED = ("latent", "query_refined")  # [B, K, d] e_bar^(l)
LATENT_ROLLOUT_BEV = ("latent", "rollout_bev")  # [B, K, U + 1, N, d] B^(0..U)
LATENT_ROLLOUT_QUERY = ("latent", "rollout_query")  # [B, K, U + 1, d] e^(0..U)
LATENT_IDM_SPATIAL = ("latent", "idm_spatial")  # [B, K, N, d] S
LATENT_IDM_GLOBAL = ("latent", "idm_global")  # [B, K, d] g
LATENT_ATTENTION = ("latent", "refinement_attention")  # [B, K, N] head-averaged weights
LATENT_PLAN_FEATURE = ("latent", "plan_feature")  # [B, K, d] planning-decoder output
LATENT_SCORED_TRAJECTORY = ("latent", "scored_trajectory")  # [B or 1, K, 8, 3] the trajectories the reward heads score


class StepModule(TensorDictModuleBase):
    """Base of the planner's steps: in_keys / out_keys given at construction."""

    def __init__(self, in_keys, out_keys) -> None:
        super().__init__()
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Two-layer perceptron with GELU."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


def transformer_encoder(d: int, heads: int, ffn: int, layers: int, dropout: float) -> nn.TransformerEncoder:
    """Pre-norm transformer encoder (batch first)."""
    layer = nn.TransformerEncoderLayer(d, heads, ffn, dropout, activation="gelu", batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ModulatedLayerNorm(nn.Module):
    """MLN: LayerNorm without affine parameters, scale and shift predicted from a condition.

    ``y = LN(x) * (1 + scale(c)) + shift(c)``; the projections start at zero so the block
    starts as a plain LayerNorm.
    """

    def __init__(self, d: int, cond_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False)
        self.scale = nn.Linear(cond_dim, d)
        self.shift = nn.Linear(cond_dim, d)
        for lin in (self.scale, self.shift):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.norm(x) * (1.0 + self.scale(cond)) + self.shift(cond)


def grid_coordinates(xy: torch.Tensor, grid: int, range_m: float, center_x_m: float = 0.0) -> torch.Tensor:
    """Continuous (row, col) cell coordinates of points in the LiDAR token grid.

    Rows follow x, ascending from ``center_x_m - range_m``, and columns follow y, ascending
    from ``-range_m`` (NAVSIM's LiDAR histogram layout, whose square is centred on the rear
    axle: ``center_x_m`` 0). Cell ``i`` has its centre at coordinate ``i``.

    Args:
        xy: [..., 2] points (x, y) in metres, current rear-axle frame.
        center_x_m: x of the grid's centre (m); a positive value shifts the square forward.
    Returns:
        [..., 2] (row, col) in cell units.
    """
    cell = 2.0 * range_m / grid
    origin = xy.new_tensor([center_x_m - range_m, -range_m])
    return (xy - origin) / cell - 0.5


def bilinear_splat_weights(xy: torch.Tensor, grid: int, range_m: float, center_x_m: float = 0.0) -> torch.Tensor:
    """Weights that spread a point over its 4 nearest token cells (bilinear).

    Cells outside the grid are dropped (a pose beyond the LiDAR range injects less).

    Args:
        xy: [..., 2] points in metres, current rear-axle frame.
    Returns:
        [..., grid * grid] weights, row-major over (row = x, col = y), summing to <= 1.
    """
    rc = grid_coordinates(xy, grid, range_m, center_x_m)  # [..., 2]
    base = torch.floor(rc)
    frac = rc - base  # [..., 2]
    weights = xy.new_zeros(*xy.shape[:-1], grid * grid)
    for dr in (0, 1):
        for dc in (0, 1):
            r = base[..., 0] + dr
            c = base[..., 1] + dc
            w = (frac[..., 0] if dr else 1 - frac[..., 0]) * (frac[..., 1] if dc else 1 - frac[..., 1])
            inside = (r >= 0) & (r < grid) & (c >= 0) & (c < grid)
            idx = (r.clamp(0, grid - 1) * grid + c.clamp(0, grid - 1)).long()
            weights = weights.scatter_add(-1, idx.unsqueeze(-1), (w * inside).unsqueeze(-1))
    return weights


def bilinear_sample(tokens: torch.Tensor, xy: torch.Tensor, grid: int, range_m: float,
                    center_x_m: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a token grid at points (bilinear): the adjoint of :func:`bilinear_splat_weights`.

    A point reads the 4 cells nearest to it with the same weights a splat there would
    write (cells outside the grid read zero), so ``sample(x) == splat_weights(x) @ tokens``.

    Args:
        tokens: [B, G * G, d], row-major over (row = x, col = y) as the LiDAR grid.
        xy: [B, ..., 2] points in metres, current rear-axle frame.
    Returns:
        ([B, ..., d] features, [B, ...] bool: the point lies within the grid's extent).
    """
    b, n, d = tokens.shape
    rc = grid_coordinates(xy, grid, range_m, center_x_m)  # [B, ..., 2]
    # grid_sample's x indexes the width (columns = y), its y the height (rows = x); with
    # align_corners -1 / +1 are the centres of the first / last cells, as in grid_coordinates
    norm = rc.flip(-1) * (2.0 / max(grid - 1, 1)) - 1.0
    image = tokens.transpose(1, 2).reshape(b, d, grid, grid)
    out = nn.functional.grid_sample(image, norm.reshape(b, -1, 1, 2), mode="bilinear", padding_mode="zeros",
                                    align_corners=True)  # [B, d, P, 1]
    inside = ((rc >= -0.5) & (rc <= grid - 0.5)).all(-1)
    return out[..., 0].transpose(1, 2).reshape(*xy.shape[:-1], d), inside

