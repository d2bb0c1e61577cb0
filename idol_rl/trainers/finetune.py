"""``idol-rl finetune checkpoint=RUN``: reward fine-tuning of a pretrained planner.

The collector (in the training process, or ``collector.workers`` processes: a
:class:`MultiCandidateCollector`; with ``collector.backend=ray`` Ray actors, locally or on a
cluster: a :class:`RayCandidateCollector`, the same batches) runs a copy of the current
planner over the train split (its own candidates anchor + offset, optionally perturbed, and with
``collector.exploration.samples`` = G also G samples around each candidate from the
exploration Gaussian), scores them online with :class:`PDMScorer` against the PDM-Closed
trajectory of each scene (computed once, kept next to the dataset), and writes the scored
rows to the replay buffer; the learner samples the buffer, trains with the terms of
``loss.weights`` (configs/finetune.yaml) and pushes its weights to the collector every
``collector.update_every`` steps through ``update_policy_weights_``.

The terms: the selection head's logit group-relatively over each scene's candidates
(``group_selection``; the fused score of the reward heads is detached, so the heads stay
calibrated probabilities), the offsets toward the better exploration samples
(``group_offset``), the reference (``ref``: KL of the selection and BC of the offsets to the
pretrained planner, whose outputs on every train scene are computed once at the start, a
frozen copy), and the supervised terms of pretraining on the online labels (L_sim against
the scores of the planner's own candidates, L_off with the best-scoring candidate as the
winner, ...). ``train.lr`` / ``train.offset_lr`` / ``train.selection_lr`` set the lr of the
trunk, the offset head and the selection head (0 freezes a part); BatchNorm running
statistics stay frozen (``train.freeze_batchnorm``). PDMS and every sub-metric on the same
test split are reported before and after, the weights' change in ``weight_change.json``
and, with ``eval.train_scenes``, the chosen candidate's scores on the train split.

Validation (``eval.val_scenes`` = N > 0): the planner is scored on the first N scenes of the
world's val split (disjoint from train and test; generated with its features if missing) at
step 0 and every ``eval.val_every`` steps, ``val.json``. With ``eval.keep: best_val`` the run
ends with the weights of the check whose val score (PDMS / EPDMS) is highest (the earliest of
equal ones; step 0, the pretrained planner, takes part), so the step count is chosen on val,
never on test. The checks leave every RNG as they found it: with ``keep: last`` a run with
checks trains exactly as one without.

Weight averaging (``train.ema_decay`` = d > 0): an exponential moving average of the weights
(:class:`torch.optim.swa_utils.AveragedModel`, ``w_ema <- d w_ema + (1 - d) w`` after every
step) is what the val checks score and what the run ends with; the collector keeps driving the
live weights it learns from. The selection head's chosen candidate flips between updates
(val PDMS moved by up to 4.7 points between checks 25 steps apart), so the average is the
steadier policy. The live weights stay in the checkpoint (``last_model``) for a resume.

Which features the reward heads score (``reward_candidates``) defaults to the pretrained
planner's own choice (``anchor``: the closed-loop rollout of anchor k, whose selected
trajectory is candidate k = anchor k + offset k). The online label of candidate k is then
the score of exactly the trajectory that selecting k executes. Switching to ``candidate``
re-encodes anchor + offset and rolls the world model out again: features the pretrained
heads never saw, so the selection changes before any update (the report then shows the
pretrained planner both ways).

The labels of a buffer row were computed for the candidates of the collector's weights
at collection time, at most ``update_every`` steps (plus the workers' batches in flight and
the buffer's age) behind the learner: L_sim's match check is therefore off in finetune.yaml
(``match_atol: null``), and the offset term's default is a bounded regression toward the
samples that beat their candidate (``positive_only``), not a policy gradient that replayed
rows can drive without bound.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from functools import partial
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from idol_rl.collectors import (
    INDEX_KEY,
    CandidateCollector,
    MultiCandidateCollector,
    PlannerCandidatePolicy,
    RayCandidateCollector,
    make_replay_buffer,
    reward_head_error,
)
from idol_rl.data import load_scenes
from idol_rl.data.distributed import Backend
from idol_rl.data.keys import Split
from idol_rl.device import on_cpu, resolve_device, to_device
from idol_rl.evaluation import diagnose, evaluate_agents, planner_agent, scene_batches, score_scenes
from idol_rl.modules import BEV_FUTURE_LOGITS_KEY, DECODED_FUTURE_INDEX_KEY, IDOLPlanner
from idol_rl.modules.exploration import TrajectoryGaussian
from idol_rl.modules.planning import TRAJECTORY_KEY
from idol_rl.modules.reward import SCORE_KEY, SELECTED_KEY
from idol_rl.modules.selection import SELECTION_LOGIT_KEY
from idol_rl.objectives import IDOLLoss
from idol_rl.sim import PDMScorer
from idol_rl.trainers.common import (
    CHECKPOINT,
    check_resume,
    check_sim_metrics,
    close_logger,
    dump_json,
    freeze_batchnorm,
    gather,
    given_dataset,
    load_checkpoint,
    log_scalars,
    make_logger,
    make_optimizer,
    prepare_features,
    prepare_pdm_closed,
    prepare_split,
    rng_state,
    run_scorer,
    save_checkpoint,
    scorer_label,
    scorer_traffic,
    seed_everything,
    set_rng_state,
    split_parameters,
    write_report_html,
)
from idol_rl.trainers.loop import StepLog, optimizer_step, restore_training
from idol_rl.trainers.pretrain import FEATURE_KEYS, SCENE_KEYS, label_priors, prepare_data

#: the planner's names in the before / after tables
PRETRAINED_AGENT, FINETUNED_AGENT = "idol (pretrained)", "idol (fine-tuned)"


def planner_from_checkpoint(state: dict, reward_candidates: str) -> IDOLPlanner:
    """The checkpoint's planner (strict load) with the given reward candidates."""
    model_cfg = copy.deepcopy(state["model_config"])
    model_cfg["reward"]["candidates"] = reward_candidates
    model_cfg["reward"]["eval_candidates"] = reward_candidates
    planner = IDOLPlanner.from_config(model_cfg, anchors=state["anchors"])
    planner.load_state_dict(state["model"], strict=True)
    return planner


