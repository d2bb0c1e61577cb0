"""A selection logit per candidate, learnt from the simulator's scores in reward fine-tuning.

The fused score (:class:`~idol_rl.modules.reward.ScoreFusion`) picks a candidate from the
reward heads' calibrated probabilities. Reward fine-tuning may change *which* candidate is
picked without pushing those probabilities off calibration: the planner adds
``reward.score.selection`` x this head's logit to the fused score, and only this head is
trained by the selection term (:class:`idol_rl.objectives.GroupRelativeSelectionLoss`).

The head starts at zero output (its last layer and its per-anchor bias are zero), so a
pretrained planner selects exactly what it selected before. A checkpoint written before the
head existed, or with an untrained (zero-output) head of another layout, loads with a fresh
zero-output head (``_fill_untrained_head``, a load hook that says so with a warning: the
planner's function is unchanged either way); a *trained* head that does not fit, or any
other missing or unexpected key, still fails the strict load.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.data.keys import NUM_BEV_CLASSES
from idol_rl.modules.bev_decoder import BEV_LOGITS_KEY
from idol_rl.modules.common import LATENT_PLAN_FEATURE, StepModule, mlp
from idol_rl.modules.encoders import EGO_STATUS_KEY
from idol_rl.modules.planning import TRAJECTORY_KEY
from idol_rl.modules.reward import IMITATION_KEY, SemanticPathNet, metric_key

SELECTION_LOGIT_KEY = ("plan", "selection_logit")


class SelectionHead(StepModule):
    """Per-candidate selection logit (module docstring).

    Inputs, all detached (the head learns alone; nothing upstream moves with it): the
    planning decoder's per-candidate feature, the imitation log-probability and the
    sub-metric probabilities of the reward heads, and what the planner's own BEV semantic
    prediction shows under the ego box along the candidate *as executed* (anchor + offset;
    :class:`~idol_rl.modules.reward.SemanticPathNet`: learnt path features and the largest
    off-road / object probability on the path). The reward heads may score the anchor's
    rollout (``reward.candidates: anchor``) and miss a candidate that leaves the road: with
    ``path_features: none`` their DAC ranks the candidates of curved scenes at chance. Output:
    an MLP of the concatenation plus a per-anchor bias (candidate k is anchor k + its offset),
    both zero at the start.

    in_keys: ("latent", "plan_feature") [B, K, d], ("plan", "imitation_logit") [B, K],
    ("plan", "metric_logit", m) [B, K] for m in ``metrics``, ("plan", "bev_logits")
    [B, 8, H_bev, W_bev], ("plan", "trajectory") [B, K, 8, 3], and with ``path_tracking``
    ("obs", "ego_status") [B, 8].
    out_keys: ("plan", "selection_logit") [B, K].
    """

    def __init__(self, d_model: int, metrics: Sequence[str], hidden: int, num_anchors: int, *, bev_x_range_m: Sequence[float],
                 bev_y_range_m: Sequence[float], scale_m: float, path_tracking: bool = False,
                 path_far_read_m: float | None = None) -> None:
        self.metrics = tuple(metrics)
        keys = [LATENT_PLAN_FEATURE, IMITATION_KEY, *(metric_key(m) for m in self.metrics), BEV_LOGITS_KEY, TRAJECTORY_KEY]
        super().__init__(keys + ([EGO_STATUS_KEY] if path_tracking else []), [SELECTION_LOGIT_KEY])
        self.path = SemanticPathNet(d_model, hidden, NUM_BEV_CLASSES, bev_x_range_m, bev_y_range_m, scale_m, track=path_tracking,
                                    far_read_x_m=path_far_read_m)
        self.net = mlp(2 * d_model + 1 + len(self.metrics) + self.path.num_evidence, hidden, 1)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.anchor_bias = nn.Parameter(torch.zeros(int(num_anchors)))  # [K]
        self.register_load_state_dict_pre_hook(_fill_untrained_head)

    def logit(self, feature: torch.Tensor, imitation_logit: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        ego_status = rest[-1] if self.path.track else None
        *metric_logits, bev_logits, trajectory = rest[:-1] if self.path.track else rest
        k = feature.shape[1]
        if self.anchor_bias.shape[0] != k:
            raise ValueError(f"SelectionHead: {k} candidates per scene, but the per-anchor bias has {self.anchor_bias.shape[0]}")
        probs = [torch.sigmoid(v.detach()) for v in metric_logits]  # each [B, K]
        path, evidence = self.path(bev_logits.detach(), trajectory.detach(), ego_status)  # [B, K, d], [B, K, E]
        inputs = torch.cat([feature.detach(), path, imitation_logit.detach().log_softmax(-1)[..., None],
                            torch.stack(probs, -1), evidence], dim=-1)  # [B, K, 2 d + 1 + M + 3]
        return self.net(inputs).squeeze(-1) + self.anchor_bias  # [B, K]

    @property
    def untrained(self) -> bool:
        """Whether the head's output is zero for any input (its last layer and per-anchor bias are zero)."""
        return not (self.net[-1].weight.any() or self.net[-1].bias.any() or self.anchor_bias.any())

    @property
    def learning(self) -> bool:
        """Whether a backward pass would reach the head (gradients on, a parameter requires them)."""
        return torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.untrained and not self.learning:
            # the logit is zero whatever the inputs: skip the path tracking and the MLP (pretraining, where no
            # term trains the head, and every evaluation of a planner that was not fine-tuned); the same output
            score_like = tensordict.get(self.in_keys[1])  # the imitation logit [B, K]
            tensordict.set(self.out_keys[0], torch.zeros_like(score_like))
            return tensordict
        tensordict.set(self.out_keys[0], self.logit(*(tensordict.get(k) for k in self.in_keys)))
        return tensordict


def _is_untrained(entries: dict[str, torch.Tensor]) -> bool:
    """A stored head whose output is zero for any input: last layer and per-anchor bias all zero."""
    last = sorted({name.split(".")[1] for name in entries if name.startswith("net.")}, key=int)
    keys = [f"net.{last[-1]}.weight", f"net.{last[-1]}.bias", "anchor_bias"] if last else []
    return bool(keys) and all(k in entries for k in keys) and all(not entries[k].any() for k in keys)


def _fill_untrained_head(head: SelectionHead, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                         error_msgs) -> None:
    """Load pre-hook: a state dict without the head, or with an untrained (zero-output) head of
    another layout, gets this head's own zero-output values, with a warning (the planner's output
    is the same either way); a trained or partial head is left to the strict load to report."""
    own = head.state_dict()
    stored = {name[len(prefix):]: value for name, value in state_dict.items() if name.startswith(prefix)}
    fits = set(stored) == set(own) and all(stored[n].shape == own[n].shape for n in own)
    if fits or (stored and not _is_untrained(stored)):
        return
    why = "no selection head (a checkpoint written before it existed)" if not stored else "an untrained selection head of another layout"
    warnings.warn(f"the state dict has {why} at '{prefix}*'; it starts at zero output, so the planner selects what the "
                  "checkpoint selected", stacklevel=2)
    for name in stored:
        del state_dict[prefix + name]
    for name, value in own.items():
        state_dict[prefix + name] = value.clone()
