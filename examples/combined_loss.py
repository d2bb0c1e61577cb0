"""Compute the combined IDOL objective on a TensorDict of random predictions.

Run: ``python examples/combined_loss.py``. It prints every ``loss_*`` entry (each one a
weighted term) and their sum, which is what a trainer back-propagates.
"""

from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from idol_rl.data.keys import METRICS_V1, NUM_BEV_CLASSES
from idol_rl.objectives import IDOLLoss, total_loss

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "loss" / "idol.yaml"


def main() -> None:
    torch.manual_seed(0)
    B, K, U, H, W = 4, 32, 2, 32, 64  # scenes, candidates, future steps, BEV pixels

    anchor = torch.randn(K, 8, 3)  # the frozen vocabulary (a real one comes from `idol-rl anchors`)
    offset = 0.1 * torch.randn(B, K, 8, 3, requires_grad=True)
    data = TensorDict(
        {
            "plan": {  # what IDOLPlanner writes
                "anchor": anchor,
                "offset": offset,
                "trajectory": anchor + offset,
                "imitation_logit": torch.randn(B, K, requires_grad=True),
                "offset_imitation_logit": torch.randn(B, K, requires_grad=True),
                "metric_logit": {m: torch.randn(B, K, requires_grad=True) for m in METRICS_V1},
                "bev_logits": torch.randn(B, NUM_BEV_CLASSES, H, W, requires_grad=True),
                "bev_future_logits": torch.randn(B, U, NUM_BEV_CLASSES, H, W, requires_grad=True),
            },
            "expert": {"trajectory": torch.randn(B, 8, 3)},
            "candidates": {  # the metric cache: simulator labels of the anchors
                "trajectory": anchor.expand(B, K, 8, 3),
                "label_valid": torch.ones(B, K, dtype=torch.bool),
                **{m: torch.rand(B, K) for m in METRICS_V1},
            },
            "target": {
                "bev_semantic": torch.randint(0, NUM_BEV_CLASSES, (B, H, W)),
                "bev_semantic_future": torch.randint(0, NUM_BEV_CLASSES, (B, U, H, W)),
            },
        },
        batch_size=[],
    )

    loss = IDOLLoss.from_config(OmegaConf.load(CONFIG))
    out = loss(data)
    for key in sorted(k for k in out.keys() if k.startswith("loss_")):
        print(f"{key:16s} {out[key].item():.4f}")
    total = total_loss(out)
    print(f"{'total':16s} {total.item():.4f}")
    total.backward()


if __name__ == "__main__":
    main()