def exploration_options(cfg: Mapping) -> dict:
    """PlannerCandidatePolicy's exploration arguments from ``collector.exploration``
    (``samples``, ``top_m``, and the Gaussian's ``sigma`` and ``degree``)."""
    cfg = dict(cfg)
    samples = int(cfg["samples"])
    noise = TrajectoryGaussian(list(cfg["sigma"]), degree=int(cfg["degree"]))
    return {"samples": samples, "exploration": noise if samples > 0 else None,
            "top_m": None if cfg["top_m"] is None else int(cfg["top_m"])}


def make_collector(train: Path, sensors, planner: IDOLPlanner, pdm_closed: torch.Tensor, *, version: str, noise_std: float,
                   traffic: str = "log",
                   batch_size: int, seed: int, exploration: Mapping | None = None) -> CandidateCollector:
    """The fine-tuning collector: a copy of the planner over the memory-mapped train split and
    its feature cache, scored by PDMScorer against the precomputed PDM-Closed of each scene;
    with ``exploration`` (``collector.exploration``) it also draws and scores samples around
    the candidates. Module-level and cheap, so :class:`MultiCandidateCollector` calls it in
    each worker."""
    from idol_rl.sensors import load_features

    explore = exploration_options(exploration) if exploration is not None else {}
    policy = PlannerCandidatePolicy(copy.deepcopy(planner), noise_std=noise_std, seed=seed, **explore)
    return CandidateCollector(load_scenes(train), policy, PDMScorer(version, traffic=traffic), features=load_features(train, sensors),
                              batch_size=batch_size, total_scenes=-1, shuffle=True, seed=seed, pdm_closed=pdm_closed)


def worker_collector(create, cfg: DictConfig) -> MultiCandidateCollector:
    """``collector.workers`` worker processes (``collector.backend`` local) or Ray actors (ray, on
    ``collector.ray.address`` with ``collector.ray.max_retries`` restarts), each running ``create()``."""
    backend = Backend.from_config(cfg, keys="collector.")
    if backend.name == "local":
        return MultiCandidateCollector(create, num_workers=backend.workers)
    return RayCandidateCollector(create, num_workers=backend.workers, address=backend.address, max_retries=backend.max_retries,
                                 config_keys=backend.keys)


