"""L_off: winner-take-all regression of the per-anchor offsets."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from idol_rl.data.keys import PLAN_STEPS
from idol_rl.objectives.common import (
    POSE_DIM,
    IDOLLossModule,
    InputReader,
    Reduction,
    check_options,
    flat_distance,
    masked_mean,
)

WINNERS: tuple[str, ...] = ("nearest_anchor", "best_score")


class OffsetWTALoss(IDOLLossModule):
    """Winner-take-all offset regression, L_off (MODEL_AND_LOSSES.md, "Objective").

    Only one candidate per scene, the *winner*, is supervised: the L1 distance between its
    predicted offset and ``expert - anchor``, averaged over its 24 values (8 poses x
    (x m, y m, heading rad), current rear-axle frame). The other offsets get no gradient.

    Keyword Args:
        winner (str): how the winner is chosen.
            ``"nearest_anchor"`` (default, pretraining; WoTE): the anchor nearest the expert
            trajectory by Euclidean distance of the flattened 24-D vectors.
            ``"best_score"`` (reward fine-tuning): the candidate with the highest simulator
            score ``("candidates", "score")`` among those with valid labels; scenes with
            no valid label do not contribute.
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over scenes; see
            :mod:`idol_rl.objectives.common`.

    Output entries: ``loss_off``; diagnostics ``off_winner`` (``[B]`` int64 winner index)
    and ``off_winner_distance`` (mean 24-D distance, winner anchor to expert).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import OffsetWTALoss
        >>> B, K = 2, 4
        >>> anchor = torch.zeros(K, 8, 3)
        >>> anchor[:, :, 0] = torch.arange(K, dtype=torch.float32)[:, None]  # anchor k at x = k m
        >>> expert = torch.zeros(B, 8, 3)
        >>> expert[:, :, 0] = 2.2  # nearest anchor: k = 2, 0.2 m behind the expert
        >>> data = TensorDict({
        ...     "plan": {"anchor": anchor, "offset": torch.zeros(B, K, 8, 3, requires_grad=True)},
        ...     "expert": {"trajectory": expert},
        ... }, batch_size=[])
        >>> loss = OffsetWTALoss()
        >>> out = loss(data)
        >>> out["off_winner"]
        tensor([2, 2])
        >>> round(out["loss_off"].item(), 4)  # |0.2| on x, 0 on y and heading: 0.2 / 3
        0.0667
        >>> out["loss_off"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries and their defaults.

        Attributes:
            offset: predicted offset per anchor, ``[B, K, 8, 3]``.
            anchor: the anchor vocabulary, ``[K, 8, 3]``, ``[1, K, 8, 3]`` or ``[B, K, 8, 3]`` (detached).
            expert_trajectory: expert poses, ``[B, 8, 3]`` (detached).
            candidate_score: simulator score per candidate, ``[B, K]`` (``winner="best_score"`` only).
            label_valid: the candidate's labels exist, ``[B, K]`` bool (``winner="best_score"`` only).
        """

        offset: NestedKey = ("plan", "offset")
        anchor: NestedKey = ("plan", "anchor")
        expert_trajectory: NestedKey = ("expert", "trajectory")
        candidate_score: NestedKey = ("candidates", "score")
        label_valid: NestedKey = ("candidates", "label_valid")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self, *, winner: Literal["nearest_anchor", "best_score"] = "nearest_anchor", reduction: Reduction | None = None
    ) -> None:
        super().__init__(reduction=reduction)
        check_options("winner", winner, WINNERS)
        self.winner = winner
        self.out_keys = ["loss_off", "off_winner", "off_winner_distance"]

    def _read_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys = [k.offset, k.anchor, k.expert_trajectory]
        if self.winner == "best_score":
            keys += [k.candidate_score, k.label_valid]
        return keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        read = InputReader(tensordict)
        offset = read.get(k.offset, ("B", "K", PLAN_STEPS, POSE_DIM))  # [B, K, 8, 3]
        anchor = read.anchors(k.anchor)  # [B, K, 8, 3]
        expert = read.get(k.expert_trajectory, ("B", PLAN_STEPS, POSE_DIM)).detach()  # [B, 8, 3]
        distance = flat_distance(anchor, expert[:, None])  # [B, K]
        contributing = None
        if self.winner == "nearest_anchor":
            winner = distance.argmin(-1)  # [B]
        else:
            score = read.get(k.candidate_score, ("B", "K")).detach()  # [B, K]
            valid = read.get(k.label_valid, ("B", "K"), kind="bool")  # [B, K]
            winner = torch.where(valid, score, torch.full_like(score, -torch.inf)).argmax(-1)  # [B]
            contributing = valid.any(-1)
        pick = winner[:, None, None, None].expand(-1, 1, PLAN_STEPS, POSE_DIM)
        winner_offset = offset.gather(1, pick).squeeze(1)  # [B, 8, 3]
        target = expert - anchor.gather(1, pick).squeeze(1)  # [B, 8, 3]
        per_scene = (winner_offset - target).abs().mean(dim=(-2, -1))  # [B]
        return TensorDict(
            {
                "loss_off": self.reduce_scenes(per_scene, contributing),
                "off_winner": winner,
                "off_winner_distance": masked_mean(distance.gather(1, winner[:, None]).squeeze(1), contributing),
            },
            batch_size=[],
        )
