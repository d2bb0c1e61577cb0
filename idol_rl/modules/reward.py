"""Step 7: the reward model (imitation and simulator sub-metric heads) and the fused score."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from idol_rl.data.keys import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH, NUM_BEV_CLASSES, BEVClass
from idol_rl.modules.bev_decoder import BEV_LOGITS_KEY
from idol_rl.modules.common import (
    LATENT_BEV,
    LATENT_ROLLOUT_BEV,
    LATENT_ROLLOUT_QUERY,
    LATENT_SCORED_TRAJECTORY,
    StepModule,
    bilinear_sample,
    mlp,
)
from idol_rl.modules.config import PATH_FEATURES
from idol_rl.modules.encoders import EGO_STATUS_KEY
from idol_rl.sim.comfort import comfort_v1
from idol_rl.sim.tracker import NUM_STATE_FIELDS, StateIndex, simulate

IMITATION_KEY = ("plan", "imitation_logit")
SCORE_KEY = ("plan", "score")
SELECTED_KEY = ("plan", "selected")


def metric_key(name: str) -> tuple[str, str, str]:
    """("plan", "metric_logit", <metric>): the logit of the sigmoid head of one sub-metric."""
    return ("plan", "metric_logit", name)


class BEVFeatureNet(nn.Module):
    """Small conv net on a G x G x d latent BEV (1x1 reduction, ``layers`` 3x3 convs),
    mean-pooled to one d-vector."""

    def __init__(self, d_model: int, channels: int, layers: int, grid: int) -> None:
        super().__init__()
        self.grid = grid
        convs: list[nn.Module] = [nn.Conv2d(d_model, channels, 1), nn.GELU()]
        for _ in range(layers):
            convs += [nn.Conv2d(channels, channels, 3, padding=1), nn.GELU()]
        self.net = nn.Sequential(*convs)
        self.out = nn.Linear(channels, d_model)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """[M, N, d] -> [M, d]."""
        m, n, d = tokens.shape
        x = tokens.transpose(1, 2).reshape(m, d, self.grid, self.grid)
        return self.out(self.net(x).mean(dim=(-2, -1)))


class TrajectoryFeatureNet(nn.Module):
    """Features of the latent BEV along a candidate's path (trajectory-conditioned features).

    A mean-pooled BEV says what the scene is, not whether candidate k's poses lie on the
    road: the heads then have to learn the interaction of a scene summary with an anchor
    code. Here each pose of the candidate reads the token grid where it is (bilinear, zero
    outside the grid: a pose beyond the LiDAR range reads nothing and is flagged), a shared
    MLP sees the sampled feature with the pose itself (x, y in units of the range, heading,
    the in-view flag), and the 8 per-pose features are max- and mean-pooled over time
    (a sub-metric such as DAC fails when any pose fails).
    """

    def __init__(self, d_model: int, hidden: int, grid: int, range_m: float, center_x_m: float = 0.0) -> None:
        super().__init__()
        self.grid = grid
        self.range_m = float(range_m)
        self.center_x_m = float(center_x_m)
        self.pose_mlp = mlp(d_model + 4, hidden, d_model)
        self.out = nn.Linear(2 * d_model, d_model)

    def forward(self, tokens: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """tokens [B, N, d] (row-major G x G, rows x, columns y), trajectory [B or 1, K, T, 3]
        (metres / radians, current rear-axle frame) -> [B, K, d]."""
        b = tokens.shape[0]
        traj = trajectory.expand(b, *trajectory.shape[1:])  # [B, K, T, 3]
        sampled, inside = bilinear_sample(tokens, traj[..., :2], self.grid, self.range_m, self.center_x_m)  # [B, K, T, d], [B, K, T]
        pose = torch.cat([traj[..., :2] / self.range_m, traj[..., 2:3], inside.unsqueeze(-1).to(tokens.dtype)], dim=-1)
        h = self.pose_mlp(torch.cat([sampled, pose], dim=-1))  # [B, K, T, d]
        return self.out(torch.cat([h.amax(dim=2), h.mean(dim=2)], dim=-1))  # [B, K, d]


BEV_BACKGROUND, BEV_WALKWAY = int(BEVClass.BACKGROUND), int(BEVClass.WALKWAY)
BEV_STATIC, BEV_VEHICLE, BEV_PEDESTRIAN = int(BEVClass.STATIC_OBJECT), int(BEVClass.VEHICLE), int(BEVClass.PEDESTRIAN)

#: the ego box as points in the body frame (rear axle at the origin): its centre and 4 corners, [5, 2] m
EGO_BOX_POINTS = torch.tensor([[EGO_REAR_AXLE_TO_CENTER, 0.0]] + [
    [EGO_REAR_AXLE_TO_CENTER + sx * EGO_LENGTH / 2, sy * EGO_WIDTH / 2] for sx in (1, -1) for sy in (1, -1)])


def tracked_states(trajectory: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
    """The states the simulator's tracker drives for each candidate, from the ego status alone.

    The scorer does not score the 8 planned poses but the states its LQR tracker reaches at
    10 Hz (:func:`idol_rl.sim.tracker.simulate`); between poses 5 m or more apart, and where
    the plan asks for more than the ego's current motion allows, the two part (measured on
    the default world: of the chosen plans that leave the road, a third do so only in the
    tracked states). The tracker needs no map and no other agent, so the planner can run it
    itself: it starts at the rear axle (the origin of the current frame) with the body
    velocity and acceleration of ``("obs", "ego_status")``; the steering angle and yaw rate,
    which the observation does not carry, start at zero.

    trajectory [B or 1, K, 8, 3] (current rear-axle frame), ego_status [B, 8] ->
    [B, K, 41, 11] float64 states (:class:`~idol_rl.sim.tracker.StateIndex`) at t = 0, 0.1,
    ..., 4.0 s, without gradient."""
    b = ego_status.shape[0]
    traj = trajectory.detach().expand(b, *trajectory.shape[1:])  # [B, K, 8, 3]
    k = traj.shape[1]
    with torch.no_grad():
        init = torch.zeros(b, NUM_STATE_FIELDS, dtype=torch.float64, device=traj.device)
        init[:, StateIndex.VELOCITY_X : StateIndex.VELOCITY_Y + 1] = ego_status[:, 4:6].double()
        init[:, StateIndex.ACCELERATION_X : StateIndex.ACCELERATION_Y + 1] = ego_status[:, 6:8].double()
        states = simulate(init[:, None].expand(b, k, -1).reshape(b * k, -1), traj.reshape(b * k, *traj.shape[2:]).double())
    return states.reshape(b, k, *states.shape[1:])  # [B, K, 41, 11]


def tracked_path(trajectory: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
    """The poses of :func:`tracked_states`: [B, K, 41, 3] (x, y, heading) in the trajectory's dtype."""
    return tracked_states(trajectory, ego_status)[..., :3].to(trajectory.dtype)


