"""Step 1a: the TransFuser scene encoder (camera + LiDAR -> 8 x 8 x d latent BEV tokens)."""

from __future__ import annotations

from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.modules.common import LATENT_BEV, StepModule, transformer_encoder

CAMERA_KEY = ("obs", "camera")
LIDAR_KEY = ("obs", "lidar")
# torchvision / timm ImageNet statistics: the ResNets' pretrained weights expect them.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def load_resnet_weights(model: nn.Module, path: str | Path) -> None:
    """Load a local timm / torchvision ResNet state dict into ``model`` (strict).

    The classifier (``fc.*``) is dropped; a stem convolution saved for another number of
    input channels is adapted the way timm does (summed to 1 channel, or repeated), so
    ImageNet RGB weights can start the 1-channel LiDAR branch. Nothing is downloaded.

    Raises:
        FileNotFoundError: the file does not exist.
        RuntimeError: the keys or shapes do not match (names them).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights file '{path}' not found (weights are never downloaded; give a local file)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = model.state_dict()
    w = state.get("conv1.weight")
    if w is not None and "conv1.weight" in own and w.shape[1] != own["conv1.weight"].shape[1]:
        cin = own["conv1.weight"].shape[1]
        if cin == 1:
            w = w.sum(dim=1, keepdim=True)
        else:
            reps = -(-cin // w.shape[1])
            w = w.repeat(1, reps, 1, 1)[:, :cin] * (w.shape[1] / cin)
        state["conv1.weight"] = w
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise RuntimeError(f"backbone weights '{path}' do not fit the branch: missing {sorted(missing)}, unexpected {sorted(unexpected)}")


class FusionTransformer(nn.Module):
    """One TransFuser fusion scale: camera and LiDAR tokens through a shared transformer."""

    def __init__(self, channels: int, n_camera: int, n_lidar: int, layers: int, heads: int, mlp_ratio: int, dropout: float) -> None:
        super().__init__()
        self.n_camera = n_camera
        self.pos = nn.Parameter(torch.zeros(1, n_camera + n_lidar, channels))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.blocks = transformer_encoder(channels, heads, channels * mlp_ratio, layers, dropout)
        self.norm = nn.LayerNorm(channels)

    def forward(self, cam: torch.Tensor, lid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """cam: [B, C, hc, wc], lid: [B, C, hl, wl] pooled maps -> the same shapes, fused."""
        b, c, hc, wc = cam.shape
        hl, wl = lid.shape[-2:]
        tokens = torch.cat([cam.flatten(2), lid.flatten(2)], dim=2).transpose(1, 2)  # [B, n_cam + n_lid, C]
        tokens = self.norm(self.blocks(tokens + self.pos))
        cam_out = tokens[:, : self.n_camera].transpose(1, 2).reshape(b, c, hc, wc)
        lid_out = tokens[:, self.n_camera :].transpose(1, 2).reshape(b, c, hl, wl)
        return cam_out, lid_out


class TransFuserBackbone(StepModule):
    """TransFuser scene encoder.

    Two timm ResNets (created with ``pretrained=False``; optional local weights) encode the
    camera image and the LiDAR BEV histogram; after each of the 4 stages both maps are
    average-pooled to fixed token grids, fused by a transformer and the fused tokens are
    upsampled and added back to each branch. The last LiDAR map (G x G x C4) goes through
    a 1x1 convolution to ``d`` channels: the current latent BEV, G * G tokens, row-major
    over (row = x, col = y) as the LiDAR grid.

    in_keys: ("obs", "camera") uint8 [B, 3, H_cam, W_cam] RGB, ("obs", "lidar") float
    [B, 1, H_lidar, W_lidar]. out_keys: ("latent", "bev_tokens") [B, G * G, d].
    """

    def __init__(self, *, architecture: str, channels: list[int], output_stride: int,
                 camera_anchors: list[int], lidar_anchors: list[int], fusion_layers: int, fusion_heads: int,
                 fusion_mlp_ratio: int, d_model: int, dropout: float, camera_weights: str | None = None,
                 lidar_weights: str | None = None, in_keys=(CAMERA_KEY, LIDAR_KEY), out_keys=(LATENT_BEV,)) -> None:
        super().__init__(in_keys, out_keys)
        kwargs = dict(pretrained=False, num_classes=0, global_pool="", channels=tuple(channels),
                      output_stride=output_stride)
        try:
            self.camera_encoder = timm.create_model(architecture, in_chans=3, **kwargs)
            self.lidar_encoder = timm.create_model(architecture, in_chans=1, **kwargs)
        except (TypeError, RuntimeError) as err:  # not a timm ResNet (no channels / output_stride)
            raise ValueError(f"backbone.architecture='{architecture}' must be a timm ResNet (resnet18, resnet34, ...): {err}") from err
        if camera_weights:
            load_resnet_weights(self.camera_encoder, camera_weights)
        if lidar_weights:
            load_resnet_weights(self.lidar_encoder, lidar_weights)
        self.camera_anchors = tuple(camera_anchors)
        self.lidar_anchors = tuple(lidar_anchors)
        n_cam = camera_anchors[0] * camera_anchors[1]
        n_lid = lidar_anchors[0] * lidar_anchors[1]
        self.fusions = nn.ModuleList(
            FusionTransformer(c, n_cam, n_lid, fusion_layers, fusion_heads, fusion_mlp_ratio, dropout) for c in channels
        )
        # TransFuser maps LiDAR channels to camera channels around each fusion (and back), so
        # the two branches may differ; kept for equal branches too, as NAVSIM's backbone does.
        self.lidar_to_camera = nn.ModuleList(nn.Conv2d(c, c, kernel_size=1) for c in channels)
        self.camera_to_lidar = nn.ModuleList(nn.Conv2d(c, c, kernel_size=1) for c in channels)
        self.bev_proj = nn.Conv2d(channels[-1], d_model, kernel_size=1)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @staticmethod
    def _stem(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        return net.maxpool(net.act1(net.bn1(net.conv1(x))))

    def encode(self, camera: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        """camera uint8 [B, 3, H, W], lidar [B, 1, H, W] -> BEV tokens [B, G * G, d]."""
        cam = (camera.float() / 255.0 - self.mean) / self.std  # [B, 3, H_cam, W_cam]
        cam = self._stem(self.camera_encoder, cam)
        lid = self._stem(self.lidar_encoder, lidar.float())
        stages = ("layer1", "layer2", "layer3", "layer4")
        for i, name in enumerate(stages):
            cam = getattr(self.camera_encoder, name)(cam)
            lid = getattr(self.lidar_encoder, name)(lid)
            cam_pool = F.adaptive_avg_pool2d(cam, self.camera_anchors)
            lid_pool = self.lidar_to_camera[i](F.adaptive_avg_pool2d(lid, self.lidar_anchors))
            cam_out, lid_out = self.fusions[i](cam_pool, lid_pool)
            lid = lid + F.interpolate(self.camera_to_lidar[i](lid_out), size=lid.shape[-2:], mode="bilinear", align_corners=False)
            if i < len(stages) - 1:  # the camera map after the last fusion feeds nothing
                cam = cam + F.interpolate(cam_out, size=cam.shape[-2:], mode="bilinear", align_corners=False)
        bev = self.bev_proj(lid)  # [B, d, G, G]
        return bev.flatten(2).transpose(1, 2)  # [B, G * G, d]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.encode(tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])))
        return tensordict
