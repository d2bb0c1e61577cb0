"""``idol-rl pretrain``: imitation pretraining of the IDOL planner, end to end.

Pipeline (configs/pretrain.yaml; each stage reuses what an earlier run left in
``data.root``): generate the train and test splits of the world, k-means anchors over the
train experts, the metric cache of the anchors (PDMScorer labels, L_sim), the feature
caches at the model's sizes, then train with the combined objective (L_off, L_off-im,
L_im, L_sim, L_map) on rows of a replay buffer filled from the metric cache (features
gathered from the memory-mapped cache by scene index), and evaluate on the test split
against constant velocity, the ego-status MLP, PDM-Closed and the human log.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from idol_rl.collectors import make_replay_buffer
from idol_rl.collectors.metric_cache import META as CACHE_META
from idol_rl.collectors.metric_cache import build_metric_cache, cache_outdated, default_cache_dir, load_metric_cache
from idol_rl.data import load_scenes
from idol_rl.data.anchors import build_anchors, load_anchors, save_anchors
from idol_rl.data.dataset import folder_lock
from idol_rl.data.keys import NUM_BEV_CLASSES, Split
from idol_rl.device import on_cpu, resolve_device, to_device
from idol_rl.evaluation import (
    PDM_CLOSED,
    EgoStatusMLP,
    Evaluation,
    constant_velocity,
    diagnose,
    human_log,
    planner_agent,
    score_scenes,
    train_ego_mlp,
)
from idol_rl.modules import IDOLPlanner
from idol_rl.objectives import IDOLLoss
from idol_rl.objectives.common import flat_distance
from idol_rl.trainers.common import (
    CHECKPOINT,
    SPLIT_KEYS,
    Distributed,
    check_given_dataset,
    check_resume,
    check_sim_metrics,
    close_logger,
    dump_json,
    gather,
    given_dataset,
    load_checkpoint,
    log_scalars,
    make_logger,
    make_optimizer,
    prepare_features,
    prepare_split,
    rng_state,
    run_scorer,
    run_split,
    save_checkpoint,
    scorer_label,
    scorer_traffic,
    seed_everything,
    sensor_overrides,
    set_rng_state,
    split_parameters,
    write_report_html,
)
from idol_rl.trainers.loop import StepLog, optimizer_step, restore_training
from idol_rl.trainers.reward_stage import train_reward_stage

#: the loss terms whose gradient reaches the selection head (they read the fused score it adds to)
SELECTION_TERMS = ("policy", "group_selection")
FEATURE_KEYS = (("obs", "camera"), ("obs", "lidar"), ("target", "bev_semantic"), ("target", "bev_semantic_future"))
SCENE_KEYS = (("obs", "ego_status"),)
#: the planner's name in the evaluation tables
PLANNER_AGENT = "idol (ours)"


def prepare_data(cfg: DictConfig, *, build: bool = True) -> dict:
    """Datasets, anchors, metric cache and feature caches of a run (built or reused).

    With ``build=False`` (``idol-rl eval`` and ``finetune``, which read what the pretraining
    run left) nothing is built: a missing part is a FileNotFoundError naming it and the
    ``data.root`` it was looked for under."""
    from idol_rl.sensors.features import configured_sensors

    root = Path(cfg.data.root)
    d = cfg.data
    k = int(cfg.model.num_anchors)
    version = str(cfg.scorer_version)
    parts = _data_parts(cfg)
    if not build:
        for part in parts:
            if not part.exists():
                where = f" (relative, so resolved against the current directory '{Path.cwd()}')" if not root.is_absolute() else ""
                raise FileNotFoundError(f"'{part}' is missing: this command reads the pretraining run's data and builds none; "
                                        f"data.root is '{root}'{where}")
    root.mkdir(parents=True, exist_ok=True)
    train, test = (
        check_given_dataset(d, split) if given_dataset(d, split) is not None
        else prepare_split(cfg.world, split, int(d[SPLIT_KEYS[split][1]]), int(d.seed), root, int(d.workers), bool(cfg.progress))
        for split in (Split.TRAIN, Split.TEST))
    anchor_file, cache_dir = parts[2], parts[3]
    prepare_anchors(train, anchor_file, k, int(d.seed))
    with folder_lock(cache_dir):  # another run building it finishes first; this one then reuses it
        why = cache_outdated(cache_dir) if (cache_dir / CACHE_META).is_file() else None
        stale = why is not None
        if stale:  # older scorer rules or an older layout (an idol-rl cache: build_metric_cache replaces only its own folders)
            print(f"metric cache '{cache_dir}' {why}: rebuilding it", flush=True)
        if stale or not cache_dir.is_dir():
            build_metric_cache(train, anchor_file, version=version, batch_size=int(d.cache_batch_size), progress=False,
                               overwrite=stale, traffic=scorer_traffic(cfg))
    sensors = configured_sensors(sensor_overrides(OmegaConf.to_container(cfg.model)))
    return {
        "train": train, "test": test, "anchor_file": anchor_file, "anchors": load_anchors(anchor_file, k), "sensors": sensors,
        "cache": load_metric_cache(cache_dir, traffic=scorer_traffic(cfg)),
        "train_features": prepare_features(train, sensors, int(d.workers), bool(cfg.progress)),
        "test_features": prepare_features(test, sensors, int(d.workers), bool(cfg.progress)),
    }


def prepare_anchors(train: Path, anchor_file: Path, k: int, seed: int) -> Path:
    """The train split's anchor vocabulary, built once: runs started together wait on its lock,
    one builds it and the others find its file (without the lock the second refused to
    overwrite the first's file)."""
    with folder_lock(anchor_file):
        if not anchor_file.is_file():
            anchors, manifest = build_anchors(train, k, seed=seed)
            save_anchors(anchor_file, anchors, manifest)
    return anchor_file


def _data_parts(cfg: DictConfig) -> list[Path]:
    """The folders and files :func:`prepare_data` builds, in build order."""
    from idol_rl.sensors.features import features_path

    d = cfg.data
    train, test = (run_split(d, cfg.world.name, s) for s in (Split.TRAIN, Split.TEST))
    anchor_file = train / f"anchors_k{int(cfg.model.num_anchors)}_seed{int(d.seed)}.pt"
    return [train, test, anchor_file, default_cache_dir(train, anchor_file, str(cfg.scorer_version), scorer_traffic(cfg)),
            features_path(train),
            features_path(test)]


def build_planner(cfg: DictConfig, anchors: torch.Tensor) -> IDOLPlanner:
    return IDOLPlanner.from_config(OmegaConf.to_container(cfg.model, resolve=True), anchors=anchors)


def label_priors(rows: TensorDict, metrics, *, tau: float, squared: bool) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Per-anchor means over the training scenes of the metric-cache labels ({m: [K]}) and of the
    imitation target softmax_k(-d_k / tau) ([K]; d = 24-D distance of anchor k to the expert)."""
    valid = rows["candidates", "label_valid"].float()  # [N, K]
    count = valid.sum(0).clamp_min(1.0)
    means = {m: (rows["candidates", m] * valid).sum(0) / count for m in metrics}
    d = flat_distance(rows["candidates", "trajectory"], rows["expert", "trajectory"][:, None], squared=squared)  # [N, K]
    return means, torch.softmax(-d / tau, dim=-1).mean(0)


def init_heads(planner: IDOLPlanner, rows: TensorDict, cfg: DictConfig, features=None, ego_status: torch.Tensor | None = None) -> None:
    """Head initialisation from the metric cache (configs/pretrain.yaml ``init``).

    Why: AdamW moves each parameter by about lr per step, so at the paper's lr 2e-4 a 300-step
    run moves no weight by more than ~0.06. From the default initialisation the reward heads
    spend that budget learning the labels' means (NC ~0.87 is a logit of ~1.9) and stay flat
    across anchors, the imitation softmax stays near uniform, and the random initial offsets
    move every candidate off its anchor (candidates score worse than the raw anchors).
    ``anchor_prior``: every head starts at the per-anchor prior of its labels (logit of the
    mean metric label, log of the mean imitation target), so training only has to learn
    the scene-dependent part and an untrained planner picks the on-average best anchor, not
    an off-road one. ``zero_output``: the heads' last layers start at zero (the prior is the
    whole initial score). ``zero_offsets``: the offset head's last layer starts at zero, so
    candidates start at the anchors the metric cache scored. ``evidence_prior`` (semantic path
    features; ``features``: the train split's feature cache, ``ego_status`` its scenes' ego
    status for ``model.reward.path_tracking``): :func:`fit_evidence_prior`.
    """
    init = cfg.init
    if bool(init.anchor_prior):
        im = cfg.loss.im
        means, imitation = label_priors(rows, planner.metrics, tau=float(im.tau), squared=bool(im.squared))
        planner.reward.init_prior(means, imitation, zero_output=bool(init.zero_output))
    elif bool(init.zero_output):
        raise ValueError("init.zero_output=true needs init.anchor_prior=true (zero heads without a prior score every anchor alike)")
    if bool(init.evidence_prior) and bool(init.anchor_prior):  # it refits the anchor prior: nothing to refit without one
        if planner.config.reward.path_features != "semantic":
            raise ValueError("init.evidence_prior=true needs model.reward.path_features=semantic (the evidence it fits); "
                             "set one of them, e.g. init.evidence_prior=false for model=idol_paper")
        if features is None:
            raise ValueError("init.evidence_prior=true needs the train split's feature cache (its BEV targets)")
        fit_evidence_prior(planner, rows, features, ego_status=ego_status)
    if bool(init.zero_offsets):
        with torch.no_grad():
            torch.nn.init.zeros_(planner.planning.offset_head[-1].weight)
            torch.nn.init.zeros_(planner.planning.offset_head[-1].bias)


@torch.no_grad()
def target_path_evidence(planner: IDOLPlanner, features, batch_size: int = 32, ego_status: torch.Tensor | None = None) -> torch.Tensor:
    """[N, K, E] the path evidence of every anchor on every training scene, read from the
    scene's BEV semantic *target* (a one-hot map where the planner will read its prediction)
    along the path the planner reads (with ``model.reward.path_tracking`` the tracked one,
    which needs the scenes' ``ego_status`` [N, 8])."""
    net = planner.reward.path_net
    target = features["target", "bev_semantic"]
    n = int(target.shape[0])
    if net.track and (ego_status is None or tuple(ego_status.shape) != (n, 8)):
        got = None if ego_status is None else list(ego_status.shape)
        raise ValueError(f"target_path_evidence: model.reward.path_tracking reads the tracked path, which needs the train "
                         f"scenes' obs.ego_status [{n}, 8], got {got}")
    anchors = planner.anchors[None]  # [1, K, 8, 3]
    out = []
    for start in range(0, n, batch_size):
        cls = target[start : start + batch_size].as_subclass(torch.Tensor).long().clamp_min(0)  # [b, H, W]
        onehot = torch.nn.functional.one_hot(cls, NUM_BEV_CLASSES).permute(0, 3, 1, 2).float()  # [b, C, H, W]
        status = None if ego_status is None else ego_status[start : start + batch_size].as_subclass(torch.Tensor).float()
        out.append(net.read_path(torch.log(onehot.clamp_min(1e-6)), anchors, status)[-1])  # [b, K, E]
    return torch.cat(out)


def fit_evidence_prior(planner: IDOLPlanner, rows: TensorDict, features, *, ridge: float = 1e-3, iterations: int = 200,
                       ego_status: torch.Tensor | None = None) -> dict:
    """Refit every metric head's per-anchor prior jointly with the weights of its path-evidence
    read-out (empirical Bayes, as the anchor prior itself).

    Why: the per-anchor prior alone says an anchor that turns is off the road on most training
    scenes, and a few hundred steps at the paper's lr cannot move a head's logit by the ~4 it
    needs where such an anchor is on the road (measured: the DAC head's within-scene AUC stays
    at the prior's, and a linear probe on the heads' features predicts DAC no better than the
    prior, while the off-road evidence under the ego box ranks DAC within curved scenes with AUC
    0.98). So for each metric m the logistic model ``label_mk ~ sigmoid(b_mk + w_m . e_k)`` is
    fitted on the training scenes' metric-cache labels, with ``e_k`` the evidence of anchor k
    read from the scene's BEV *target* (training data only); the planner starts with ``b_mk``
    as its per-anchor prior and ``w_m`` as its evidence read-out, and at test time reads the
    evidence from its own BEV prediction. A small ridge keeps ``b`` near the plain prior.
    Returns {metric: {"weight": [E], "bias_shift_mean": float}} for the logs."""
    evidence = target_path_evidence(planner, features, ego_status=ego_status)  # [N, K, E]
    valid = rows["candidates", "label_valid"].float()
    reward = planner.reward
    report = {}
    for i, m in enumerate(planner.metrics):
        labels = rows["candidates", m].float()  # [N, K]
        prior = reward.anchor_prior[1 + i].detach().clone()  # [K]
        w, b = _fit_prior_and_readout(evidence, labels, valid, prior, ridge=ridge, iterations=iterations)
        with torch.no_grad():
            reward.anchor_prior[1 + i] = b
            reward.evidence_heads.weight[i] = w
            reward.evidence_heads.bias[i] = 0.0
        report[m] = {"weight": [round(float(v), 3) for v in w], "bias_shift_mean": float((b - prior).mean())}
    return report


def _fit_prior_and_readout(evidence: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, prior: torch.Tensor, *,
                           ridge: float, iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
    """L-BFGS fit of ``labels [N, K] ~ sigmoid(b [K] + evidence [N, K, E] @ w [E])`` over the
    valid labels, ``b`` starting at (and held near, by ``ridge``) ``prior``; returns (w, b)."""
    w = torch.zeros(evidence.shape[-1], requires_grad=True)
    b = prior.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([w, b], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        bce = torch.nn.functional.binary_cross_entropy_with_logits(b + evidence @ w, labels, reduction="none")
        loss = (bce * valid).sum() / valid.sum().clamp_min(1.0) + ridge * ((b - prior) ** 2).mean()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach(), b.detach()


def reward_lr_groups(planner: IDOLPlanner, train: DictConfig) -> list[dict]:
    """AdamW groups: the reward model (heads, their features and per-anchor priors) at
    ``train.reward_lr`` (null: ``train.lr``), the planning decoder (offsets and the offset
    imitation head) at ``train.planning_lr`` (null: ``train.lr``), everything else at
    ``train.lr``.

    Why groups of their own: AdamW moves each weight by about lr per step, so in a few hundred
    steps at the paper's lr no weight moves by more than ~lr x steps. The per-anchor priors
    are close to right on most scenes; what the heads have to learn is the scene-dependent
    deviation from them (a few logits where a turning anchor is on the road), which at that
    budget they cannot reach while the perception trunk would be disturbed by a larger lr.
    The offset head starts at zero (``init.zero_offsets``) and has to reach offsets of metres."""
    lr = float(train.lr)
    rest, parts = split_parameters(planner, {"reward_lr": planner.reward, "planning_lr": planner.planning})
    groups = [{"params": rest, "lr": lr}]
    for name, params in parts.items():
        value = train.get(name)
        group_lr = lr if value is None else float(value)
        if group_lr <= 0:
            raise ValueError(f"train.{name} must be positive (or null for train.lr), got {value}")
        groups.append({"params": params, "lr": group_lr})
    return groups


def evaluate(cfg: DictConfig, planner: IDOLPlanner, data: dict, *, with_baselines: bool = True) -> Evaluation:
    """PDMS (and sub-metrics) on the test split: the planner and, optionally, the baselines;
    with the planner's reward-learning diagnostics (every candidate scored, heads against the
    per-anchor prior of the metric cache) and the per-family and per-scene figures."""
    mlp = fit_ego_mlp(cfg, load_scenes(data["train"])) if with_baselines else None
    scores = score_scenes(load_scenes(data["test"]), data["test_features"], evaluation_agents(planner, mlp), run_scorer(cfg),
                          batch_size=int(cfg.eval.batch_size), candidates=True)
    return evaluation_report(cfg, planner.metrics, data, scores)


def fit_ego_mlp(cfg: DictConfig, train_scenes) -> EgoStatusMLP:
    """The ego-status MLP baseline fitted on the train split (``eval.ego_mlp_steps``, the run's seed)."""
    return train_ego_mlp(train_scenes["obs", "ego_status"].clone(), train_scenes["expert", "trajectory"].clone(),
                         steps=int(cfg.eval.ego_mlp_steps), seed=int(cfg.seed))


def evaluation_agents(planner: IDOLPlanner, mlp: EgoStatusMLP | None = None) -> dict:
    """The agents an evaluation scores, in report order: the planner, then (with the fitted
    ego-status ``mlp``) the baselines."""
    agents = {PLANNER_AGENT: planner_agent(planner)}
    if mlp is not None:
        agents.update({"constant velocity": constant_velocity, "ego-status MLP": lambda b: mlp(b).detach(),
                       "PDM-Closed (privileged)": PDM_CLOSED, "human log": human_log})
    return agents


def evaluation_report(cfg: DictConfig, metrics, data: dict, scores: dict) -> Evaluation:
    """The evaluation of the test split's per-scene ``scores`` (agent -> TensorDict [N] of
    :func:`score_scenes`, the planner's with candidates): its heads (``metrics``) against the
    per-anchor prior of the train split's metric cache (its rows)."""
    priors, _ = label_priors(data["cache"], metrics, tau=float(cfg.loss.im.tau), squared=bool(cfg.loss.im.squared))
    return diagnose(load_scenes(data["test"]), scores, run_scorer(cfg), priors)


def pretrain(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl pretrain`` (configs/pretrain.yaml)."""
    wall = time.perf_counter()
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / CHECKPOINT
    if str(cfg.model.reward.metric_set) != str(cfg.scorer_version):
        raise ValueError(f"scorer_version={cfg.scorer_version} but model.reward.metric_set={cfg.model.reward.metric_set}: they must agree")
    check_sim_metrics(cfg.loss, str(cfg.model.reward.metric_set))
    device = resolve_device(cfg.device)
    cfg.device = str(device)  # the resolved device (cuda:LOCAL_RANK under torchrun) is what config.json records
    ddp = Distributed(device)
    try:
        return _pretrain(cfg, run_dir, ckpt_path, ddp, wall)
    finally:
        ddp.close()


def _pretrain(cfg: DictConfig, run_dir: Path, ckpt_path: Path, ddp: Distributed, wall: float) -> int:
    # stored absolute in config.json and the checkpoint: eval / finetune from any directory find the same data
    cfg.data.root = str(Path(cfg.data.root).resolve())
    # a resume is checked against the checkpoint's configuration before any work
    state = load_checkpoint(ckpt_path) if bool(cfg.resume) and ckpt_path.is_file() else None
    changes = check_resume(state.get("config"), cfg, run_dir, int(state["step"]), record=ddp.main) if state is not None else []
    if ddp.main and run_dir.exists() and not bool(cfg.resume) and any(run_dir.iterdir()):
        raise FileExistsError(f"run folder '{run_dir}' exists; pass resume=true to continue it or another run_dir=")
    t0 = time.perf_counter()
    if ddp.main:
        prepare_data(cfg)  # rank 0 builds what is missing; the others then only load
    ddp.barrier()
    data = prepare_data(cfg)
    prep_s = time.perf_counter() - t0
    if ddp.main:
        print(f"data ready in {prep_s:.1f} s: train {data['train']}, test {data['test']}", flush=True)
        # the run folder appears once the data is ready: a run that failed before leaves nothing blocking a retry
        run_dir.mkdir(parents=True, exist_ok=True)
        if state is None or changes:  # a plain resume keeps the configuration it started with
            dump_json(run_dir / "config.json", OmegaConf.to_container(cfg, resolve=True))

    seed_everything(int(cfg.seed))  # the same initial weights on every rank
    planner = build_planner(cfg, data["anchors"])
    if planner.selection is not None and not any(float(cfg.loss.weights.get(t, 0.0)) for t in SELECTION_TERMS):
        planner.selection.requires_grad_(False)  # no term trains it: it stays at zero output, which the planner then skips
    train_scenes = load_scenes(data["train"])
    rows = data["cache"]  # the metric cache's rows (the collector's, anchor vocabulary policy): what the buffer holds
    # the same on every rank (same rows)
    init_heads(planner, rows, cfg, data["train_features"], ego_status=train_scenes["obs", "ego_status"].as_subclass(torch.Tensor))
    device = torch.device(cfg.device)
    planner.to(device)  # initialised on the CPU (the same weights on every device), trained on the run's device
    loss_fn = IDOLLoss.from_config(cfg.loss).to(device)
    steps = int(cfg.train.steps)
    opt, sched = make_optimizer(reward_lr_groups(planner, cfg.train), cfg.train, steps)
    buffer_cfg = OmegaConf.to_container(cfg.buffer, resolve=True)
    # the pretraining buffer holds exactly the metric-cache rows of the train split
    buffer_cfg["capacity"] = int(rows.shape[0])
    if ddp.world > 1 and buffer_cfg["storage"] == "memmap":
        buffer_cfg["dir"] = str(run_dir / f"buffer_rank{ddp.rank}")
    rb = make_replay_buffer(buffer_cfg, run_dir=run_dir)
    rb.extend(rows)
    ddp.broadcast_parameters(planner)
    torch.manual_seed(int(cfg.seed) + 7919 * ddp.rank)  # each rank samples its own batches (buffer shard by rank)
    step = 0
    stage_done = False  # the reward stage (after the end-to-end steps) has run
    history = []  # per-step loss terms, kept whole across resumes (in the checkpoint)
    if state is not None:
        step, history = restore_training(state, planner, opt, sched, resume_changes=bool(cfg.resume_changes))
        rb.loads(run_dir / "buffer_state")
        set_rng_state(state["rng"])
        if ddp.world > 1:
            torch.manual_seed(int(cfg.seed) + 7919 * ddp.rank + step)
        stage_done = bool(state.get("reward_stage_done", False))
        print(f"resumed {ckpt_path} at step {step}", flush=True)
    logger = make_logger(str(cfg.logger), run_dir, "pretrain") if ddp.main else None

    def checkpoint() -> None:
        if not ddp.main:
            return
        rb.dumps(run_dir / "buffer_state")
        save_checkpoint(run_dir, {"model": planner.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                  "rng": rng_state(), "step": step, "reward_stage_done": stage_done, "model_config": planner.config_dict(),
                                  "anchors": data["anchors"], "config": OmegaConf.to_container(cfg, resolve=True),
                                  "history": history})

    planner.train()
    train_s = time.perf_counter()
    log = StepLog(history, steps=steps, start=step, logger=logger, log_every=int(cfg.train.log_every), sched=sched,
                  progress=bool(cfg.progress) and ddp.main, desc="pretrain")
    while step < steps:
        sample = rb.sample()
        batch = to_device(gather(train_scenes, data["train_features"], sample, FEATURE_KEYS, SCENE_KEYS), device)
        losses = loss_fn(planner(batch))
        total = optimizer_step(losses, opt, sched, planner.parameters(), grad_clip=float(cfg.train.grad_clip),
                               reduce_gradients=lambda: ddp.average_gradients(planner))
        step += 1
        log.record(step, losses, total, batch.batch_size[0])
        if step % int(cfg.train.checkpoint_every) == 0 or step == steps:
            checkpoint()
    log.close()
    train_s = time.perf_counter() - train_s
    # the reward model alone on the frozen trunk. Every rank runs it on the same data with the same
    # seed; BatchNorm running statistics differ by rank (each saw its own batches), so every rank
    # first takes rank 0's (the model rank 0 evaluates and saves), which makes the stage's inputs equal
    stage_s = time.perf_counter()
    if not stage_done and int(cfg.reward_stage.steps) != 0:  # off by default (steps 0): nothing to run or save
        ddp.broadcast_parameters(planner)
        stage_history = train_reward_stage(planner, train_scenes, data["train_features"], rows, cfg, seed=int(cfg.seed),
                                           progress=bool(cfg.progress) and ddp.main)
        stage_done = True
        checkpoint()
        if ddp.main:
            dump_json(run_dir / "reward_stage.json", stage_history)
    stage_s = time.perf_counter() - stage_s
    replicas_equal = ddp.replicas_equal(planner)
    if not ddp.main:
        return 0
    dump_json(run_dir / "losses.json", history)
    t1 = time.perf_counter()
    evaluation = evaluate(cfg, planner, data, with_baselines=bool(cfg.eval.baselines))
    eval_s = time.perf_counter() - t1
    log_scalars(logger, {f"eval/{k}": v for k, v in evaluation.scalars().items()}, step)
    n_test = int(cfg.data.test_scenes)
    title = f"PDMS on the {cfg.world.name} test split ({n_test} scenes, {scorer_label(cfg)}, values x 100)"
    evaluation.write(run_dir, title)
    html = write_report_html(cfg.report, run_dir, evaluation, title, logger=logger, step=step, run_dir=run_dir, experiment="pretrain",
                             scenes=load_scenes(data["test"]), features=data["test_features"], scorer=run_scorer(cfg),
                             planner=on_cpu(planner), agent=PLANNER_AGENT, batch_size=int(cfg.eval.batch_size))
    report_s = 0.0 if html is None else html.seconds
    total_s = time.perf_counter() - wall
    dump_json(run_dir / "timing.json", {"data_s": prep_s, "train_s": train_s, "reward_stage_s": stage_s, "eval_s": eval_s,
                                        "report_html_s": report_s, "total_s": total_s, "steps": steps,
                                        "batch_size": int(cfg.buffer.batch_size), "world_size": ddp.world, "device": str(device),
                                        "replicas_equal": replicas_equal})
    close_logger(logger)
    print(evaluation.markdown(title))
    print(f"wall time {total_s:.0f} s (data {prep_s:.0f} s, training {train_s:.0f} s, reward stage {stage_s:.0f} s, "
          f"evaluation {eval_s:.0f} s, report.html {report_s:.0f} s)")
    print(f"run folder: {run_dir}")
    return 0
