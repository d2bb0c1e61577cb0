"""A selection logit per candidate, learnt from the simulator's scores in reward fine-tuning.

The fused score (:class:`~idol_rl.modules.reward.ScoreFusion`) picks a candidate from the
reward heads' calibrated probabilities. Reward fine-tuning may change *which* candidate is
picked without pushing those probabilities off calibration: the planner adds
``reward.score.selection`` x this head's logit to the fused score, and only this head is
trained by the selection term (:class:`idol_rl.objectives.GroupRelativeSelectionLoss`).

The head starts at zero output (its last layer and its per-anchor bias are zero), so a
pretrained planner selects exactly what it selected before; a checkpoint written before the
head existed loads with a fresh zero-output head (``_fill_missing_head``, a load hook that
says so with a warning; any other missing or unexpected key still fails the strict load).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.modules.common import LATENT_PLAN_FEATURE, StepModule, mlp
from idol_rl.modules.reward import IMITATION_KEY, metric_key

SELECTION_LOGIT_KEY = ("plan", "selection_logit")


class SelectionHead(StepModule):
    """Per-candidate selection logit (module docstring).

    Inputs, all detached (the head learns alone; nothing upstream moves with it): the
    planning decoder's per-candidate feature, the imitation log-probability and the
    sub-metric probabilities of the reward heads. Output: an MLP of their concatenation
    plus a per-anchor bias (candidate k is anchor k + its offset), both zero at the start.

    in_keys: ("latent", "plan_feature") [B, K, d], ("plan", "imitation_logit") [B, K],
    ("plan", "metric_logit", m) [B, K] for m in ``metrics``.
    out_keys: ("plan", "selection_logit") [B, K].
    """

    def __init__(self, d_model: int, metrics: Sequence[str], hidden: int, num_anchors: int) -> None:
        self.metrics = tuple(metrics)
        super().__init__([LATENT_PLAN_FEATURE, IMITATION_KEY, *(metric_key(m) for m in self.metrics)], [SELECTION_LOGIT_KEY])
        self.net = mlp(d_model + 1 + len(self.metrics), hidden, 1)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.anchor_bias = nn.Parameter(torch.zeros(int(num_anchors)))  # [K]
        self.register_load_state_dict_pre_hook(_fill_missing_head)

    def logit(self, feature: torch.Tensor, imitation_logit: torch.Tensor, *metric_logits: torch.Tensor) -> torch.Tensor:
        k = feature.shape[1]
        if self.anchor_bias.shape[0] != k:
            raise ValueError(f"SelectionHead: {k} candidates per scene, but the per-anchor bias has {self.anchor_bias.shape[0]}")
        probs = [torch.sigmoid(v.detach()) for v in metric_logits]  # each [B, K]
        inputs = torch.cat([feature.detach(), imitation_logit.detach().log_softmax(-1)[..., None],
                            torch.stack(probs, -1)], dim=-1)  # [B, K, d + 1 + M]
        return self.net(inputs).squeeze(-1) + self.anchor_bias  # [B, K]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.logit(*(tensordict.get(k) for k in self.in_keys)))
        return tensordict


def _fill_missing_head(head: SelectionHead, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                       error_msgs) -> None:
    """Load pre-hook: a state dict without any of the head's entries gets the head's own
    (zero-output) values, with a warning; a partial head is left to the strict load to report."""
    own = head.state_dict()
    if any(prefix + name in state_dict for name in own):
        return
    warnings.warn(f"the state dict has no selection head ('{prefix}*': a checkpoint written before it existed); "
                  "it starts at zero output, so the planner selects what the checkpoint selected", stacklevel=2)
    for name, value in own.items():
        state_dict[prefix + name] = value.clone()