#: the tracked state at each plan pose's time (0.5 s steps of 10 Hz states)
PLAN_TIME_STATES = slice(5, None, 5)


class SemanticPathNet(nn.Module):
    """Features of the planner's own BEV semantic prediction under the ego box along a path.

    The BEV decoder is trained to say where the road, the walkway and the objects are; the
    reward heads ask whether candidate k's ego box stays on the road and clear of objects.
    Each pose of the candidate reads the predicted class probabilities (softmax of the
    current ``("plan", "bev_logits")``, detached: perception is supervised by L_map alone)
    at the box's centre and 4 corners (bilinear; the map covers ``x_range_m`` x
    ``y_range_m``, points outside read zero and are flagged), a shared MLP sees them with
    the pose (x, y in units of ``scale_m``, heading), and the per-pose features are max- and
    mean-pooled over time. With ``track`` the path is the one the scorer's tracker drives
    (:func:`tracked_states`, from the ego status): the evidence is read at all 41 tracked
    states, the features at the 8 tracked states of the plan's times, and the evidence gains
    a fourth scalar, whether those states pass NAVSIM's comfort bounds
    (:func:`idol_rl.sim.comfort.comfort_v1`: comfort is a function of the ego's own motion,
    which the tracker gives; on the default world it equals the scorer's label on every
    candidate of 200 validation scenes, where the comfort head agreed on 92%). Nothing here
    reads the map or the other agents: only the planner's own prediction and the ego's own
    motion.

    With ``far_read_x_m``, a pose beyond that x (m, inside the map) reads the map at that x,
    heading kept: the road is taken to continue as it is near the map's far edge. The default
    world's highways are driven at 20-30 m/s, so 4 s of plan end 80-120 m ahead of a 32 m map,
    and without it a lane change that leaves the road out there reads nothing; on the val
    split's candidates, reading at 30 m raised the within-scene AUC of the predicted off-road
    evidence for DAC on highways from 0.90-0.92 to 0.995-0.999 (docs/experiments.md, "The far
    read: tried, not kept"; issue 11).
    """

    def __init__(self, d_model: int, hidden: int, num_classes: int, x_range_m, y_range_m, scale_m: float, *,
                 track: bool = False, far_read_x_m: float | None = None) -> None:
        super().__init__()
        self.x_range = (float(x_range_m[0]), float(x_range_m[1]))
        if far_read_x_m is not None and not self.x_range[0] < float(far_read_x_m) <= self.x_range[1]:
            raise ValueError(f"SemanticPathNet: far_read_x_m={far_read_x_m} must lie in the map's x range {self.x_range} (m)")
        self.far_read_x_m = None if far_read_x_m is None else float(far_read_x_m)
        self.y_range = (float(y_range_m[0]), float(y_range_m[1]))
        self.scale_m = float(scale_m)
        self.track = bool(track)
        self.num_evidence = PATH_EVIDENCE + (1 if self.track else 0)  # [offroad, obstacle, in view(, comfortable)]
        self.register_buffer("box_points", EGO_BOX_POINTS.clone(), persistent=False)  # [5, 2]
        n = self.box_points.shape[0]
        self.pose_mlp = mlp(n * (num_classes + 1) + 3, hidden, d_model)
        self.out = nn.Linear(2 * d_model, d_model)

    def read_path(self, bev_logits: torch.Tensor, trajectory: torch.Tensor, ego_status: torch.Tensor | None = None):
        """Read the map along the path: the plan [B or 1, K, 8, 3], or with ``track`` its
        tracked states (needs ``ego_status`` [B, 8]). Returns (path [B or 1, K, T, 3], read
        [B, K, T, 5, C], in view [B, K, T, 5], evidence [B, K, ``num_evidence``])."""
        if not self.track:
            read, inside = self.read_under_box(bev_logits, trajectory)
            return trajectory, read, inside, self.evidence(read, inside)
        if ego_status is None:
            raise ValueError(f"SemanticPathNet(track=True) needs the ego status {'.'.join(EGO_STATUS_KEY)} [B, 8] to track the path")
        states = tracked_states(trajectory, ego_status)  # [B, K, 41, 11]
        path = states[..., :3].to(trajectory.dtype)
        read, inside = self.read_under_box(bev_logits, path)
        comfortable = comfort_v1(states).to(read.dtype)  # [B, K]
        return path, read, inside, torch.cat([self.evidence(read, inside), comfortable[..., None]], dim=-1)

    def box_points_xy(self, trajectory: torch.Tensor) -> torch.Tensor:
        """[..., T, 3] poses -> [..., T, 5, 2] the ego box's centre and corners (m)."""
        c, s = torch.cos(trajectory[..., 2:3]), torch.sin(trajectory[..., 2:3])  # [..., T, 1]
        px, py = self.box_points[:, 0], self.box_points[:, 1]  # [5]
        return trajectory[..., None, :2] + torch.stack([c * px - s * py, s * px + c * py], dim=-1)

    def read_under_box(self, bev_logits: torch.Tensor, trajectory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The predicted class probabilities under the ego box along a path: bev_logits
        [B, C, H, W] (rows x ascending over x_range, columns y over y_range), trajectory
        [B or 1, K, T, 3] -> (read [B, K, T, 5, C], in view [B, K, T, 5] as 0 / 1)."""
        b, c = bev_logits.shape[:2]
        traj = trajectory.expand(b, *trajectory.shape[1:])  # [B, K, T, 3]
        k, t = traj.shape[1:3]
        if self.far_read_x_m is not None:  # poses beyond it read the map there (see the class docstring)
            traj = torch.cat([traj[..., :1].clamp(max=self.far_read_x_m), traj[..., 1:]], dim=-1)
        pts = self.box_points_xy(traj)  # [B, K, T, 5, 2]
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        # grid_sample: x indexes the columns (y), y the rows (x); align_corners=False: -1 / +1 are the map's edges
        norm = torch.stack([(pts[..., 1] - y0) / (y1 - y0) * 2 - 1, (pts[..., 0] - x0) / (x1 - x0) * 2 - 1], dim=-1)
        probs = torch.softmax(bev_logits.detach(), dim=1)
        read = F.grid_sample(probs, norm.reshape(b, -1, 1, 2), mode="bilinear", padding_mode="zeros", align_corners=False)
        read = read[..., 0].transpose(1, 2).reshape(b, k, t, -1, c)  # [B, K, T, 5, C]
        inside = (norm.abs() <= 1).all(-1).to(read.dtype)  # [B, K, T, 5]
        return read, inside

    def forward(self, bev_logits: torch.Tensor, trajectory: torch.Tensor,
                ego_status: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """bev_logits [B, C, H, W], trajectory [B or 1, K, 8, 3] (and ego_status [B, 8] with
        ``track``) -> (features [B, K, d], evidence [B, K, ``num_evidence``], :meth:`read_path`)."""
        path, read, inside, evidence = self.read_path(bev_logits, trajectory, ego_status)  # [B or 1, K, T, 3], ..., [B, K, E]
        if self.track:  # the per-pose features at the plan's 8 times
            path, read, inside = path[:, :, PLAN_TIME_STATES], read[:, :, PLAN_TIME_STATES], inside[:, :, PLAN_TIME_STATES]
        path = path.expand(read.shape[0], *path.shape[1:])
        pose = torch.cat([path[..., :2] / self.scale_m, path[..., 2:3]], dim=-1)  # [B, K, 8, 3]
        h = self.pose_mlp(torch.cat([read.flatten(-2), inside, pose], dim=-1))  # [B, K, 8, d]
        features = self.out(torch.cat([h.amax(dim=2), h.mean(dim=2)], dim=-1))  # [B, K, d]
        return features, evidence

    @staticmethod
    def evidence(read: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """[B, K, T, 5, C] class probabilities under the box points, [B, K, T, 5] in view ->
        [B, K, 3]: the largest predicted probability, over the points in view, of being off
        the road (background + walkway) and of an object (static, vehicle, pedestrian), and
        the share of the points in view. These are the direct answers to DAC's and NC's
        questions; the heads weigh them with one linear layer each (:class:`RewardModel`),
        a short path from evidence to logit that a few hundred steps can learn."""
        offroad = read[..., BEV_BACKGROUND] + read[..., BEV_WALKWAY]  # [B, K, T, 5]
        obstacle = read[..., BEV_STATIC] + read[..., BEV_VEHICLE] + read[..., BEV_PEDESTRIAN]
        return torch.stack([(offroad * inside).amax(dim=(-2, -1)), (obstacle * inside).amax(dim=(-2, -1)),
                            inside.mean(dim=(-2, -1))], dim=-1)


#: number of evidence scalars SemanticPathNet.evidence gives per candidate (one more with ``track``)
PATH_EVIDENCE = 3


class RewardModel(StepModule):
    """Per-candidate reward features and heads (WoTE's design).

    Features of candidate k: the pooled conv features of the current BEV B^(0) and of the
    last imagined state B_k^(U) of the candidate's rollout, its ego query e_k (the query
    the rollout started from) and the rollout's final ego query e_k^(U), and, with
    ``path_features``, what lies along the scored trajectory's poses (``latent``: B^(0),
    :class:`TrajectoryFeatureNet`; ``semantic``: the predicted BEV classes under the ego box,
    :class:`SemanticPathNet`), concatenated and fused by an MLP. Heads (one MLP
    each): the imitation logit (softmax over K) and one sigmoid logit per simulator
    sub-metric of ``metrics``.

    in_keys: ("latent", "bev_tokens") [B, N, d], ("latent", "rollout_bev")
    [B, K, U + 1, N, d], ("latent", "rollout_query") [B, K, U + 1, d]; with path features
    also ("latent", "scored_trajectory") [B or 1, K, 8, 3], for ``semantic``
    ("plan", "bev_logits") [B, 8, H_bev, W_bev], and with ``path_tracking`` (the path read
    is the tracked one, :func:`tracked_path`) ("obs", "ego_status") [B, 8].
    out_keys: ("plan", "imitation_logit") [B, K], ("plan", "metric_logit", m) [B, K] for m in
    ``metrics``.
    """

    def __init__(self, d_model: int, metrics: Sequence[str], conv_channels: int, conv_layers: int, hidden: int, grid: int, *,
                 num_anchors: int | None = None, path_features: str = "none", range_m: float | None = None,
                 bev_x_range_m=None, bev_y_range_m=None, path_tracking: bool = False, center_x_m: float = 0.0,
                 path_far_read_m: float | None = None,
                 in_keys=None, out_keys=None) -> None:
        if path_features not in PATH_FEATURES:
            raise ValueError(f"RewardModel: path_features must be one of {PATH_FEATURES}, got '{path_features}'")
        if path_features != "none" and range_m is None:
            raise ValueError(f"RewardModel: path_features='{path_features}' needs range_m (the token grid's half extent)")
        if path_features == "semantic" and (bev_x_range_m is None or bev_y_range_m is None):
            raise ValueError("RewardModel: path_features='semantic' needs bev_x_range_m and bev_y_range_m (the BEV map's extent)")
        self.path_tracking = bool(path_tracking) and path_features != "none"  # with none there is no path to track
        self.metrics = tuple(metrics)
        self.path_features = path_features
        if in_keys is None:
            in_keys = [LATENT_BEV, LATENT_ROLLOUT_BEV, LATENT_ROLLOUT_QUERY]
            in_keys += [LATENT_SCORED_TRAJECTORY] if path_features != "none" else []
            in_keys += [BEV_LOGITS_KEY] if path_features == "semantic" else []
            in_keys += [EGO_STATUS_KEY] if self.path_tracking else []
        super().__init__(in_keys, out_keys if out_keys is not None else [IMITATION_KEY] + [metric_key(m) for m in self.metrics])
        self.bev_net = BEVFeatureNet(d_model, conv_channels, conv_layers, grid)
        self.path_net: nn.Module | None = None
        if path_features == "latent":
            self.path_net = TrajectoryFeatureNet(d_model, hidden, grid, range_m, center_x_m)
        elif path_features == "semantic":
            self.path_net = SemanticPathNet(d_model, hidden, NUM_BEV_CLASSES, bev_x_range_m, bev_y_range_m, range_m,
                                            track=self.path_tracking, far_read_x_m=path_far_read_m)
            # one linear read-out of the path evidence per metric head, zero at the start
            self.evidence_heads = nn.Linear(self.path_net.num_evidence, len(self.metrics))
            nn.init.zeros_(self.evidence_heads.weight)
            nn.init.zeros_(self.evidence_heads.bias)
        self.fuse = mlp((5 if self.path_net is not None else 4) * d_model, hidden, d_model)
        self.imitation_head = mlp(d_model, hidden, 1)
        self.metric_heads = nn.ModuleDict({m: mlp(d_model, hidden, 1) for m in self.metrics})
        # Per-anchor bias of every head (row 0: imitation, row 1 + i: metric i), [1 + M, K]:
        # candidate k is anchor k (+ its offset), so the heads' bias may depend on the anchor.
        # Zero (no effect) unless set from the metric cache by init_prior.
        self.anchor_prior = None if num_anchors is None else nn.Parameter(torch.zeros(1 + len(self.metrics), int(num_anchors)))

    @torch.no_grad()
    def init_prior(self, metric_means: Mapping[str, torch.Tensor], imitation_prior: torch.Tensor | None = None, *,
                   zero_output: bool = True, eps: float = 1e-3) -> None:
        """Start every head at the prior of the training labels (empirical Bayes).

        ``metric_means[m]`` [K]: mean simulator label of metric m per anchor over the training
        scenes (the metric cache); the sigmoid head of m starts at ``logit(mean)`` (clamped to
        [eps, 1 - eps]). ``imitation_prior`` [K]: mean imitation target per anchor; the
        imitation head starts at its log (up to a constant: softmax = the prior). With
        ``zero_output`` the heads' last linear layers start at zero, so an untrained model
        scores every scene with the prior (it picks the anchor that is best on average, never
        one that is off-road on most training scenes) and training learns the deviation.
        """
        if self.anchor_prior is None:
            raise RuntimeError("RewardModel.init_prior: built without num_anchors (no per-anchor prior)")
        k = self.anchor_prior.shape[1]
        missing = sorted(set(self.metrics) - set(metric_means))
        if missing:
            raise ValueError(f"RewardModel.init_prior: metric_means lacks {missing}")
        rows = [imitation_prior] + [metric_means[m] for m in self.metrics]
        for i, row in enumerate(rows):
            if row is None:
                continue
            row = torch.as_tensor(row, dtype=torch.float32)
            if row.shape != (k,):
                name = "imitation_prior" if i == 0 else f"metric_means[{self.metrics[i - 1]!r}]"
                raise ValueError(f"RewardModel.init_prior: {name}: expected shape [{k}], got {list(row.shape)}")
            if i == 0:
                value = row.clamp_min(1e-12).log()
                value = value - value.mean()
            else:
                value = torch.logit(row.clamp(eps, 1 - eps))
            self.anchor_prior[i] = value
        if zero_output:
            for head in (self.imitation_head, *self.metric_heads.values()):
                nn.init.zeros_(head[-1].weight)
                nn.init.zeros_(head[-1].bias)

    def score_features(self, bev: torch.Tensor, rollout_bev: torch.Tensor, rollout_query: torch.Tensor,
                       trajectory: torch.Tensor | None = None, bev_logits: torch.Tensor | None = None,
                       ego_status: torch.Tensor | None = None):
        b, k = rollout_query.shape[:2]
        current = self.bev_net(bev).unsqueeze(1).expand(b, k, -1)  # [B, K, d]
        future = self.bev_net(rollout_bev[:, :, -1].flatten(0, 1)).reshape(b, k, -1)  # [B, K, d]
        parts = [current, future, rollout_query[:, :, 0], rollout_query[:, :, -1]]
        if self.path_net is not None:
            if trajectory is None:
                raise ValueError(f"RewardModel: path_features='{self.path_features}' needs the scored trajectory "
                                 f"{'.'.join(LATENT_SCORED_TRAJECTORY)} [B or 1, K, 8, 3]")
            if self.path_features == "semantic":
                if bev_logits is None:
                    raise ValueError(f"RewardModel: path_features='semantic' needs the BEV prediction {'.'.join(BEV_LOGITS_KEY)}")
                features, evidence = self.path_net(bev_logits, trajectory, ego_status)  # [B, K, d], [B, K, E]
                parts.append(features)
            else:
                if self.path_tracking:  # the tracked states at the plan's 8 times
                    if ego_status is None:
                        raise ValueError(f"RewardModel: path_tracking needs the ego status {'.'.join(EGO_STATUS_KEY)} [B, 8]")
                    trajectory = tracked_path(trajectory, ego_status)[:, :, PLAN_TIME_STATES]  # [B, K, 8, 3]
                parts.append(self.path_net(bev, trajectory))  # [B, K, d]
        h = self.fuse(torch.cat(parts, dim=-1))  # [B, K, d]
        imitation = self.imitation_head(h).squeeze(-1)  # [B, K]
        metric_logits = {m: head(h).squeeze(-1) for m, head in self.metric_heads.items()}  # each [B, K]
        if self.path_features == "semantic":
            read_out = self.evidence_heads(evidence)  # [B, K, M]
            metric_logits = {m: v + read_out[..., i] for i, (m, v) in enumerate(metric_logits.items())}
        if self.anchor_prior is not None:
            if self.anchor_prior.shape[1] != k:
                raise ValueError(f"RewardModel: {k} candidates per scene, but the anchor prior has {self.anchor_prior.shape[1]}")
            imitation = imitation + self.anchor_prior[0]
            metric_logits = {m: v + self.anchor_prior[1 + i] for i, (m, v) in enumerate(metric_logits.items())}
        return imitation, metric_logits

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = [tensordict.get(k) for k in self.in_keys]
        if self.path_tracking and self.path_features == "latent":  # no BEV logits between the trajectory and the ego status
            inputs.insert(-1, None)
        imitation, metric_logits = self.score_features(*inputs)
        tensordict.set(self.out_keys[0], imitation)
        for m, key in zip(self.metrics, self.out_keys[1:], strict=True):
            tensordict.set(key, metric_logits[m])
        return tensordict


class ScoreFusion(StepModule):
    """Fused selection score and the selected trajectory (no parameters).

    score_k = imitation * log softmax_k(imitation_logit) + sum_m log_weights[m] * log s_m
    + sum_weight * log(sum_m sum_coefficients[m] * s_m), s_m = sigmoid(metric logit m).
    WoTE's v1 form: imitation 0.1, log {nc: 0.5, dac: 0.5}, sum_weight 1, sum {ttc: 5,
    comfort: 2, ep: 5}; Hydra-MDP's v2 form: 0.03, {tlc: 0.1, nc: 0.1, dac: 0.9, ddc: 0.2},
    6, {ttc: 7, ep: 7, lk: 3}. The selected trajectory is the candidate of highest score.

    in_keys: ("plan", "imitation_logit"), ("plan", "metric_logit", m) for the metrics the
    weights name, ("plan", "trajectory") [B, K, 8, 3].
    out_keys: ("plan", "score") [B, K], ("plan", "selected") [B, 8, 3].
    """

    def __init__(self, imitation: float, log_weights: Mapping[str, float], sum_weight: float,
                 sum_coefficients: Mapping[str, float], *, trajectory_key=("plan", "trajectory")) -> None:
        self.imitation = float(imitation)
        self.log_weights = {m: float(w) for m, w in log_weights.items()}
        self.sum_weight = float(sum_weight)
        self.sum_coefficients = {m: float(c) for m, c in sum_coefficients.items()}
        names = sorted(set(self.log_weights) | set(self.sum_coefficients))
        super().__init__([IMITATION_KEY, *(metric_key(m) for m in names), trajectory_key], [SCORE_KEY, SELECTED_KEY])
        self._names = names

    def fuse(self, imitation_logit: torch.Tensor, metric_logits: Mapping[str, torch.Tensor]) -> torch.Tensor:
        score = self.imitation * F.log_softmax(imitation_logit, dim=-1)  # [B, K]
        for m, w in self.log_weights.items():
            score = score + w * F.logsigmoid(metric_logits[m])
        if self.sum_coefficients:
            total = sum(c * torch.sigmoid(metric_logits[m]) for m, c in self.sum_coefficients.items())
            score = score + self.sum_weight * torch.log(total.clamp_min(1e-6))
        return score

    @staticmethod
    def select(score: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        best = score.argmax(dim=-1)  # [B]
        return trajectory[torch.arange(trajectory.shape[0], device=trajectory.device), best]  # [B, 8, 3]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        score = self.fuse(tensordict.get(IMITATION_KEY), {m: tensordict.get(metric_key(m)) for m in self._names})
        tensordict.set(SCORE_KEY, score)
        tensordict.set(SELECTED_KEY, self.select(score, tensordict.get(self.in_keys[-1])))
        return tensordict
