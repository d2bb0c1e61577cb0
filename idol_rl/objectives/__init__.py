"""The training objective: one torchrl LossModule per loss term and the combined IDOLLoss.

Every loss reads TensorDict entries only (names in idol_rl.data.keys), never mutates its
input, takes a keyword-only ``reduction`` and returns a TensorDict of ``loss_*`` entries
(the total to back-propagate is their sum, :func:`total_loss`) plus detached diagnostics.
"""

from idol_rl.objectives.bev_semantic import BEVSemanticLoss
from idol_rl.objectives.common import REDUCTIONS, IDOLLossModule, flat_distance, soft_cross_entropy, total_loss
from idol_rl.objectives.group_relative_offset import GroupRelativeOffsetLoss
from idol_rl.objectives.group_relative_selection import GroupRelativeSelectionLoss
from idol_rl.objectives.idol import DEFAULT_WEIGHTS, TERMS, IDOLLoss
from idol_rl.objectives.imitation import ImitationRewardLoss, OffsetImitationLoss
from idol_rl.objectives.offset_wta import OffsetWTALoss
from idol_rl.objectives.reference import ReferenceLoss
from idol_rl.objectives.selection_policy import SelectionPolicyLoss
from idol_rl.objectives.sim_reward import METRIC_SETS, SimRewardLoss

__all__ = [
    "DEFAULT_WEIGHTS",
    "METRIC_SETS",
    "REDUCTIONS",
    "TERMS",
    "BEVSemanticLoss",
    "GroupRelativeOffsetLoss",
    "GroupRelativeSelectionLoss",
    "IDOLLoss",
    "IDOLLossModule",
    "ImitationRewardLoss",
    "OffsetImitationLoss",
    "OffsetWTALoss",
    "ReferenceLoss",
    "SelectionPolicyLoss",
    "SimRewardLoss",
    "flat_distance",
    "soft_cross_entropy",
    "total_loss",
]
