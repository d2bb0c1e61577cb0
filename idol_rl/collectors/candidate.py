"""Candidate collection: propose K trajectories per scene, score them, yield TensorDicts [B].

A *candidate policy* is a TensorDict module that reads a batch of scenes (with their
``obs`` features) and writes ``("candidates", "trajectory")`` [B, K, 8, 3] (rear-axle
x, y, heading at t = 0.5 .. 4.0 s, current rear-axle frame):

* :class:`AnchorVocabularyPolicy`: the frozen anchor vocabulary for every scene (its
  scores are what the metric cache stores; imitation pretraining);
* :class:`PlannerCandidatePolicy`: the current planner's own candidates anchor + offset,
  optionally with sampled Gaussian perturbations (reward fine-tuning); the planner's
  predictions (``plan``) are kept next to the candidates. With ``samples`` = G > 0 it also
  explores: G trajectories drawn around each candidate (or each of the top-M by fused score)
  from a :class:`~idol_rl.modules.exploration.TrajectoryGaussian`, written under ``samples``
  with their behaviour log-density.

:class:`CandidateCollector` is a :class:`torchrl.collectors.BaseCollector`: it iterates
the scenes of a dataset, runs the policy, scores the candidates with :class:`PDMScorer`
in batches (the candidates and the samples of a batch in one scoring call) and yields one
TensorDict [B] per batch. Weights reach its policy through
``update_policy_weights_`` as with any TorchRL collector, and its position in the dataset
is part of ``state_dict`` (a resumed run continues where it stopped).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.collectors import BaseCollector

from idol_rl.data.keys import PLAN_STEPS
from idol_rl.modules.exploration import TrajectoryGaussian
from idol_rl.sim import PDMScorer
from idol_rl.sim.tracker import NUM_STATES

INDEX_KEY = "scene_index"  #: int64 [B]: row of the scene in its dataset (and its feature cache)
# Not "index": TensorDictReplayBuffer overwrites "index" with the storage position on every write,
# which equals the scene row only when the rows arrive in dataset order (a pretraining buffer).
CANDIDATES_KEY = ("candidates", "trajectory")
SAMPLES_KEY = ("samples", "trajectory")  #: [B, M, G, 8, 3] exploration samples around M candidates
SAMPLE_CANDIDATE_KEY = ("samples", "candidate")  #: int64 [B, M]: the candidate each group is drawn around
SAMPLE_LOG_PROB_KEY = ("samples", "log_prob")  #: [B, M, G]: log-density under the behaviour policy
EXPERT_KEY = ("expert", "trajectory")


class AnchorVocabularyPolicy(TensorDictModuleBase):
    """The frozen anchor vocabulary as a candidate policy: every scene gets the same K anchors.

    Args:
        anchors: [K, 8, 3] (m, m, rad; current rear-axle frame).
    """

    def __init__(self, anchors: torch.Tensor):
        super().__init__()
        if anchors.ndim != 3 or tuple(anchors.shape[1:]) != (PLAN_STEPS, 3):
            raise ValueError(f"anchors: expected shape [K, 8, 3], got {list(anchors.shape)}")
        self.register_buffer("anchors", anchors.float())
        self.in_keys = [EXPERT_KEY]
        self.out_keys = [CANDIDATES_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = tensordict.batch_size[0]
        tensordict.set(CANDIDATES_KEY, self.anchors[None].expand(b, *self.anchors.shape).clone())  # [B, K, 8, 3]
        return tensordict


class PlannerCandidatePolicy(TensorDictModuleBase):
    """The current planner's candidates (anchor + offset), optionally perturbed, and samples around them.

    Args:
        planner: an :class:`idol_rl.modules.IDOLPlanner` (run in eval mode, no gradient).
        noise_std: standard deviation of Gaussian perturbations added to every candidate pose
            (x, y in m, heading in rad); 0 keeps the planner's own candidates, so their labels
            are exactly the scores of ``("plan", "trajectory")``.
        seed: seed of the perturbation generator.
        samples: G, exploration samples per explored candidate (0: none).
        exploration: the :class:`~idol_rl.modules.exploration.TrajectoryGaussian` the samples
            are drawn from, around ``("plan", "trajectory")`` (required when ``samples`` > 0).
        top_m: explore only the M candidates of highest fused score ``("plan", "score")``
            of each scene (in descending score order); None: all K, in candidate order.

    With samples it also writes ``("samples", "trajectory")`` [B, M, G, 8, 3],
    ``("samples", "candidate")`` int64 [B, M] (the candidate of each group) and
    ``("samples", "log_prob")`` [B, M, G] (log-density of each sample under ``exploration``
    around that candidate: the behaviour log-probability of a PPO ratio).
    """

    def __init__(self, planner: nn.Module, *, noise_std: float = 0.0, seed: int = 0, samples: int = 0,
                 exploration: TrajectoryGaussian | None = None, top_m: int | None = None):
        super().__init__()
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        if samples < 0:
            raise ValueError(f"samples must be >= 0, got {samples}")
        if samples > 0 and exploration is None:
            raise ValueError("samples > 0 needs an exploration distribution (a TrajectoryGaussian)")
        if top_m is not None and top_m < 1:
            raise ValueError(f"top_m must be >= 1 or None, got {top_m}")
        self.planner = planner
        self.noise_std = float(noise_std)
        self.samples, self.exploration, self.top_m = int(samples), exploration, top_m
        self.generator = torch.Generator().manual_seed(int(seed))
        self.in_keys = list(planner.in_keys)
        self.out_keys = [CANDIDATES_KEY, *planner.out_keys]
        if self.samples > 0:
            self.out_keys += [SAMPLES_KEY, SAMPLE_CANDIDATE_KEY, SAMPLE_LOG_PROB_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        was_training = self.planner.training
        self.planner.eval()
        with torch.no_grad():
            out = self.planner(tensordict)
        self.planner.train(was_training)
        plan = out.get(("plan", "trajectory"))  # [B, K, 8, 3]
        cand = plan.clone()
        if self.noise_std > 0:
            cand = cand + self.noise_std * torch.randn(cand.shape, generator=self.generator).to(cand.device)
        out.set(CANDIDATES_KEY, cand)
        if self.samples > 0:
            self._explore(out, plan)
        return out

    def _explore(self, out: TensorDictBase, plan: torch.Tensor) -> None:
        b, k = plan.shape[:2]
        if self.top_m is None or self.top_m >= k:
            which = torch.arange(k, device=plan.device).expand(b, k)  # [B, M = K]
        else:
            which = out.get(("plan", "score")).topk(self.top_m, dim=-1).indices  # [B, M]
        mean = plan.gather(1, which[..., None, None].expand(-1, -1, *plan.shape[2:]))  # [B, M, 8, 3]
        drawn = self.exploration.sample(mean, self.samples, generator=self.generator)  # [B, M, G, 8, 3]
        out.set(SAMPLES_KEY, drawn)
        out.set(SAMPLE_CANDIDATE_KEY, which.clone())
        out.set(SAMPLE_LOG_PROB_KEY, self.exploration.log_prob(drawn, mean[:, :, None]))


class CandidateCollector(BaseCollector):
    """Propose, score and yield candidates over the scenes of a dataset.

    Args:
        scenes: TensorDict [N] of scenes (``load_scenes``; memory-mapped).
        policy: a candidate policy (writes ``("candidates", "trajectory")`` [B, K, 8, 3]).
        scorer: the :class:`PDMScorer` whose sub-metrics label the candidates.
        features: optional TensorDict [N] of ``obs`` / ``target`` features (``load_features``),
            joined to each batch before the policy runs (a planner policy needs it).
        batch_size: scenes per yielded batch (and per scoring call).
        total_scenes: scenes to collect in all; -1 runs forever (epochs of the dataset).
        shuffle: visit the scenes in a fresh random order each epoch (``seed``); else in order.
        seed: seed of the visiting order.
        indices: optional subset of dataset rows to visit (e.g. one DDP rank's shard).
        keep_predictions: keep the policy's ``plan`` predictions in the output (fine-tuning).
        pdm_closed: optional [N, 41, 3] PDM-Closed trajectory of every scene (the EP reference,
            ``PDMScorer.pdm_closed_states``; an [N, 8, 3] plan is re-interpolated instead),
            computed once per scene and reused by every collection;
            None: the scorer computes it for each batch.
        extra_labels: scorer outputs kept under ``candidates`` besides the sub-metrics and the
            score (the metric cache keeps ``"progress"``, the raw route progress in m that EP is
            normalised from); each must be a key of the scorer's output.

    Each yielded TensorDict [B] holds ``scene_index`` (int64 row of the scene: its feature-cache
    row), ``("expert", "trajectory")`` [B, 8, 3], ``("candidates", "trajectory")``
    [B, K, 8, 3], ``("candidates", m)`` [B, K] for every sub-metric of the scorer,
    ``("candidates", "score")`` [B, K] (PDMS / EPDMS), ``("candidates", "label_valid")``
    [B, K], every ``extra_labels`` entry [B, K], ``("plan", "future_index")`` [B] (the candidate
    nearest the expert) and, with
    ``keep_predictions``, the policy's ``plan`` entries. An exploring policy's samples come
    scored under ``samples``: ``trajectory`` [B, M, G, 8, 3], ``candidate`` [B, M],
    ``log_prob`` [B, M, G], every sub-metric and ``score`` [B, M, G]. Only numeric entries:
    strings do not survive memory-mapped storage.
    """

    def __init__(
        self,
        scenes: TensorDictBase,
        policy: TensorDictModuleBase,
        scorer: PDMScorer,
        *,
        features: TensorDictBase | None = None,
        batch_size: int = 8,
        total_scenes: int = -1,
        shuffle: bool = True,
        seed: int = 0,
        indices: torch.Tensor | None = None,
        keep_predictions: bool = False,
        pdm_closed: torch.Tensor | None = None,
        extra_labels: Sequence[str] = (),
    ):
        super().__init__()
        if scenes.batch_dims != 1:
            raise ValueError(f"scenes must be a TensorDict [N], got batch size {list(scenes.batch_size)}")
        if features is not None and features.batch_size != scenes.batch_size:
            raise ValueError(f"features: expected batch size {list(scenes.batch_size)}, got {list(features.batch_size)}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if pdm_closed is not None and tuple(pdm_closed.shape) not in ((scenes.shape[0], NUM_STATES, 3), (scenes.shape[0], PLAN_STEPS, 3)):
            raise ValueError(f"pdm_closed: expected shape [{scenes.shape[0]}, {NUM_STATES}, 3] (or an [N, {PLAN_STEPS}, 3] plan), "
                             f"got {list(pdm_closed.shape)}")
        self.pdm_closed = pdm_closed
        self.extra_labels = tuple(str(m) for m in extra_labels)
        if clash := [m for m in self.extra_labels if m in (*scorer.metric_keys, "score", "label_valid", "trajectory")]:
            raise ValueError(f"extra_labels: {clash} are written under candidates already")
        self.scenes, self.features, self.policy, self.scorer = scenes, features, policy, scorer
        self.indices = torch.arange(scenes.shape[0]) if indices is None else torch.as_tensor(indices, dtype=torch.long)
        if self.indices.numel() == 0:
            raise ValueError("CandidateCollector: no scenes to visit")
        self.batch_size, self.shuffle, self.keep_predictions = int(batch_size), bool(shuffle), bool(keep_predictions)
        self.total_frames, self.requested_frames_per_batch, self.frames_per_batch = int(total_scenes), self.batch_size, self.batch_size
        # attributes BaseCollector's iteration and weight-update paths read
        self.trajs_per_batch = None
        self.replay_write_mode = "frames"
        self._weight_updater = None
        self._weight_sync_schemes = None
        self._seed = int(seed)
        self._epoch = 0
        self._position = 0  # scenes of the current epoch already yielded
        self._collected = 0
        self._batches = 0  # batches collected: the draw number of the next one (its perturbation seed)
        self._shutdown = False

    # -- order --------------------------------------------------------------------------------
    def _order(self, epoch: int) -> torch.Tensor:
        if not self.shuffle:
            return self.indices
        gen = torch.Generator().manual_seed(self._seed * 1_000_003 + epoch)
        return self.indices[torch.randperm(self.indices.numel(), generator=gen)]

    def _next_indices(self) -> torch.Tensor:
        order = self._order(self._epoch)
        idx = order[self._position : self._position + self.batch_size]
        self._position += idx.numel()
        if self._position >= order.numel():
            self._epoch, self._position = self._epoch + 1, 0
        return idx

    def _seed_draw(self, draw: int) -> None:
        # A perturbing policy's generator is re-seeded per batch from (seed, draw number), so a
        # batch's candidates do not depend on which process collects it (MultiCandidateCollector).
        gen = getattr(self.policy, "generator", None)
        if isinstance(gen, torch.Generator):
            gen.manual_seed((self._seed + 1) * 2_000_029 + int(draw))

    # -- one batch ----------------------------------------------------------------------------
    def collect(self, idx: torch.Tensor, *, draw: int | None = None) -> TensorDict:
        """Propose and score candidates for the dataset rows ``idx`` [B]; see the class docstring.

        ``draw``: the batch's number in the collection, seeding a perturbing policy's noise
        (None keeps the generator's current state)."""
        if draw is not None:
            self._seed_draw(draw)
        batch = self.scenes[idx].to_tensordict()  # [B], read from the memory map
        if self.features is not None:
            batch.update(self.features[idx].to_tensordict())
        batch = self.policy(batch)
        cand = batch.get(CANDIDATES_KEY)  # [B, K, 8, 3]
        b, k = cand.shape[:2]
        samples = batch.get(SAMPLES_KEY, None)  # [B, M, G, 8, 3] or None
        scored = cand if samples is None else torch.cat([cand, samples.flatten(1, 2)], 1)  # [B, K (+ M G), 8, 3]
        pdm = None if self.pdm_closed is None else self.pdm_closed[idx]  # [B, 41, 3]
        result = self.scorer(batch, scored, pdm_closed=pdm)  # [B, K (+ M G)]
        names = {m: m for m in self.scorer.metric_keys} | {"score": self.scorer.aggregate_key}
        if missing := [m for m in self.extra_labels if m not in result.keys()]:
            raise KeyError(f"extra_labels: the scorer's output has no {missing} (it has {sorted(result.keys())})")
        labels = {name: result[key][:, :k] for name, key in names.items()}
        labels.update({m: result[m][:, :k] for m in self.extra_labels})
        labels["label_valid"] = torch.ones(b, k, dtype=torch.bool, device=cand.device)
        labels["trajectory"] = cand
        expert = batch.get(EXPERT_KEY)
        # the future BEV target shows the ego on the expert's poses: decode the nearest anchor's future
        anchors = batch.get(("plan", "anchor"), None)
        anchors = cand if anchors is None else anchors.expand(b, k, PLAN_STEPS, 3)
        out = TensorDict(
            {
                INDEX_KEY: idx.clone(),
                "expert": {"trajectory": expert},
                "candidates": labels,
                "plan": {"future_index": nearest_candidate(expert, anchors)},
            },
            batch_size=[b],
        )
        if samples is not None:
            shape = samples.shape[1:3]  # [M, G]
            out.set("samples", {**{name: result[key][:, k:].reshape(b, *shape) for name, key in names.items()},
                                "trajectory": samples, "candidate": batch.get(SAMPLE_CANDIDATE_KEY),
                                "log_prob": batch.get(SAMPLE_LOG_PROB_KEY)})
        if self.keep_predictions and "plan" in batch.keys():
            for key in batch["plan"].keys(include_nested=True, leaves_only=True):
                full = ("plan", *((key,) if isinstance(key, str) else key))
                if full == ("plan", "future_index"):
                    continue
                value = batch.get(full)
                if value.ndim >= 1 and value.shape[0] == b:
                    out.set(full, value)
        return out

    # -- BaseCollector interface --------------------------------------------------------------
    def iterator(self) -> Iterator[TensorDictBase]:
        if self._shutdown:
            raise RuntimeError("CandidateCollector was shut down")
        while self.total_frames < 0 or self._collected < self.total_frames:
            idx = self._next_indices()
            if self.total_frames >= 0:
                idx = idx[: self.total_frames - self._collected]
            out = self.collect(idx, draw=self._batches)
            self._collected += idx.numel()
            self._batches += 1
            if self.post_collect_hook is not None:
                self.post_collect_hook(out)
            yield out

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed of the visiting order and of the perturbations (drawn per batch from it)."""
        self._seed = int(seed)
        return int(seed)

    def state_dict(self) -> OrderedDict:
        state = OrderedDict(seed=self._seed, epoch=self._epoch, position=self._position, collected=self._collected,
                            batches=self._batches)
        state["policy_state_dict"] = self.policy.state_dict()
        return state

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        if state_dict.get("pending"):
            raise ValueError(f"CandidateCollector.load_state_dict: the state holds {len(state_dict['pending'])} batches collected "
                             "but not yielded (a MultiCandidateCollector's); load it into a MultiCandidateCollector")
        self._seed, self._epoch = int(state_dict["seed"]), int(state_dict["epoch"])
        self._position, self._collected = int(state_dict["position"]), int(state_dict["collected"])
        self._batches = int(state_dict["batches"])
        self.policy.load_state_dict(state_dict["policy_state_dict"])

    def policy_weights(self) -> dict[str, torch.Tensor]:
        """The weights ``update_policy_weights_`` replaces (the planner's inside a PlannerCandidatePolicy)."""
        return getattr(self.policy, "planner", self.policy).state_dict()

    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """Local weight update: copy the given module's (or state dict's / TensorDict's)
        weights into the collector's policy (the planner inside a PlannerCandidatePolicy)."""
        target = getattr(self.policy, "planner", self.policy)
        if policy_or_weights is None:
            raise RuntimeError("update_policy_weights_: give the trained policy or its weights (a local collector has no server)")
        target.load_state_dict(weights_state_dict(policy_or_weights), strict=True)

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        """Stop collecting (no worker processes: nothing to join)."""
        self._shutdown = True

    def __repr__(self) -> str:
        return (f"CandidateCollector(scenes={self.indices.numel()}, batch_size={self.batch_size}, "
                f"total_scenes={self.total_frames}, policy={type(self.policy).__name__})")


def weights_state_dict(policy_or_weights) -> dict[str, torch.Tensor]:
    """A state dict from a module, a TensorDict of weights or a mapping (update_policy_weights_ inputs)."""
    if isinstance(policy_or_weights, nn.Module):
        return policy_or_weights.state_dict()
    if isinstance(policy_or_weights, TensorDictBase):
        return policy_or_weights.flatten_keys(".").to_dict()
    return dict(policy_or_weights)


def nearest_candidate(expert: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """Index [B] of the candidate ([B, K, 8, 3] or anchors [K, 8, 3]) nearest (24-D Euclidean) each expert [B, 8, 3]."""
    if candidates.ndim == 3:
        candidates = candidates[None]
    return (expert[:, None] - candidates).flatten(2).pow(2).sum(-1).argmin(1)
