"""Typed, strict configuration of the IDOL planner (``configs/model/*.yaml``).

Every field below is read by :class:`idol_rl.modules.IDOLPlanner`; a YAML key that is not
a field is an error (OmegaConf structured configs reject it), and so is a field the YAML
leaves out (all fields are ``MISSING`` by default: a model file states every size).

The files are plain YAML (no ``defaults`` list) so that they read the same through
:func:`load_model_config` and as a Hydra config group (``idol-rl <cmd> model=idol_small``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from idol_rl.data.keys import METRICS_V1, METRICS_V2

METRIC_SETS: dict[str, tuple[str, ...]] = {"v1": METRICS_V1, "v2": METRICS_V2}
TRANSITIONS = ("idm", "latent_difference", "future_state_only")
GLOBAL_FUSIONS = ("additive", "concat_mlp", "mln")
REWARD_CANDIDATES = ("anchor", "candidate")
PATH_FEATURES = ("none", "latent", "semantic")  # idol_rl/modules/reward.py


class ModelConfigError(ValueError):
    """A model configuration is inconsistent; the message names the key."""


@dataclass
class GeometryConfig:
    """Where the LiDAR grid and the BEV semantic map lie (current rear-axle frame, metres).

    The LiDAR image follows NAVSIM's TransFuser feature builder: rows are x (forward)
    ascending from ``lidar_center_x_m - lidar_range_m``, columns are y (left) ascending from
    ``-lidar_range_m`` (numpy ``histogramdd`` with bins (x, y)); NAVSIM's square is centred on
    the rear axle (``lidar_center_x_m`` 0). The BEV semantic target
    has rows along x from ``bev_x_range_m[0]`` and columns along y from ``bev_y_range_m[0]``.
    """

    lidar_range_m: float = MISSING  #: half side of the square LiDAR grid (paper 32 m)
    #: x of the LiDAR square's centre (paper 0: x in [-32, 32]); > 0 trades range behind for range ahead
    lidar_center_x_m: float = 0.0
    bev_x_range_m: list[float] = MISSING  #: [x_min, x_max] of the BEV semantic map (paper [0, 32])
    bev_y_range_m: list[float] = MISSING  #: [y_min, y_max] of the BEV semantic map (paper [-32, 32])
    bev_size: list[int] = MISSING  #: [H_bev, W_bev] pixels of the decoded map (paper [128, 256])


@dataclass
class BackboneConfig:
    """TransFuser: two timm ResNets (camera, LiDAR) fused by transformers after each stage."""

    architecture: str = MISSING  #: timm ResNet name for both branches (paper resnet34)
    channels: list[int] = MISSING  #: output channels of the 4 stages (resnet34: 64, 128, 256, 512)
    output_stride: int = MISSING  #: 32, 16 or 8 (timm dilates the last stages below 32)
    camera_size: list[int] = MISSING  #: [H, W] of ("obs", "camera") (paper 256 x 1024)
    lidar_size: list[int] = MISSING  #: [H, W] of ("obs", "lidar") (paper 256 x 256)
    camera_anchors: list[int] = MISSING  #: token grid of the camera at each fusion (paper 8 x 32)
    lidar_anchors: list[int] = MISSING  #: token grid of the LiDAR at each fusion (paper 8 x 8)
    fusion_layers: int = MISSING  #: transformer layers per fusion scale (TransFuser 2)
    fusion_heads: int = MISSING  #: attention heads of the fusion transformers (TransFuser 4)
    fusion_mlp_ratio: int = MISSING  #: FFN width / channels in the fusion transformers (TransFuser 4)
    camera_weights: str | None = MISSING  #: local file of timm ResNet weights for the camera branch, or null
    lidar_weights: str | None = MISSING  #: local file of timm ResNet weights for the LiDAR branch, or null


@dataclass
class EgoEncoderConfig:
    hidden: int = MISSING  #: hidden width of the ego-status MLP


@dataclass
class AnchorEncoderConfig:
    hidden: int = MISSING  #: hidden width of the per-anchor MLP
    attention_layers: int = MISSING  #: self-attention layers across anchors (WoTE 1)
    heads: int = MISSING
    ffn: int = MISSING
    position_scale_m: float = MISSING  #: anchor x, y are divided by this before the MLP


@dataclass
class EgoQueryConfig:
    hidden: int = MISSING  #: hidden width of phi([z, a_k])


@dataclass
class WorldModelConfig:
    steps: int = MISSING  #: U imagined steps; state u is at t = u * 4 s / U (U divides 8)
    layers: int = MISSING  #: transformer layers per step (WoTE 2)
    heads: int = MISSING  #: (WoTE 8)
    ffn: int = MISSING


@dataclass
class InverseDynamicsConfig:
    enabled: bool = MISSING  #: false = the no-IDM baseline (then refinement.iterations must be 0)
    frames: int = MISSING  #: imagined states per transition window: 2 (pairs, paper) or 4
    transition: str = MISSING  #: idm | latent_difference | future_state_only
    hidden: int = MISSING  #: hidden width of the fusion MLP and the residual blocks
    residual_blocks: int = MISSING


@dataclass
class RefinementConfig:
    iterations: int = MISSING  #: L closed-loop iterations (paper 2; 1 = IDM without closed loop; 0 = off)
    heads: int = MISSING  #: heads of the cross-attention to the spatial dynamics map S
    spatial_branch: bool = MISSING  #: cross-attention to S on / off
    global_branch: bool = MISSING  #: fusion of the global dynamics g on / off
    global_fusion: str = MISSING  #: additive | concat_mlp | mln


@dataclass
class PlanningConfig:
    layers: int = MISSING  #: transformer decoder layers (WoTE 3)
    heads: int = MISSING  #: (WoTE 8)
    ffn: int = MISSING  #: (WoTE 1024)
    hidden: int = MISSING  #: hidden width of the offset and offset-imitation heads


@dataclass
class ScoreConfig:
    """score = imitation * log p_im + sum_m log[m] * log s_m + sum_weight * log(sum_m sum[m] * s_m)
    (+ selection * selection logit)."""

    imitation: float = MISSING  #: weight of log softmax of the imitation logit
    log: dict[str, float] = MISSING  #: metric -> weight of log sigmoid ({} for none)
    sum_weight: float = MISSING  #: weight of the log of the weighted sum
    sum: dict[str, float] = MISSING  #: metric -> coefficient inside the sum ({} for none)
    #: weight of the selection head's logit added to the score (idol_rl/modules/selection.py; zero output until reward
    #: fine-tuning trains it); 0 builds no head. The default lets checkpoints written before the key existed load.
    selection: float = 1.0


@dataclass
class RewardConfig:
    candidates: str = MISSING  #: what the reward heads see in training: anchor | candidate (anchor + offset)
    eval_candidates: str | None = MISSING  #: what they see in eval mode; null = the same as ``candidates``
    metric_set: str = MISSING  #: v1 (nc, dac, ep, ttc, comfort) or v2 (EPDMS sub-metrics)
    conv_channels: int = MISSING  #: channels of the small BEV conv net
    conv_layers: int = MISSING  #: 3x3 convolutions of the small BEV conv net
    hidden: int = MISSING  #: hidden width of the fusion MLP and the heads
    #: what the heads also read along each scored trajectory (idol_rl/modules/reward.py): none
    #: (WoTE's pooled features only) | latent (the latent BEV tokens at each pose) | semantic
    #: (the planner's own BEV class prediction under the ego box at each pose). The default
    #: lets checkpoints written before the key existed load as they were built.
    path_features: str = "none"
    #: the path features read the path the scorer's tracker drives from the ego status
    #: (:func:`idol_rl.modules.reward.tracked_path`; semantic: evidence at its 41 states at 10 Hz,
    #: features at the plan's 8 times; latent: the 8) instead of the 8 planned poses (none: no path read, no effect). The default lets checkpoints written before the key existed load as they were built.
    path_tracking: bool = False
    #: semantic path features: a pose beyond this x (m) reads the BEV map at this x, heading kept
    #: (the road taken to continue as near the map's far edge; :class:`idol_rl.modules.reward.SemanticPathNet`).
    #: null reads nothing beyond the map, as checkpoints written before the key existed were built.
    path_far_read_m: float | None = None
    score: ScoreConfig = field(default_factory=ScoreConfig)


@dataclass
class BEVDecoderConfig:
    channels: list[int] = MISSING  #: channels after each x2 upsampling of the token grid


@dataclass
class ModelConfig:
    """The whole planner. Sizes in the comments are the paper's (``idol_paper.yaml``)."""

    num_anchors: int = MISSING  #: K (paper 256)
    d_model: int = MISSING  #: d (paper 256)
    dropout: float = MISSING  #: dropout of every transformer layer
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    ego_encoder: EgoEncoderConfig = field(default_factory=EgoEncoderConfig)
    anchor_encoder: AnchorEncoderConfig = field(default_factory=AnchorEncoderConfig)
    ego_query: EgoQueryConfig = field(default_factory=EgoQueryConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    idm: InverseDynamicsConfig = field(default_factory=InverseDynamicsConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    bev_decoder: BEVDecoderConfig = field(default_factory=BEVDecoderConfig)


def model_config_dir() -> Path:
    """``configs/model`` of this checkout."""
    return Path(__file__).resolve().parents[2] / "configs" / "model"


def load_model_config(source: str | Path | Mapping[str, Any] | ModelConfig, overrides: list[str] | None = None) -> ModelConfig:
    """Read a model configuration strictly.

    Args:
        source: a name in ``configs/model`` (``"idol_small"``), a path to a YAML file, a
            mapping / ``DictConfig`` (e.g. ``cfg.model`` of a composed Hydra config), or a
            :class:`ModelConfig`.
        overrides: dotted ``key=value`` overrides (``["refinement.iterations=3"]``).

    Raises:
        ModelConfigError: unknown or missing keys, wrong types, inconsistent switches.
        FileNotFoundError: a name that is neither a file nor in ``configs/model``.
    """
    schema = OmegaConf.structured(ModelConfig)
    if isinstance(source, ModelConfig):
        data = OmegaConf.structured(source)
    elif isinstance(source, Mapping | DictConfig):
        data = OmegaConf.create(OmegaConf.to_container(source, resolve=True) if isinstance(source, DictConfig) else dict(source))
    else:
        path = Path(source)
        if not path.suffix:
            path = model_config_dir() / f"{source}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in model_config_dir().glob("*.yaml"))
            raise FileNotFoundError(f"model config '{source}' not found (looked at '{path}'; known names: {known})")
        data = OmegaConf.load(path)
    reward = data.get("reward") if isinstance(data, DictConfig) else None
    if isinstance(reward, DictConfig) and "trajectory_features" in reward:
        # configs of fceb916 had reward.trajectory_features (bool); false is path_features none
        if reward.pop("trajectory_features") or "path_features" in reward:
            raise ModelConfigError("reward.trajectory_features (written by fceb916) is now reward.path_features: none | latent | "
                                   "semantic; a checkpoint trained with trajectory_features=true has other weight names: retrain it")
        reward["path_features"] = "none"
    try:
        cfg = OmegaConf.merge(schema, data)
        if overrides:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        missing = sorted(OmegaConf.missing_keys(cfg))
        if missing:
            raise ModelConfigError(f"model config leaves out required keys: {missing}")
        obj = OmegaConf.to_object(cfg)
    except ModelConfigError:
        raise
    except Exception as err:  # OmegaConf's errors name the key; re-raise as one type
        raise ModelConfigError(f"bad model config: {err}") from err
    assert isinstance(obj, ModelConfig)
    check_model_config(obj)
    return obj


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ModelConfigError(msg)


def check_model_config(cfg: ModelConfig) -> None:
    """Cross-field checks; each message names the keys involved."""
    b, g = cfg.backbone, cfg.geometry
    for name in ("camera_size", "lidar_size", "camera_anchors", "lidar_anchors"):
        v = getattr(b, name)
        _require(len(v) == 2 and all(x > 0 for x in v), f"backbone.{name} must be [H, W] of positive ints, got {v}")
    _require(len(b.channels) == 4, f"backbone.channels must list 4 stage widths, got {b.channels}")
    _require(b.output_stride in (8, 16, 32), f"backbone.output_stride must be 8, 16 or 32, got {b.output_stride}")
    for name in ("camera_size", "lidar_size"):
        v = getattr(b, name)
        _require(v[0] % b.output_stride == 0 and v[1] % b.output_stride == 0,
                 f"backbone.{name}={v} must be divisible by backbone.output_stride={b.output_stride}")
    lh, lw = (s // b.output_stride for s in b.lidar_size)
    _require(lh == lw, f"backbone.lidar_size={b.lidar_size} / output_stride must give a square token grid, got {lh} x {lw}")
    _require(all(c % b.fusion_heads == 0 for c in b.channels), f"backbone.channels {b.channels} must be divisible by backbone.fusion_heads={b.fusion_heads}")
    _require(len(g.bev_x_range_m) == 2 and g.bev_x_range_m[0] < g.bev_x_range_m[1], f"geometry.bev_x_range_m must be [min, max], got {g.bev_x_range_m}")
    _require(len(g.bev_y_range_m) == 2 and g.bev_y_range_m[0] < g.bev_y_range_m[1], f"geometry.bev_y_range_m must be [min, max], got {g.bev_y_range_m}")
    _require(len(g.bev_size) == 2 and all(x > 0 for x in g.bev_size), f"geometry.bev_size must be [H, W], got {g.bev_size}")
    _require(g.lidar_range_m > 0, f"geometry.lidar_range_m must be positive, got {g.lidar_range_m}")
    _require(abs(g.lidar_center_x_m) < g.lidar_range_m,
             f"geometry.lidar_center_x_m={g.lidar_center_x_m} must lie within +-lidar_range_m={g.lidar_range_m} (the ego must be on the grid)")
    d = cfg.d_model
    for path, heads in (("anchor_encoder.heads", cfg.anchor_encoder.heads), ("world_model.heads", cfg.world_model.heads),
                        ("refinement.heads", cfg.refinement.heads), ("planning.heads", cfg.planning.heads)):
        _require(heads > 0 and d % heads == 0, f"d_model={d} must be divisible by {path}={heads}")
    U = cfg.world_model.steps
    _require(U >= 1 and 8 % U == 0, f"world_model.steps={U} must divide the 8 plan poses (1, 2, 4 or 8)")
    idm, ref = cfg.idm, cfg.refinement
    _require(idm.frames in (2, 4), f"idm.frames must be 2 or 4, got {idm.frames}")
    _require(idm.frames <= U + 1, f"idm.frames={idm.frames} needs world_model.steps >= {idm.frames - 1}, got {U}")
    _require(idm.transition in TRANSITIONS, f"idm.transition must be one of {TRANSITIONS}, got '{idm.transition}'")
    _require(ref.global_fusion in GLOBAL_FUSIONS, f"refinement.global_fusion must be one of {GLOBAL_FUSIONS}, got '{ref.global_fusion}'")
    _require(ref.iterations >= 0, f"refinement.iterations must be >= 0, got {ref.iterations}")
    if idm.enabled:
        _require(ref.iterations >= 1, "idm.enabled=true needs refinement.iterations >= 1 (the IDM output is only read by the refinement); "
                 "the no-IDM baseline is idm.enabled=false refinement.iterations=0")
        _require(ref.spatial_branch or ref.global_branch,
                 "refinement.spatial_branch and refinement.global_branch are both false: the IDM output would be unused")
    else:
        _require(ref.iterations == 0, f"refinement.iterations={ref.iterations} needs the IDM (idm.enabled=true); "
                 "the no-IDM baseline is idm.enabled=false refinement.iterations=0")
    r = cfg.reward
    _require(r.candidates in REWARD_CANDIDATES, f"reward.candidates must be one of {REWARD_CANDIDATES}, got '{r.candidates}'")
    _require(r.eval_candidates is None or r.eval_candidates in REWARD_CANDIDATES,
             f"reward.eval_candidates must be null or one of {REWARD_CANDIDATES}, got '{r.eval_candidates}'")
    _require(r.path_features in PATH_FEATURES, f"reward.path_features must be one of {PATH_FEATURES}, got '{r.path_features}'")
    if r.path_far_read_m is not None:
        x0, x1 = cfg.geometry.bev_x_range_m
        _require(r.path_features == "semantic", f"reward.path_far_read_m={r.path_far_read_m} reads the semantic map: it needs "
                 f"reward.path_features=semantic, got '{r.path_features}'")
        _require(x0 < r.path_far_read_m <= x1, f"reward.path_far_read_m={r.path_far_read_m} must lie in geometry.bev_x_range_m "
                 f"({x0}, {x1}]")
    _require(r.metric_set in METRIC_SETS, f"reward.metric_set must be one of {tuple(METRIC_SETS)}, got '{r.metric_set}'")
    names = METRIC_SETS[r.metric_set]
    for part in ("log", "sum"):
        unknown = sorted(set(getattr(r.score, part)) - set(names))
        _require(not unknown, f"reward.score.{part} names metrics {unknown} that reward.metric_set={r.metric_set} has no head for {names}")
    _require(bool(r.score.sum) or r.score.sum_weight == 0.0, "reward.score.sum_weight is non-zero but reward.score.sum is empty")
    _require(r.score.selection >= 0, f"reward.score.selection must be >= 0, got {r.score.selection}")
    _require(len(cfg.bev_decoder.channels) >= 1, "bev_decoder.channels must list at least one upsampling stage")
    _require(cfg.num_anchors >= 1, f"num_anchors must be positive, got {cfg.num_anchors}")