def parameter_groups(planner: IDOLPlanner, cfg: DictConfig) -> list[dict]:
    """AdamW groups: the selection head at ``train.selection_lr``, the offset head at
    ``train.offset_lr``, the rest at ``train.lr``. A group at lr 0 is frozen (no gradient is
    computed for it). The new heads need a larger lr than the trunk: AdamW moves a weight by
    about lr per step, and the selection logit starts at zero."""
    rates = {"selection": float(cfg.selection_lr), "offset": float(cfg.offset_lr)}
    rest, heads = split_parameters(planner, {"selection": planner.selection, "offset": planner.planning.offset_head})
    groups = [("trunk", float(cfg.lr), rest), *((name, rates[name], params) for name, params in heads.items())]
    out = []
    for name, lr, params in groups:
        if lr < 0:
            raise ValueError(f"train.{'lr' if name == 'trunk' else name + '_lr'} must be >= 0, got {lr}")
        if lr == 0:
            for p in params:
                p.requires_grad_(False)
        else:
            out.append({"name": name, "params": params, "lr": lr})
    if not out:
        raise ValueError("train: every learning rate is 0, nothing would train")
    return out


@torch.no_grad()
def reference_outputs(planner: IDOLPlanner, scenes, features, batch_size: int) -> TensorDict:
    """The pretrained planner's offsets [N, K, 8, 3] and selection scores [N, K] on every scene
    (eval mode), computed once: the frozen copy the reference term (``loss.ref``) compares to."""
    planner.eval()
    rows = []
    for batch in scene_batches(scenes, features, batch_size, keys=planner.in_keys):
        out = planner(batch)
        rows.append(TensorDict({"offset": out.get(("plan", "offset")), "score": out.get(("plan", "score"))}, batch_size=batch.batch_size))
    return torch.cat(rows)


def _stochastic_modules(module: nn.Module) -> list[str]:
    """Names of the dropout layers (and attention dropout) of ``module`` that are active in train mode."""
    return [name for name, m in module.named_modules()
            if (isinstance(m, nn.Dropout) and m.p > 0) or (isinstance(m, nn.MultiheadAttention) and m.dropout > 0)]


class FrozenUpstream:
    """What the planner computes before its selection head, stored once per collector scene.

    When only the selection head trains (``train.lr`` and ``train.offset_lr`` 0, BatchNorm
    statistics frozen, no active dropout), every planner output upstream of that head is the
    same for a scene at every step: the candidates, the reward heads' probabilities, the fused
    score, the BEV prediction. A learner step then needs the selection head alone
    (:meth:`IDOLPlanner.select` on these stored outputs) instead of the whole planner, which
    makes a step about as cheap as the head (``train.reuse_frozen``). Same loss, up to float
    rounding: a stored row is computed in the batches of ``eval.batch_size`` scenes, not in
    the step's batch. The store holds, per scene, the selection head's inputs and the planner
    outputs the loss reads (``loss_fn.in_keys``) as the planner has them when its selection
    head runs (for idol_small about 70 KB a scene, e.g. 56 MB for 800 scenes), in memory.
    """

    def __init__(self, planner: IDOLPlanner, scenes, features, keys, *, batch_size: int, device: torch.device):
        self.keys = list(keys)
        rows = []
        seen: dict = {}
        hook = planner.selection.register_forward_pre_hook(
            lambda module, args: seen.update(work=args[0].select(*self.keys, strict=False).clone()))
        training = planner.training
        planner.train()
        freeze_batchnorm(planner)  # as the learner's steps run it
        try:
            with torch.no_grad():
                for batch in scene_batches(scenes, features, batch_size, keys=planner.in_keys):
                    planner(to_device(batch, device))
                    work = seen.pop("work")
                    missing = [k for k in self.keys if k not in work.keys(include_nested=True)]
                    if missing:
                        raise ValueError(f"train.reuse_frozen: the planner has not computed {missing} when its selection head runs")
                    n = batch.batch_size[0]  # entries shared by the batch ([1, ...]) are stored per scene
                    rows.append(TensorDict({k: work.get(k).expand(n, *work.get(k).shape[1:]).cpu() for k in self.keys}, batch_size=[n]))
        finally:
            hook.remove()
            planner.train(training)
        self.rows = torch.cat(rows)  # [N]

    @staticmethod
    def keys_for(planner: IDOLPlanner, loss_fn: IDOLLoss) -> list:
        """What a row stores: the selection head's in-keys and the loss's in-keys that the planner
        computes (under "plan" / "latent"), with the fused score; the selection's own outputs are
        recomputed at each step."""
        wanted = dict.fromkeys([*planner.selection.in_keys, SCORE_KEY, TRAJECTORY_KEY, *loss_fn.in_keys])
        return [k for k in wanted if isinstance(k, tuple) and k[0] in ("plan", "latent") and k not in (SELECTION_LOGIT_KEY, SELECTED_KEY)]

    @classmethod
    def refusal(cls, planner: IDOLPlanner, cfg: DictConfig, loss_fn: IDOLLoss) -> str | None:
        """Why the stored outputs would not be what the planner computes at a step; None when they would."""
        train = cfg.train
        if float(train.lr) > 0 or float(train.offset_lr) > 0:
            return "train.lr or train.offset_lr > 0: the planner upstream of the selection head trains"
        if planner.selection is None:
            return "the planner has no selection head (model.reward.score.selection 0)"
        if not bool(train.freeze_batchnorm) and any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in planner.modules()):
            return "train.freeze_batchnorm=false: the BatchNorm statistics move at every step"
        active = [n for n in _stochastic_modules(planner) if not n.startswith("selection.")]
        if active:
            return f"dropout is active upstream of the selection head ({active[0]}, ...)"
        late = {BEV_FUTURE_LOGITS_KEY, DECODED_FUTURE_INDEX_KEY}  # computed after the selection, from its score
        used = [k for k in loss_fn.in_keys if k in late]
        if used:
            return f"the loss reads {used}, which the planner computes after its selection head"
        return None

    def step_batch(self, planner: IDOLPlanner, batch: TensorDict) -> TensorDict:
        """The planner's output for a training batch (buffer rows joined with their scenes):
        the stored outputs of its scenes, the selection head run on them."""
        stored = to_device(self.rows[batch.get(INDEX_KEY).cpu()], batch.device)
        batch.update(stored)
        return planner.select(batch)


