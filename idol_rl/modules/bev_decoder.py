"""Step 8: the BEV semantic decoder (current and imagined future latent BEV -> class logits)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.data.keys import NUM_BEV_CLASSES
from idol_rl.modules.common import LATENT_BEV, StepModule

BEV_LOGITS_KEY = ("plan", "bev_logits")


class BEVSemanticDecoder(StepModule):
    """Latent BEV tokens -> logits of the 8 BEV classes on the target map.

    The G x G token grid (covering the LiDAR square, rows = x, columns = y) is upsampled
    (``lidar_center_x_m`` - ``lidar_range_m`` .. + ``lidar_range_m`` along x, +-``lidar_range_m``
    along y) is upsampled by x2 stages of conv + GELU, classified by a 1x1 convolution, and the map is resampled
    (bilinear) at the pixel centres of the target map: rows along x over
    ``bev_x_range_m``, columns along y over ``bev_y_range_m`` (NAVSIM: 128 x 256 at
    0.25 m/px, 32 m ahead, +-32 m sideways). The same decoder reads the current state and
    every imagined future state.

    in_keys: ("latent", "bev_tokens") [B, N, d]. out_keys: ("plan", "bev_logits")
    [B, 8, H_bev, W_bev].
    """

    def __init__(self, d_model: int, channels: list[int], grid: int, lidar_range_m: float, bev_x_range_m: list[float],
                 bev_y_range_m: list[float], bev_size: list[int], *, lidar_center_x_m: float = 0.0, in_keys=(LATENT_BEV,),
                 out_keys=(BEV_LOGITS_KEY,)) -> None:
        super().__init__(in_keys, out_keys)
        self.grid = grid
        layers: list[nn.Module] = []
        prev = d_model
        for c in channels:
            layers += [nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False), nn.Conv2d(prev, c, 3, padding=1), nn.GELU()]
            prev = c
        self.net = nn.Sequential(*layers)
        self.classifier = nn.Conv2d(prev, NUM_BEV_CLASSES, 1)
        h, w = bev_size
        x = bev_x_range_m[0] + (torch.arange(h) + 0.5) * (bev_x_range_m[1] - bev_x_range_m[0]) / h  # [H] pixel-centre x
        y = bev_y_range_m[0] + (torch.arange(w) + 0.5) * (bev_y_range_m[1] - bev_y_range_m[0]) / w  # [W] pixel-centre y
        # grid_sample wants (horizontal = column = y, vertical = row = x) in [-1, 1] of the LiDAR square.
        gx, gy = torch.meshgrid((x - lidar_center_x_m) / lidar_range_m, y / lidar_range_m, indexing="ij")
        self.register_buffer("sample_grid", torch.stack([gy, gx], dim=-1).unsqueeze(0), persistent=False)  # [1, H, W, 2]

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """[M, N, d] -> [M, 8, H_bev, W_bev]."""
        m, n, d = tokens.shape
        x = tokens.transpose(1, 2).reshape(m, d, self.grid, self.grid)
        logits = self.classifier(self.net(x))  # [M, 8, G * 2^s, G * 2^s] over the LiDAR square
        grid = self.sample_grid.expand(m, -1, -1, -1)
        return F.grid_sample(logits, grid, mode="bilinear", padding_mode="border", align_corners=False)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.decode(tensordict.get(self.in_keys[0])))
        return tensordict
