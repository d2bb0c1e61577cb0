"""The IDOL planner: the eight steps of MODEL_AND_LOSSES.md composed into one TensorDict module.

Reads (the leakage boundary: ``obs`` only, plus an optional selector of which candidate's
imagined future to decode):

=================================  ===================  ===============================================
key                                shape, dtype         meaning
=================================  ===================  ===============================================
("obs", "camera")                  [B, 3, H, W] uint8   front camera, RGB; H, W = backbone.camera_size
("obs", "lidar")                   [B, 1, H, W] float   LiDAR BEV histogram (rows x, columns y, both
                                                        ascending from -lidar_range_m), counts / 5
("obs", "ego_status")              [B, 8] float         command one-hot, velocity, acceleration (body)
("plan", "future_index")           [B] int64, optional  the candidate whose imagined states are decoded
                                                        into ("plan", "bev_future_logits"); absent =
                                                        the top-scoring candidate. A trainer passes the
                                                        anchor nearest the expert (the future BEV target
                                                        shows the ego at that trajectory's poses).
=================================  ===================  ===============================================

Writes (K candidates, U imagined steps, G x G token grid; poses in metres / radians in the
current rear-axle frame):

* ("plan", "anchor") [B, K, 8, 3], ("plan", "offset") [B, K, 8, 3], ("plan", "trajectory")
  [B, K, 8, 3] = anchor + offset.
* ("plan", "imitation_logit") [B, K], ("plan", "offset_imitation_logit") [B, K],
  ("plan", "metric_logit", m) [B, K] for each m of the configured metric set (v1: nc, dac,
  ep, ttc, comfort; v2: nc, dac, ddc, tlc, ep, ttc, lk, hc, ec).
* ("plan", "score") [B, K] the fused score, ("plan", "selected") [B, 8, 3] the trajectory of
  highest score.
* ("plan", "selection_logit") [B, K] (when ``reward.score.selection`` > 0): the selection
  head's logit, added to the fused score with that weight; zero until reward fine-tuning
  trains it (:mod:`idol_rl.modules.selection`).
* ("plan", "bev_logits") [B, 8, H_bev, W_bev] from the current latent BEV;
  ("plan", "bev_future_logits") [B, U, 8, H_bev, W_bev] from the imagined states
  u = 1..U (at t = u * 4 s / U, see :attr:`IDOLPlanner.future_times_s`) of the candidate
  given by ("plan", "future_index"); ("plan", "decoded_future_index") [B] int64 is the index
  actually used (the input is never overwritten, so a second call sees the same input).

Pictures (detached, not for losses; G x G maps have rows along x and columns along y, both
ascending, as the LiDAR grid):

* ("plan", "latent_bev_change") [B, K, U, G, G]: per-cell L2 norm over channels of
  B^(u) - B^(u-1), u = 1..U, of the rollout the reward heads score.
* ("plan", "idm_spatial_map") [B, K, G, G]: per-cell L2 norm of the IDM's spatial dynamics
  map S of the last refinement iteration (only with the IDM on).
* ("plan", "refinement_attention") [B, K, G, G]: the last iteration's cross-attention
  weights of each candidate's query over the cells of S, averaged over heads (only with the
  spatial branch on).
* Only after :meth:`IDOLPlanner.record_iterations` (off by default; nothing else changes):
  ("plan", "idm_spatial_map_iterations") [B, K, L, G, G], the same norm of S after each of
  the L refinement iterations (with the IDM on), and ("plan", "latent_bev_change_iterations")
  [B, K, L, U, G, G], the latent change of the world model's rollout of each iteration.

Which candidates the reward heads see is one explicit argument, ``reward_candidates``:
``"anchor"`` scores the raw anchors through the last closed-loop rollout (their simulator
labels are the metric cache's); ``"candidate"`` re-encodes anchor + offset (detached, so the
reward losses do not move the offsets), rolls the world model out along it and scores
that. Evaluation uses the same choice unless ``eval_reward_candidates`` says otherwise.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from idol_rl.data.anchors import anchor_tensor
from idol_rl.data.keys import EGO_STATUS_DIM, PLAN_STEPS
from idol_rl.modules.backbone import CAMERA_KEY, LIDAR_KEY, TransFuserBackbone
from idol_rl.modules.bev_decoder import BEV_LOGITS_KEY, BEVSemanticDecoder
from idol_rl.modules.common import (
    LATENT_ATTENTION,
    LATENT_BEV,
    LATENT_EGO,
    LATENT_IDM_SPATIAL,
    LATENT_QUERY0,
    LATENT_QUERY_IN,
    LATENT_QUERY_REFINED,
    LATENT_ROLLOUT_BEV,
    LATENT_ROLLOUT_QUERY,
    LATENT_SCORED_TRAJECTORY,
)
from idol_rl.modules.config import METRIC_SETS, REWARD_CANDIDATES, ModelConfig, load_model_config
from idol_rl.modules.encoders import ANCHOR_KEY, EGO_STATUS_KEY, AnchorEncoder, EgoQueryBuilder, EgoStatusEncoder
from idol_rl.modules.idm import InverseDynamicsModel
from idol_rl.modules.planning import OFFSET_IMITATION_KEY, OFFSET_KEY, TRAJECTORY_KEY, PlanningDecoder
from idol_rl.modules.refinement import ClosedLoopRefinement, ReAnchor
from idol_rl.modules.reward import IMITATION_KEY, SCORE_KEY, SELECTED_KEY, RewardModel, ScoreFusion, metric_key
from idol_rl.modules.selection import SELECTION_LOGIT_KEY, SelectionHead
from idol_rl.modules.world_model import LatentWorldModel, future_times_s

FUTURE_INDEX_KEY = ("plan", "future_index")
DECODED_FUTURE_INDEX_KEY = ("plan", "decoded_future_index")
BEV_FUTURE_LOGITS_KEY = ("plan", "bev_future_logits")
LATENT_BEV_CHANGE_KEY = ("plan", "latent_bev_change")
IDM_SPATIAL_MAP_KEY = ("plan", "idm_spatial_map")
REFINEMENT_ATTENTION_KEY = ("plan", "refinement_attention")
IDM_SPATIAL_MAP_ITERATIONS_KEY = ("plan", "idm_spatial_map_iterations")
LATENT_BEV_CHANGE_ITERATIONS_KEY = ("plan", "latent_bev_change_iterations")


class PlannerInputError(ValueError):
    """The planner's input TensorDict is malformed; the message names the key and shapes."""