def weight_change(before: Mapping[str, torch.Tensor], planner: nn.Module) -> dict[str, float]:
    """Max and mean |w - w0| over the parameters (overall and per top-level part), and the max
    change of the BatchNorm running statistics (0 when they are frozen)."""
    params = dict(planner.named_parameters())
    out: dict[str, float] = {}
    parts: dict[str, list[torch.Tensor]] = {}
    for name, p in params.items():
        parts.setdefault(name.split(".")[0], []).append((p.detach() - before[name]).abs().flatten())
    every = torch.cat([d for ds in parts.values() for d in ds])
    out["max"], out["mean"] = float(every.max()), float(every.mean())
    for part, ds in sorted(parts.items()):
        flat = torch.cat(ds)
        out[f"{part}_max"], out[f"{part}_mean"] = float(flat.max()), float(flat.mean())
    stats = [(b - before[n]).abs().max() for n, b in planner.named_buffers() if n.endswith(("running_mean", "running_var"))]
    out["batchnorm_running_stats_max"] = float(torch.stack(stats).max()) if stats else 0.0
    return out


def finetune_split(cfg: DictConfig, pre_cfg: DictConfig, data: dict) -> dict:
    """The scenes the collector drives: the pretraining run's train split, or with
    ``data.train_scenes`` = N the first N scenes of the same world's train split (``data.seed``
    of the pretraining run; generated with its feature cache if missing). Scene i of a split
    is a pure function of (seed, split, i), so N >= the pretraining count is a superset of the
    scenes pretraining saw and never overlaps the test split. Reward fine-tuning needs no metric
    cache, only the online scorer, so it can drive more scenes than pretraining labelled."""
    n = cfg.data.train_scenes
    if n is None:
        return {}
    n = int(n)
    if n < 1:
        raise ValueError(f"data.train_scenes must be >= 1 (or null for the pretraining run's train split), got {n}")
    d = pre_cfg.data
    root = Path(d.root)
    split = prepare_split(pre_cfg.world, Split.TRAIN, n, int(d.seed), root, int(d.workers), bool(pre_cfg.progress))
    return {"train": split, "train_features": prepare_features(split, data["sensors"], int(d.workers), bool(pre_cfg.progress))}


def check_generated_splits(cfg: DictConfig, pre_cfg: DictConfig) -> None:
    """Refuse, before any work, fine-tuning splits that would be generated from the world of a
    pretraining run that read its splits from given datasets (``data.train_dataset`` /
    ``data.test_dataset``, e.g. NAVSIM scenes): more train scenes or val scenes of its world."""
    given = [given_dataset(pre_cfg.data, s) for s in (Split.TRAIN, Split.TEST)]
    if given[0] is not None and cfg.data.train_scenes is not None:
        raise ValueError(f"the pretraining run read its train split from data.train_dataset='{given[0]}': fine-tuning cannot "
                         f"generate more scenes of it; set data.train_scenes=null (its train split)")
    if any(g is not None for g in given) and int(cfg.eval.val_scenes) > 0:
        raise ValueError("the pretraining run read its splits from data.train_dataset / data.test_dataset: fine-tuning cannot "
                         "generate val scenes of that world; set eval.val_scenes=0")


