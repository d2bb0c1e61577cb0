"""L_map: BEV semantic supervision of the current and the imagined future latent BEV."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.objectives.common import IDOLLossModule, InputReader, Reduction, key_name, masked_mean


class BEVSemanticLoss(IDOLLossModule):
    """BEV semantic loss, L_map (MODEL_AND_LOSSES.md, "Objective").

    Pixel-wise cross-entropy, or the focal loss ``-(1 - p_t)^gamma log p_t`` of Lin et al.
    when ``focal_gamma > 0`` (``focal_gamma = 0`` *is* the cross-entropy), between the
    decoded logits and the semantic targets (classes 0..7, idol_rl.data.keys), averaged over
    the pixels of each scene that are not ``ignore_index`` (and, for the future maps, over
    the U imagined steps). Current and future maps are two terms with their own weights
    (WoTE: 10 and 0.1) and their own ``loss_*`` entries; a weight of 0 drops the term and
    its entries are not read.

    Keyword Args:
        focal_gamma (float): focusing parameter, >= 0 (default 0: cross-entropy; 2: focal).
        current_weight (float): weight of the current map, >= 0 (default 10.0).
        future_weight (float): weight of the future maps, >= 0 (default 0.1).
        ignore_index (int): target value that is not supervised (default -100).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes; scenes
            with no supervised pixel do not contribute.

    Output entries: ``loss_map`` and ``loss_map_future`` (weighted); diagnostics
    ``map_current`` / ``map_future`` (unweighted) and ``map_accuracy`` /
    ``map_future_accuracy`` (pixel accuracy on supervised pixels).

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import BEVSemanticLoss
        >>> B, U, C, H, W = 2, 2, 8, 16, 32
        >>> data = TensorDict({
        ...     "plan": {"bev_logits": torch.zeros(B, C, H, W, requires_grad=True),
        ...              "bev_future_logits": torch.zeros(B, U, C, H, W, requires_grad=True)},
        ...     "target": {"bev_semantic": torch.randint(0, C, (B, H, W)),
        ...                "bev_semantic_future": torch.randint(0, C, (B, U, H, W))},
        ... }, batch_size=[])
        >>> out = BEVSemanticLoss(current_weight=1.0, future_weight=0.5)(data)
        >>> math.isclose(out["map_current"].item(), math.log(C), rel_tol=1e-6)  # uniform logits
        True
        >>> math.isclose(out["loss_map_future"].item(), 0.5 * math.log(C), rel_tol=1e-6)
        True
        >>> (out["loss_map"] + out["loss_map_future"]).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            bev_logits: current-map logits, ``[B, C, H, W]``.
            bev_target: current-map classes, ``[B, H, W]`` int64.
            bev_future_logits: future-map logits, ``[B, U, C, H, W]``.
            bev_future_target: future-map classes, ``[B, U, H, W]`` int64.
        """

        bev_logits: NestedKey = ("plan", "bev_logits")
        bev_target: NestedKey = ("target", "bev_semantic")
        bev_future_logits: NestedKey = ("plan", "bev_future_logits")
        bev_future_target: NestedKey = ("target", "bev_semantic_future")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        focal_gamma: float = 0.0,
        current_weight: float = 10.0,
        future_weight: float = 0.1,
        ignore_index: int = -100,
        reduction: Reduction | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        for name, value in (("focal_gamma", focal_gamma), ("current_weight", current_weight), ("future_weight", future_weight)):
            if not float(value) >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if current_weight == 0 and future_weight == 0:
            raise ValueError("current_weight and future_weight are both 0: disable the term by its weight in IDOLLoss")
        self.focal_gamma = float(focal_gamma)
        self.current_weight = float(current_weight)
        self.future_weight = float(future_weight)
        self.ignore_index = int(ignore_index)
        out = []
        if self.current_weight > 0:
            out += ["loss_map", "map_current", "map_accuracy"]
        if self.future_weight > 0:
            out += ["loss_map_future", "map_future", "map_future_accuracy"]
        self.out_keys = out

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys: list[NestedKey] = []
        if self.current_weight > 0:
            keys += [k.bev_logits, k.bev_target]
        if self.future_weight > 0:
            keys += [k.bev_future_logits, k.bev_future_target]
        return keys

    def _pixel_loss(self, logits: torch.Tensor, target: torch.Tensor, target_key: NestedKey):
        """Per-scene loss ``[B]``, supervised-pixel counts ``[B]`` and accuracy of ``[B, C, P]`` logits."""
        n_classes = logits.shape[1]
        supervised = target != self.ignore_index  # [B, P]
        bad = supervised & ((target < 0) | (target >= n_classes))
        if bad.any():
            raise ValueError(
                f"'{key_name(target_key)}': classes must lie in [0, {n_classes}) or equal ignore_index="
                f"{self.ignore_index}, got {target[bad][:4].tolist()}"
            )
        safe = torch.where(supervised, target, torch.zeros_like(target))  # [B, P]
        pixel = F.cross_entropy(logits, safe, reduction="none")  # [B, P], -log p_t (fused kernel)
        if self.focal_gamma > 0:
            pixel = (1 - (-pixel).exp()).pow(self.focal_gamma) * pixel
        pixel = torch.where(supervised, pixel, torch.zeros_like(pixel))
        count = supervised.sum(-1)  # [B]
        per_scene = pixel.sum(-1) / count.clamp_min(1)
        # Hit = the target's logit is the largest (ties count); amax is ~100x faster than
        # argmax over the class dimension of a [B, C, P] tensor on CPU.
        with torch.no_grad():
            target_logit = logits.gather(1, safe[:, None]).squeeze(1)  # [B, P]
            hit = (target_logit >= logits.amax(1)).float()
        return per_scene, count, masked_mean(hit, supervised)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        out: dict[str, torch.Tensor] = {}
        if self.current_weight > 0:
            logits = read.get(k.bev_logits, ("B", "C", "H", "W"))  # [B, C, H, W]
            target = read.get(k.bev_target, ("B", "H", "W"), kind="int")  # [B, H, W]
            per_scene, count, accuracy = self._pixel_loss(logits.flatten(2), target.flatten(1), k.bev_target)
            value = self.reduce_scenes(per_scene, count > 0)
            out.update(loss_map=self.current_weight * value, map_current=value.detach(), map_accuracy=accuracy)
        if self.future_weight > 0:
            logits = read.get(k.bev_future_logits, ("B", "U", "C", "H", "W"))  # [B, U, C, H, W]
            target = read.get(k.bev_future_target, ("B", "U", "H", "W"), kind="int")  # [B, U, H, W]
            # Pixels of the U steps of one scene pool into one per-scene mean.
            flat_logits = logits.transpose(1, 2).flatten(2)  # [B, C, U*H*W]
            per_scene, count, accuracy = self._pixel_loss(flat_logits, target.flatten(1), k.bev_future_target)
            value = self.reduce_scenes(per_scene, count > 0)
            out.update(loss_map_future=self.future_weight * value, map_future=value.detach(), map_future_accuracy=accuracy)
        return TensorDict(out, batch_size=[])