def _fmt(shape) -> str:
    return "[" + ", ".join(str(s) for s in shape) + "]"


class IDOLPlanner(TensorDictModuleBase):
    """The IDOL planner (module docstring: every key read and written).

    Args:
        config: the model configuration (:func:`~idol_rl.modules.config.load_model_config`).
        anchors: the frozen anchor vocabulary [K, 8, 3] (K = ``config.num_anchors``); a
            buffer of the module, so checkpoints carry it.
        reward_candidates: ``"anchor"`` or ``"candidate"``: the trajectories the reward
            heads see (module docstring).
        eval_reward_candidates: what they see in eval mode; ``None`` = ``reward_candidates``.
    """

    def __init__(self, config: ModelConfig, anchors: torch.Tensor, *, reward_candidates: str,
                 eval_reward_candidates: str | None = None) -> None:
        super().__init__()
        for name, value in (("reward_candidates", reward_candidates), ("eval_reward_candidates", eval_reward_candidates)):
            if value is not None and value not in REWARD_CANDIDATES:
                raise ValueError(f"{name} must be one of {REWARD_CANDIDATES}, got '{value}'")
        anchors = anchor_tensor(anchors)
        if anchors.shape[0] != config.num_anchors:
            raise ValueError(f"anchors: config num_anchors={config.num_anchors} but the vocabulary has K={anchors.shape[0]} "
                             f"(shape {_fmt(anchors.shape)})")
        self.config = config
        self.reward_candidates = reward_candidates
        self.eval_reward_candidates = eval_reward_candidates or reward_candidates
        self.register_buffer("anchors", anchors)  # [K, 8, 3], persistent: checkpoints carry the vocabulary
        c, d, p = config, config.d_model, config.dropout
        b, g = c.backbone, c.geometry
        self.grid = b.lidar_size[0] // b.output_stride
        n_tokens = self.grid * self.grid
        self.camera_size = tuple(b.camera_size)
        self.lidar_size = tuple(b.lidar_size)
        self.metrics = METRIC_SETS[c.reward.metric_set]
        self.future_times_s = future_times_s(c.world_model.steps)

        self.backbone = TransFuserBackbone(
            architecture=b.architecture, channels=b.channels, output_stride=b.output_stride,
            camera_anchors=b.camera_anchors, lidar_anchors=b.lidar_anchors, fusion_layers=b.fusion_layers,
            fusion_heads=b.fusion_heads, fusion_mlp_ratio=b.fusion_mlp_ratio, d_model=d, dropout=p,
            camera_weights=b.camera_weights, lidar_weights=b.lidar_weights)
        self.ego_encoder = EgoStatusEncoder(d, c.ego_encoder.hidden)
        a = c.anchor_encoder
        self.anchor_encoder = AnchorEncoder(d, a.hidden, a.attention_layers, a.heads, a.ffn, a.position_scale_m, p)
        self.ego_query = EgoQueryBuilder(d, c.ego_query.hidden)
        w = c.world_model
        self.world_model = LatentWorldModel(d, w.steps, w.layers, w.heads, w.ffn, self.grid, g.lidar_range_m, p,
                                            lidar_center_x_m=g.lidar_center_x_m)
        i, r = c.idm, c.refinement
        self.idm = InverseDynamicsModel(d, i.frames, i.transition, i.hidden, i.residual_blocks, r.global_branch) if i.enabled else None
        self.refinement = nn.ModuleList(
            ClosedLoopRefinement(d, r.heads, r.spatial_branch, r.global_branch, r.global_fusion, n_tokens, p)
            for _ in range(r.iterations))
        self.reanchor = nn.ModuleList(ReAnchor(d) for _ in range(max(r.iterations - 1, 0)))
        pl = c.planning
        self.planning = PlanningDecoder(d, pl.layers, pl.heads, pl.ffn, pl.hidden, n_tokens, p)
        rw = c.reward
        self.reward = RewardModel(d, self.metrics, rw.conv_channels, rw.conv_layers, rw.hidden, self.grid,
                                  num_anchors=self.anchors.shape[0], path_features=rw.path_features, range_m=g.lidar_range_m,
                                  bev_x_range_m=g.bev_x_range_m, bev_y_range_m=g.bev_y_range_m, path_tracking=rw.path_tracking,
                                  center_x_m=g.lidar_center_x_m, path_far_read_m=rw.path_far_read_m)
        self.score_fusion = ScoreFusion(rw.score.imitation, rw.score.log, rw.score.sum_weight, rw.score.sum)
        self.bev_decoder = BEVSemanticDecoder(d, c.bev_decoder.channels, self.grid, g.lidar_range_m, g.bev_x_range_m,
                                              g.bev_y_range_m, g.bev_size, lidar_center_x_m=g.lidar_center_x_m)
        # built last: the other steps' initial weights do not depend on whether it exists
        self.selection = (SelectionHead(d, self.metrics, rw.hidden, self.anchors.shape[0], bev_x_range_m=g.bev_x_range_m,
                                        bev_y_range_m=g.bev_y_range_m, scale_m=g.lidar_range_m, path_tracking=rw.path_tracking,
                                        path_far_read_m=rw.path_far_read_m)
                          if rw.score.selection > 0 else None)

        self.in_keys = [CAMERA_KEY, LIDAR_KEY, EGO_STATUS_KEY]
        self.out_keys = [ANCHOR_KEY, OFFSET_KEY, TRAJECTORY_KEY, IMITATION_KEY, OFFSET_IMITATION_KEY,
                         *(metric_key(m) for m in self.metrics), SCORE_KEY, SELECTED_KEY, BEV_LOGITS_KEY,
                         BEV_FUTURE_LOGITS_KEY, DECODED_FUTURE_INDEX_KEY, LATENT_BEV_CHANGE_KEY]
        if self.selection is not None:
            self.out_keys.append(SELECTION_LOGIT_KEY)
        if self.idm is not None:
            self.out_keys.append(IDM_SPATIAL_MAP_KEY)
            if r.spatial_branch:
                self.out_keys.append(REFINEMENT_ATTENTION_KEY)
        self._iteration_keys: list = []  # see record_iterations

    def record_iterations(self, on: bool = True) -> IDOLPlanner:
        """Also write the per-iteration picture keys (module docstring) from the next call on,
        or stop writing them; the other outputs are the same either way. Returns the planner."""
        for key in self._iteration_keys:
            self.out_keys.remove(key)
        self._iteration_keys = []
        if on and self.refinement:
            self._iteration_keys = [LATENT_BEV_CHANGE_ITERATIONS_KEY] + ([IDM_SPATIAL_MAP_ITERATIONS_KEY] if self.idm is not None else [])
            self.out_keys.extend(self._iteration_keys)
        return self

    # ------------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, source: str | Path | Mapping[str, Any] | ModelConfig, anchors: torch.Tensor | str | Path, *,
                    overrides: list[str] | None = None) -> IDOLPlanner:
        """Build from ``configs/model/<name>.yaml``, a YAML path, a mapping or a ModelConfig.

        ``anchors`` is a [K, 8, 3] tensor or a ``torch.save`` file of one; ``overrides`` are
        dotted ``key=value`` strings. The reward candidates come from ``reward.candidates``
        and ``reward.eval_candidates``.
        """
        cfg = load_model_config(source, overrides)
        return cls(cfg, anchors, reward_candidates=cfg.reward.candidates, eval_reward_candidates=cfg.reward.eval_candidates)

    def config_dict(self) -> dict[str, Any]:
        """The configuration as plain data (for checkpoints and logs)."""
        return asdict(self.config)

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters per step and in total."""
        parts = {"backbone": self.backbone, "ego_encoder": self.ego_encoder, "anchor_encoder": self.anchor_encoder,
                 "ego_query": self.ego_query, "world_model": self.world_model, "idm": self.idm,
                 "refinement": nn.ModuleList([*self.refinement, *self.reanchor]), "planning": self.planning,
                 "reward": self.reward, "bev_decoder": self.bev_decoder, "selection": self.selection}
        counts = {k: sum(p.numel() for p in m.parameters()) if m is not None else 0 for k, m in parts.items()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
        return counts

    # ------------------------------------------------------------------------------------
    def check_inputs(self, td: TensorDictBase) -> int:
        """Validate the ``obs`` keys (and ``plan.future_index`` if given); return B."""
        if td.batch_dims != 1:
            raise PlannerInputError(f"IDOLPlanner expects a TensorDict with batch_size [B], got {list(td.batch_size)}")
        bsz = td.batch_size[0]
        specs = ((CAMERA_KEY, (bsz, 3, *self.camera_size), (torch.uint8,)),
                 (LIDAR_KEY, (bsz, 1, *self.lidar_size), (torch.float32,)),
                 (EGO_STATUS_KEY, (bsz, EGO_STATUS_DIM), (torch.float32,)))
        keys = set(td.keys(include_nested=True, leaves_only=True))
        for key, shape, dtypes in specs:
            name = ".".join(key)
            if key not in keys:
                raise PlannerInputError(f"IDOLPlanner: missing input key '{name}' (expected shape {_fmt(shape)}, dtype {dtypes[0]})")
            value = td.get(key)
            if tuple(value.shape) != shape:
                raise PlannerInputError(f"IDOLPlanner: key '{name}': expected shape {_fmt(shape)}, got {_fmt(value.shape)}")
            if value.dtype not in dtypes:
                raise PlannerInputError(f"IDOLPlanner: key '{name}': expected dtype {dtypes[0]}, got {value.dtype}")
        if FUTURE_INDEX_KEY in keys:
            idx = td.get(FUTURE_INDEX_KEY)
            k = self.anchors.shape[0]
            if tuple(idx.shape) != (bsz,) or idx.dtype != torch.int64:
                raise PlannerInputError(f"IDOLPlanner: key 'plan.future_index': expected shape [{bsz}] int64, got {_fmt(idx.shape)} {idx.dtype}")
            if bool(((idx < 0) | (idx >= k)).any()):
                raise PlannerInputError(f"IDOLPlanner: key 'plan.future_index' holds values outside [0, {k})")
        return bsz

    @property
    def recording_iterations(self) -> bool:
        """Whether the per-iteration picture keys are written (:meth:`record_iterations`)."""
        return bool(self._iteration_keys)

    def _picture_maps(self, rollout: torch.Tensor, spatial: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The picture maps of a rollout [B, K, U + 1, N, d] and an IDM output S [B, K, N, d]
        (or None), detached: (the latent change |B(u) - B(u-1)| [B, K, U, G, G], |S| [B, K, G, G]
        or None)."""
        g = self.grid
        with torch.no_grad():
            change = (rollout[:, :, 1:] - rollout[:, :, :-1]).norm(dim=-1)  # [B, K, U, N]
            change = change.reshape(*change.shape[:3], g, g)
            if spatial is None:
                return change, None
            spatial = spatial.norm(dim=-1)  # [B, K, N]
            return change, spatial.reshape(*spatial.shape[:2], g, g)

    def _record_iteration(self, work: TensorDictBase, iterations: dict[tuple, list[torch.Tensor]]) -> None:
        """Append this refinement iteration's picture maps (detached) to ``iterations``."""
        idm = IDM_SPATIAL_MAP_ITERATIONS_KEY in iterations
        change, spatial = self._picture_maps(work.get(LATENT_ROLLOUT_BEV), work.get(LATENT_IDM_SPATIAL) if idm else None)
        iterations[LATENT_BEV_CHANGE_ITERATIONS_KEY].append(change)
        if idm:
            iterations[IDM_SPATIAL_MAP_ITERATIONS_KEY].append(spatial)

    def select(self, work: TensorDictBase) -> TensorDictBase:
        """The last part of step 7: the selection head's logit on the fused score. Reads the
        selection head's in-keys and the fused score ("plan", "score"); writes ("plan",
        "selection_logit"), the score + ``reward.score.selection`` x logit as ("plan", "score")
        and the arg-max candidate ("plan", "selected"). Called by :meth:`forward`, and by reward
        fine-tuning on stored outputs of the frozen planner (idol_rl/trainers/finetune.py,
        :class:`~idol_rl.trainers.finetune.FrozenUpstream`)."""
        self.selection(work)
        score = work.get(SCORE_KEY) + self.config.reward.score.selection * work.get(SELECTION_LOGIT_KEY)
        work.set(SCORE_KEY, score)
        work.set(SELECTED_KEY, ScoreFusion.select(score, work.get(TRAJECTORY_KEY)))
        return work

    @property
    def active_reward_candidates(self) -> str:
        """What the reward heads see in the current mode (train / eval)."""
        return self.reward_candidates if self.training else self.eval_reward_candidates

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        bsz = self.check_inputs(tensordict)
        work = TensorDict({}, batch_size=[])  # latent working state; shapes [1 or B, ...]
        for key in self.in_keys:
            work.set(key, tensordict.get(key))
        work.set(ANCHOR_KEY, self.anchors.unsqueeze(0))  # [1, K, 8, 3]: encoded once, shared by the batch

        # 1-2: scene, ego and anchor encodings; e^(0) = phi([z, a_k])
        self.backbone(work)
        self.ego_encoder(work)
        self.anchor_encoder(work)
        self.ego_query(work)
        work.set(LATENT_QUERY_IN, work.get(LATENT_QUERY0))
        # 3-5: world model rollout, inverse dynamics and refinement, closed loop
        if not self.refinement:
            self.world_model(work)
            work.set(LATENT_QUERY_REFINED, work.get(LATENT_QUERY0))
        iterations: dict[tuple, list[torch.Tensor]] = {key: [] for key in self._iteration_keys}
        for it, block in enumerate(self.refinement):
            if it >= 1:
                self.reanchor[it - 1](work)  # e_in^(l) = MLN_cl(e^(0), e_bar^(l-1))
            self.world_model(work)  # rollout from e_in^(l)
            self.idm(work)
            if iterations:
                self._record_iteration(work, iterations)
            block(work)
        # 6: planning decoder -> offsets and candidates
        self.planning(work)
        # 8 (current state first): the BEV semantics the reward heads may read along each path
        self.bev_decoder(work)
        # 7: reward heads on the chosen candidates, fused score, selection
        if self.active_reward_candidates == "anchor":
            scored = work.select(LATENT_BEV, LATENT_ROLLOUT_BEV, LATENT_ROLLOUT_QUERY)
            scored.set(LATENT_SCORED_TRAJECTORY, work.get(ANCHOR_KEY))  # [1, K, 8, 3]
        else:
            candidate = work.get(TRAJECTORY_KEY).detach()  # [B, K, 8, 3]
            query = self.ego_query.build(work.get(LATENT_EGO), self.anchor_encoder.encode(candidate))
            rollout_bev, rollout_query = self.world_model.rollout(work.get(LATENT_BEV), query, candidate)
            scored = TensorDict({LATENT_BEV: work.get(LATENT_BEV), LATENT_ROLLOUT_BEV: rollout_bev,
                                 LATENT_ROLLOUT_QUERY: rollout_query, LATENT_SCORED_TRAJECTORY: candidate}, batch_size=[])
        for key in (BEV_LOGITS_KEY, EGO_STATUS_KEY):
            if key in self.reward.in_keys:
                scored.set(key, work.get(key))
        self.reward(scored)
        for key in self.reward.out_keys:
            work.set(key, scored.get(key))
        self.score_fusion(work)
        if self.selection is not None:
            self.select(work)
        # 8: the imagined future BEV semantics of one candidate per scene
        score = work.get(SCORE_KEY)
        if FUTURE_INDEX_KEY in tensordict.keys(include_nested=True):
            future_index = tensordict.get(FUTURE_INDEX_KEY)
        else:
            future_index = score.detach().argmax(dim=-1)  # [B]
        rows = torch.arange(bsz, device=score.device)
        rollout_bev = scored.get(LATENT_ROLLOUT_BEV)  # [B, K, U + 1, N, d]
        future_states = rollout_bev[rows, future_index, 1:]  # [B, U, N, d]
        u, n, d = future_states.shape[1:]
        bev_future = self.bev_decoder.decode(future_states.reshape(bsz * u, n, d))
        work.set(BEV_FUTURE_LOGITS_KEY, bev_future.reshape(bsz, u, *bev_future.shape[1:]))  # [B, U, 8, H, W]
        work.set(DECODED_FUTURE_INDEX_KEY, future_index)

        # pictures (detached)
        g = self.grid
        change, spatial = self._picture_maps(rollout_bev, work.get(LATENT_IDM_SPATIAL) if self.idm is not None else None)
        work.set(LATENT_BEV_CHANGE_KEY, change)
        with torch.no_grad():
            if self.idm is not None:
                work.set(IDM_SPATIAL_MAP_KEY, spatial)
                if REFINEMENT_ATTENTION_KEY in self.out_keys:
                    att = work.get(LATENT_ATTENTION)  # [B, K, N]
                    work.set(REFINEMENT_ATTENTION_KEY, att.reshape(*att.shape[:2], g, g))
            for key, maps in iterations.items():
                stacked = torch.stack(maps, dim=2)  # [B, K, L, ...]
                work.set(key, stacked.expand(bsz, *stacked.shape[1:]))

        k = self.anchors.shape[0]
        for key in self.out_keys:
            value = work.get(key)
            if key == ANCHOR_KEY:
                value = value.expand(bsz, k, PLAN_STEPS, 3).clone()
            tensordict.set(key, value)
        return tensordict