def val_split(cfg: DictConfig, pre_cfg: DictConfig, sensors) -> dict:
    """The validation scenes (``eval.val_scenes`` = N): the first N of the pretraining world's
    val split (``data.seed`` of the pretraining run), generated with their feature cache if
    missing; {} when N is 0."""
    n = int(cfg.eval.val_scenes)
    if n == 0:
        return {}
    d = pre_cfg.data
    split = prepare_split(pre_cfg.world, Split.VAL, n, int(d.seed), Path(d.root), int(d.workers), bool(pre_cfg.progress))
    return {"val": split, "val_features": prepare_features(split, sensors, int(d.workers), bool(pre_cfg.progress))}


class Validation:
    """The val checks of a fine-tuning run: the scores per checked step and the weights of the
    best one (``keep: best_val``). Its state travels in the checkpoint, so a resumed run keeps
    the checks made before the interruption."""

    def __init__(self, scenes, features, scorer: PDMScorer, *, every: int, keep: str, batch_size: int):
        self.scenes, self.features, self.scorer = scenes, features, scorer
        self.every, self.keep, self.batch_size = int(every), str(keep), int(batch_size)
        self.history: list[dict] = []  # {"step": s, metric: value, ...} per check
        self.best_model: dict[str, torch.Tensor] | None = None

    @property
    def key(self) -> str:
        return self.scorer.aggregate_key

    def best(self) -> dict | None:
        """The check with the highest val score; the earliest of equal ones."""
        return max(self.history, key=lambda h: (h[self.key], -h["step"])) if self.history else None

    def due(self, step: int, steps: int) -> bool:
        return self.scenes is not None and (step % self.every == 0 or step == steps) and \
            not any(h["step"] == step for h in self.history)

    def check(self, planner: IDOLPlanner, step: int) -> dict:
        """Score the planner on the val scenes at this step, leaving every RNG and the
        planner's train / eval mode as they were."""
        rng, training = rng_state(), planner.training
        scores = chosen_scores(planner, self.scenes, self.features, self.scorer, int(self.scenes.shape[0]), self.batch_size)
        set_rng_state(rng)
        planner.train(training)
        row = {"step": int(step), **scores}
        self.history.append(row)
        if self.keep == "best_val" and self.best() is row:
            self.best_model = {k: v.detach().clone() for k, v in planner.state_dict().items()}
        return row

    def state_dict(self) -> dict:
        return {"history": list(self.history), "best_model": self.best_model}

    def load_state_dict(self, state: dict) -> None:
        self.history, self.best_model = list(state["history"]), state["best_model"]


def chosen_scores(planner: IDOLPlanner, scenes, features, scorer: PDMScorer, count: int, batch_size: int) -> dict[str, float]:
    """Mean sub-metrics and aggregate of the planner's chosen candidate on the first ``count``
    scenes of a split (``eval.train_scenes`` on the train split: did the selection improve where
    it was trained?; the val checks on the val split)."""
    count = min(int(count), int(scenes.shape[0]))
    return evaluate_agents(scenes[:count], features[:count], {"idol": planner_agent(planner)}, scorer, batch_size=batch_size)["idol"]


