"""TensorDict modules of the IDOL planner: one per step of MODEL_AND_LOSSES.md, and the
:class:`IDOLPlanner` that composes them (see :mod:`idol_rl.modules.planner` for every key
it reads and writes)."""

from idol_rl.modules.backbone import FusionTransformer, TransFuserBackbone, load_resnet_weights
from idol_rl.modules.bev_decoder import BEVSemanticDecoder
from idol_rl.modules.common import ModulatedLayerNorm, bilinear_splat_weights
from idol_rl.modules.config import ModelConfig, ModelConfigError, load_model_config, model_config_dir
from idol_rl.modules.encoders import AnchorEncoder, EgoQueryBuilder, EgoStatusEncoder
from idol_rl.modules.idm import InverseDynamicsModel
from idol_rl.modules.planner import (
    BEV_FUTURE_LOGITS_KEY,
    DECODED_FUTURE_INDEX_KEY,
    FUTURE_INDEX_KEY,
    IDM_SPATIAL_MAP_KEY,
    LATENT_BEV_CHANGE_KEY,
    REFINEMENT_ATTENTION_KEY,
    IDOLPlanner,
    PlannerInputError,
)
from idol_rl.modules.planning import PlanningDecoder
from idol_rl.modules.refinement import ClosedLoopRefinement, GlobalFusion, ReAnchor
from idol_rl.modules.reward import RewardModel, ScoreFusion, metric_key
from idol_rl.modules.world_model import LatentWorldModel, future_pose_indices, future_times_s

__all__ = [
    "AnchorEncoder", "BEVSemanticDecoder", "BEV_FUTURE_LOGITS_KEY", "ClosedLoopRefinement", "DECODED_FUTURE_INDEX_KEY",
    "EgoQueryBuilder", "EgoStatusEncoder", "FUTURE_INDEX_KEY", "FusionTransformer", "GlobalFusion", "IDM_SPATIAL_MAP_KEY",
    "IDOLPlanner", "InverseDynamicsModel", "LATENT_BEV_CHANGE_KEY", "LatentWorldModel", "ModelConfig", "ModelConfigError",
    "ModulatedLayerNorm", "PlannerInputError", "PlanningDecoder", "REFINEMENT_ATTENTION_KEY", "ReAnchor", "RewardModel",
    "ScoreFusion", "TransFuserBackbone", "bilinear_splat_weights", "future_pose_indices", "future_times_s",
    "load_model_config", "load_resnet_weights", "metric_key", "model_config_dir",
]