def finetune(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl finetune`` (configs/finetune.yaml)."""
    wall = time.perf_counter()
    if str(cfg.eval.keep) == "best_val" and int(cfg.eval.val_scenes) == 0:
        raise ValueError("eval.keep=best_val needs validation scenes: set eval.val_scenes >= 1")
    if str(cfg.collector.backend) == "ray" and int(cfg.collector.workers) < 1:
        raise ValueError(f"collector.backend=ray runs the collector in Ray actors: set collector.workers >= 1, got {cfg.collector.workers}")
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    source = load_checkpoint(cfg.checkpoint)
    pre_cfg = OmegaConf.create(source["config"])
    check_sim_metrics(cfg.loss, str(source["model_config"]["reward"]["metric_set"]))
    check_generated_splits(cfg, pre_cfg)
    device = resolve_device(cfg.device)
    cfg.device = str(device)  # config.json records the resolved device
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / CHECKPOINT
    # a resume is checked against the checkpoint's configuration before any work
    state = load_checkpoint(ckpt_path) if bool(cfg.resume) and ckpt_path.is_file() else None
    changes = check_resume(state.get("finetune_config"), cfg, run_dir, int(state["step"])) if state is not None else []
    if run_dir.exists() and not bool(cfg.resume) and any(run_dir.iterdir()):
        raise FileExistsError(f"run folder '{run_dir}' exists; pass resume=true to continue it or another run_dir=")
    run_dir.mkdir(parents=True, exist_ok=True)
    if state is None or changes:  # a plain resume keeps the configuration it started with
        dump_json(run_dir / "config.json", OmegaConf.to_container(cfg, resolve=True))
    seed_everything(int(cfg.seed))
    pre_cfg.progress = bool(cfg.progress)
    data = prepare_data(pre_cfg, build=False)  # the pretraining run's datasets and caches (same test split): never rebuilt
    data.update(finetune_split(cfg, pre_cfg, data))
    data.update(val_split(cfg, pre_cfg, data["sensors"]))
    version = str(pre_cfg.scorer_version)
    scorer = run_scorer(pre_cfg)
    test = load_scenes(data["test"])

    mode = str(cfg.reward_candidates)
    planner = planner_from_checkpoint(source, mode).to(device)
    agents = {PRETRAINED_AGENT: planner_agent(planner)}
    pretrained_mode = source["model_config"]["reward"]["eval_candidates"] or source["model_config"]["reward"]["candidates"]
    if mode != pretrained_mode:  # the switch alone changes what is selected: show both
        agents = {PRETRAINED_AGENT: planner_agent(planner_from_checkpoint(source, pretrained_mode).to(device)),
                  f"idol (pretrained, reward heads on {mode}s)": planner_agent(planner)}
    before = score_scenes(test, data["test_features"], agents, scorer, batch_size=int(cfg.eval.batch_size), candidates=True)
    train_scenes = load_scenes(data["train"])
    on_train = {}
    if int(cfg.eval.train_scenes) > 0:
        on_train["before"] = chosen_scores(planner, train_scenes, data["train_features"], scorer, int(cfg.eval.train_scenes),
                                                int(cfg.eval.batch_size))
    loss_fn = IDOLLoss.from_config(cfg.loss).to(device)
    needs_samples = "group_offset" in loss_fn.enabled_terms or (
        "group_selection" in loss_fn.enabled_terms and loss_fn.terms["group_selection"].reward != "candidate")
    if needs_samples and int(cfg.collector.exploration.samples) < 1:
        raise ValueError("loss.weights.group_offset > 0 (or loss.group_selection.reward on samples) needs exploration "
                         "samples: set collector.exploration.samples >= 1")
    steps = int(cfg.train.steps)
    opt, sched = make_optimizer(parameter_groups(planner, cfg.train), cfg.train, steps)
    initial = {name: p.detach().clone() for name, p in [*planner.named_parameters(), *planner.named_buffers()]}
    reference = None
    if "ref" in loss_fn.enabled_terms:  # the frozen pretrained planner's outputs on every train scene
        reference = reference_outputs(planner_from_checkpoint(source, mode), train_scenes, data["train_features"],
                                      int(cfg.eval.batch_size))
    # the collector's copy of the planner (in each worker), refreshed by update_policy_weights_
    create = partial(make_collector, data["train"], data["sensors"], on_cpu(planner), prepare_pdm_closed(data["train"], version),
                     version=version, traffic=scorer_traffic(pre_cfg), noise_std=float(cfg.collector.noise_std), batch_size=int(cfg.collector.batch_size),
                     seed=int(cfg.seed), exploration=OmegaConf.to_container(cfg.collector.exploration, resolve=True))
    timing = {"collect_s": 0.0, "model_s": 0.0}
    collector = worker_collector(create, cfg.collector) if int(cfg.collector.workers) > 0 else create()  # >= 0 (schema)
    rb = make_replay_buffer(OmegaConf.to_container(cfg.buffer, resolve=True), run_dir=run_dir)
    val = Validation(load_scenes(data["val"]) if "val" in data else None, data.get("val_features"), scorer,
                     every=int(cfg.eval.val_every), keep=str(cfg.eval.keep), batch_size=int(cfg.eval.batch_size))
    decay = float(cfg.train.ema_decay)
    # the averaged weights (train.ema_decay > 0): what the checks score and the run ends with
    ema = AveragedModel(planner, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True) if decay > 0 else None
    step = 0
    history = []  # per-step loss terms (losses.json: the report's curves whatever the logger), kept across resumes
    if state is not None:
        # a finished best_val run keeps its last weights apart from the kept ones ("model")
        step, history = restore_training(state, planner, opt, sched, resume_changes=bool(cfg.resume_changes),
                                         weights="last_model" if "last_model" in state else "model")
        collector.load_state_dict(state["collector"])
        rb.loads(run_dir / "buffer_state")
        set_rng_state(state["rng"])
        if "validation" in state:
            val.load_state_dict(state["validation"])
        if ema is not None:
            ema.load_state_dict(state["ema"], strict=True)
        print(f"resumed {ckpt_path} at step {step}", flush=True)
    upstream = None  # train.reuse_frozen: the frozen planner's outputs per scene (built after a resume's weights are loaded)
    if bool(cfg.train.reuse_frozen):
        why = FrozenUpstream.refusal(planner, cfg, loss_fn)
        if why is None:
            t = time.perf_counter()
            upstream = FrozenUpstream(planner, train_scenes, data["train_features"], FrozenUpstream.keys_for(planner, loss_fn),
                                      batch_size=int(cfg.eval.batch_size), device=device)
            size = sum(v.numel() * v.element_size() for v in upstream.rows.values(True, True)) / 2**20
            timing["reuse_frozen_s"] = time.perf_counter() - t
            print(f"train.reuse_frozen: the planner's outputs upstream of the selection head stored for {upstream.rows.shape[0]} "
                  f"scenes ({size:.0f} MB, {timing['reuse_frozen_s']:.0f} s); each step runs the selection head alone", flush=True)
        else:
            print(f"train.reuse_frozen: not used ({why}); each step runs the whole planner", flush=True)
    logger = make_logger(str(cfg.logger), run_dir, "finetune")
    collect_iter = iter(collector)
    metrics = planner.metrics
    log = StepLog(history, steps=steps, start=step, logger=logger, log_every=int(cfg.train.log_every), sched=sched,
                  progress=bool(cfg.progress), desc="finetune")
    prioritized = str(cfg.buffer.sampler) == "prioritized"

    def averaged() -> nn.Module:
        """The weights a check scores and the run ends with."""
        return planner if ema is None or int(ema.n_averaged) == 0 else ema.module

    def validate() -> None:
        if val.due(step, steps):
            row = val.check(averaged(), step)
            log_scalars(logger, {f"val/{k}": v for k, v in row.items() if k != "step"}, step)
            print(f"val step {step}: {val.key} {100 * row[val.key]:.1f}", flush=True)

    def checkpoint_state() -> dict:
        return {"model": planner.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "collector": collector.state_dict(), "rng": rng_state(), "step": step,
                "model_config": planner.config_dict(), "anchors": source["anchors"],
                "config": source["config"], "finetune_config": OmegaConf.to_container(cfg, resolve=True),
                "history": history, "validation": val.state_dict(),
                **({"ema": ema.state_dict()} if ema is not None else {})}

    try:
        validate()
        while step < steps:
            if step % int(cfg.collector.collect_every) == 0 or len(rb) < int(cfg.buffer.batch_size):
                t = time.perf_counter()
                rb.extend(next(collect_iter))
                timing["collect_s"] += time.perf_counter() - t
            t = time.perf_counter()
            sample = rb.sample()
            batch = gather(train_scenes, data["train_features"], sample, FEATURE_KEYS, SCENE_KEYS)
            if reference is not None:
                batch.set("reference", reference[batch.get(INDEX_KEY)])
            batch = to_device(batch, device)
            planner.train()
            if bool(cfg.train.freeze_batchnorm):
                freeze_batchnorm(planner)
            out = planner(batch) if upstream is None else upstream.step_batch(planner, batch)
            losses = loss_fn(out)
            total = optimizer_step(losses, opt, sched, planner.parameters(), grad_clip=float(cfg.train.grad_clip))
            if ema is not None:
                ema.update_parameters(planner)
            if prioritized:
                sample.set("td_error", reward_head_error(out, metrics).cpu())  # the buffer's priorities live on the CPU
                rb.update_tensordict_priority(sample)
            timing["model_s"] += time.perf_counter() - t
            step += 1
            if step % int(cfg.collector.update_every) == 0:
                collector.update_policy_weights_(planner)
            log.record(step, losses, total, batch.batch_size[0], scalars=lambda: {"buffer_rows": len(rb)})
            validate()
            if step % int(cfg.train.checkpoint_every) == 0 or step == steps:
                rb.dumps(run_dir / "buffer_state")
                save_checkpoint(run_dir, checkpoint_state())
    finally:
        log.close()
        collector.shutdown()
    dump_json(run_dir / "losses.json", history)
    kept = val.best() if val.keep == "best_val" else None
    if val.history:
        dump_json(run_dir / "val.json", {"split": str(data["val"]), "scenes": int(val.scenes.shape[0]), "metric": val.key,
                                         "keep": val.keep, "kept_step": int(kept["step"]) if kept else int(step),
                                         "ema_decay": decay, "checks": val.history})
    final = None  # the weights the run ends with, when they are not the live ones
    if kept is not None and int(kept["step"]) != step:
        final = val.best_model
        print(f"kept the weights of step {kept['step']} (val {val.key} {100 * kept[val.key]:.1f}; step {step}: "
              f"{100 * val.history[-1][val.key]:.1f})", flush=True)
    elif averaged() is not planner:
        final = averaged().state_dict()
    if final is not None:
        # the kept / averaged weights become the run's model; the live ones stay for a resume
        state = checkpoint_state()
        last = {k: v.detach().clone() for k, v in planner.state_dict().items()}
        planner.load_state_dict(final, strict=True)
        save_checkpoint(run_dir, {**state, "model": planner.state_dict(), "last_model": last})
    moved = weight_change(initial, planner)
    dump_json(run_dir / "weight_change.json", moved)
    log_scalars(logger, {f"weights/{k}": v for k, v in moved.items()}, step)
    print(f"weights moved: max |w - w0| {moved['max']:.3g}, mean {moved['mean']:.3g} (selection head max "
          f"{moved.get('selection_max', 0.0):.3g}, planning max {moved.get('planning_max', 0.0):.3g}); BatchNorm running "
          f"statistics max change {moved['batchnorm_running_stats_max']:.3g}", flush=True)
    if on_train:
        on_train["after"] = chosen_scores(planner, train_scenes, data["train_features"], scorer, int(cfg.eval.train_scenes),
                                               int(cfg.eval.batch_size))
        dump_json(run_dir / "train_split.json", on_train)
        print(f"train split, first {int(cfg.eval.train_scenes)} scenes (chosen candidate, values x 100): "
              + "; ".join(f"{m} {100 * on_train['before'][m]:.1f} -> {100 * on_train['after'][m]:.1f}" for m in on_train["before"]),
              flush=True)
    after = score_scenes(test, data["test_features"], {FINETUNED_AGENT: planner_agent(planner)}, scorer,
                         batch_size=int(cfg.eval.batch_size), candidates=True)
    priors, _ = label_priors(data["cache"], metrics, tau=float(cfg.loss.im.tau),
                             squared=bool(cfg.loss.im.squared))
    evaluation = diagnose(test, {**before, **after}, scorer, priors)
    log_scalars(logger, {f"eval/{k}": v for k, v in evaluation.scalars().items()}, step)
    title = f"PDMS before / after reward fine-tuning ({int(test.shape[0])} test scenes, {scorer_label(pre_cfg)}, values x 100)"
    evaluation.write(run_dir, title)
    # the gallery draws the pretrained planner's choice (as the "before" agent scored it) beside the fine-tuned one
    html = write_report_html(cfg.report, run_dir, evaluation, title, logger=logger, step=step, run_dir=run_dir, experiment="finetune",
                             scenes=test, features=data["test_features"], scorer=scorer, planner=on_cpu(planner), agent=FINETUNED_AGENT,
                             before_planner=planner_from_checkpoint(source, pretrained_mode), before_agent=PRETRAINED_AGENT,
                             batch_size=int(cfg.eval.batch_size))
    timing["report_html_s"] = 0.0 if html is None else html.seconds
    total_s = time.perf_counter() - wall
    dump_json(run_dir / "timing.json", {**timing, "total_s": total_s, "steps": steps, "device": str(device)})
    close_logger(logger)
    print(evaluation.markdown(title))
    print(f"wall time {total_s:.0f} s (collecting + scoring {timing['collect_s']:.0f} s, model {timing['model_s']:.0f} s, "
          f"report.html {timing['report_html_s']:.0f} s)")
    print(f"run folder: {run_dir}")
    return 0
