"""``idol-rl finetune checkpoint=RUN``: reward fine-tuning of a pretrained planner.

The collector (in the training process, or ``collector.workers`` processes: a
:class:`MultiCandidateCollector`) runs a copy of the current planner over the train split
(its own candidates anchor + offset, optionally perturbed), scores them online with
:class:`PDMScorer` against the PDM-Closed trajectory of each scene (computed once, kept next
to the dataset), and writes the scored rows to the replay buffer; the learner samples the
buffer and trains with L_sim against the online labels of the planner's own candidates, the
optional selection-policy term and L_off with the best-scoring candidate as the winner
(configs/finetune.yaml), and pushes its weights to the collector every
``collector.update_every`` steps through ``update_policy_weights_``. PDMS on the same test
split is reported before and after.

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
(``match_atol: null``).
"""

from __future__ import annotations

import copy
import time
from functools import partial
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from idol_rl.collectors import (
    CandidateCollector,
    MultiCandidateCollector,
    PlannerCandidatePolicy,
    make_replay_buffer,
    reward_head_error,
)
from idol_rl.data import load_scenes
from idol_rl.evaluation import evaluate_agents, format_table, planner_agent, write_report
from idol_rl.modules import IDOLPlanner
from idol_rl.objectives import IDOLLoss, total_loss
from idol_rl.sim import PDMScorer
from idol_rl.trainers.common import (
    CHECKPOINT,
    Throughput,
    close_logger,
    dump_json,
    gather,
    load_checkpoint,
    log_scalars,
    make_logger,
    make_optimizer,
    prepare_pdm_closed,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
)
from idol_rl.trainers.pretrain import FEATURE_KEYS, SCENE_KEYS, prepare_data


def planner_from_checkpoint(state: dict, reward_candidates: str) -> IDOLPlanner:
    """The checkpoint's planner (strict load) with the given reward candidates."""
    model_cfg = copy.deepcopy(state["model_config"])
    model_cfg["reward"]["candidates"] = reward_candidates
    model_cfg["reward"]["eval_candidates"] = reward_candidates
    planner = IDOLPlanner.from_config(model_cfg, anchors=state["anchors"])
    planner.load_state_dict(state["model"], strict=True)
    return planner


def make_collector(train: Path, sensors, planner: IDOLPlanner, pdm_closed: torch.Tensor, *, version: str, noise_std: float,
                   batch_size: int, seed: int) -> CandidateCollector:
    """The fine-tuning collector: a copy of the planner over the memory-mapped train split and
    its feature cache, scored by PDMScorer against the precomputed PDM-Closed of each scene.
    Module-level and cheap, so :class:`MultiCandidateCollector` calls it in each worker."""
    from idol_rl.sensors import load_features

    policy = PlannerCandidatePolicy(copy.deepcopy(planner), noise_std=noise_std, seed=seed)
    return CandidateCollector(load_scenes(train), policy, PDMScorer(version), features=load_features(train, sensors),
                              batch_size=batch_size, total_scenes=-1, shuffle=True, seed=seed, pdm_closed=pdm_closed)


def finetune(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl finetune`` (configs/finetune.yaml)."""
    wall = time.perf_counter()
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    source = load_checkpoint(cfg.checkpoint)
    pre_cfg = OmegaConf.create(source["config"])
    run_dir = Path(cfg.run_dir)
    if run_dir.exists() and not bool(cfg.resume) and any(run_dir.iterdir()):
        raise FileExistsError(f"run folder '{run_dir}' exists; pass resume=true to continue it or another run_dir=")
    run_dir.mkdir(parents=True, exist_ok=True)
    dump_json(run_dir / "config.json", OmegaConf.to_container(cfg, resolve=True))
    seed_everything(int(cfg.seed))
    pre_cfg.progress = bool(cfg.progress)
    data = prepare_data(pre_cfg)  # the pretraining run's datasets and caches (same test split)
    version = str(pre_cfg.scorer_version)
    scorer = PDMScorer(version)
    test = load_scenes(data["test"])

    mode = str(cfg.reward_candidates)
    planner = planner_from_checkpoint(source, mode)
    agents = {"idol (pretrained)": planner_agent(planner)}
    pretrained_mode = source["model_config"]["reward"]["eval_candidates"] or source["model_config"]["reward"]["candidates"]
    if mode != pretrained_mode:  # the switch alone changes what is selected: show both
        agents = {"idol (pretrained)": planner_agent(planner_from_checkpoint(source, pretrained_mode)),
                  f"idol (pretrained, reward heads on {mode}s)": planner_agent(planner)}
    before = evaluate_agents(test, data["test_features"], agents, scorer, batch_size=int(cfg.eval.batch_size))
    loss_fn = IDOLLoss.from_config(cfg.loss)
    steps = int(cfg.train.steps)
    opt, sched = make_optimizer(planner, cfg.train, steps)
    train_scenes = load_scenes(data["train"])
    # the collector's copy of the planner (in each worker), refreshed by update_policy_weights_
    create = partial(make_collector, data["train"], data["sensors"], planner, prepare_pdm_closed(data["train"], version),
                     version=version, noise_std=float(cfg.collector.noise_std), batch_size=int(cfg.collector.batch_size),
                     seed=int(cfg.seed))
    workers = int(cfg.collector.workers)
    if workers < 0:
        raise ValueError(f"collector.workers must be >= 0, got {workers}")
    collector = MultiCandidateCollector(create, num_workers=workers) if workers > 0 else create()
    rb = make_replay_buffer(OmegaConf.to_container(cfg.buffer, resolve=True), run_dir=run_dir)
    step = 0
    ckpt_path = run_dir / CHECKPOINT
    if bool(cfg.resume) and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path)
        planner.load_state_dict(state["model"], strict=True)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        collector.load_state_dict(state["collector"])
        rb.loads(run_dir / "buffer_state")
        set_rng_state(state["rng"])
        step = int(state["step"])
        print(f"resumed {ckpt_path} at step {step}", flush=True)
    logger = make_logger(str(cfg.logger), run_dir, "finetune")
    collect_iter = iter(collector)
    metrics = planner.metrics
    timing = {"collect_s": 0.0, "model_s": 0.0}
    meter = Throughput()
    bar = tqdm(total=steps, initial=step, disable=not bool(cfg.progress), desc="finetune")
    running: dict[str, float] = {}
    prioritized = str(cfg.buffer.sampler) == "prioritized"
    try:
        while step < steps:
            if step % int(cfg.collector.collect_every) == 0 or len(rb) < int(cfg.buffer.batch_size):
                t = time.perf_counter()
                rb.extend(next(collect_iter))
                timing["collect_s"] += time.perf_counter() - t
            t = time.perf_counter()
            sample = rb.sample()
            batch = gather(train_scenes, data["train_features"], sample, FEATURE_KEYS, SCENE_KEYS)
            planner.train()
            out = planner(batch)
            losses = loss_fn(out)
            total = total_loss(losses)
            opt.zero_grad(set_to_none=True)
            total.backward()
            if float(cfg.train.grad_clip) > 0:
                torch.nn.utils.clip_grad_norm_(planner.parameters(), float(cfg.train.grad_clip))
            opt.step()
            sched.step()
            if prioritized:
                sample.set("td_error", reward_head_error(out, metrics))
                rb.update_tensordict_priority(sample)
            timing["model_s"] += time.perf_counter() - t
            step += 1
            meter.add(batch.batch_size[0])
            if step % int(cfg.collector.update_every) == 0:
                collector.update_policy_weights_(planner)
            terms = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")}
            terms["loss_total"] = float(total.detach())
            for k, v in terms.items():
                running[k] = v if k not in running else 0.9 * running[k] + 0.1 * v
            bar.update()
            bar.set_postfix({k.removeprefix("loss_"): f"{v:.3f}" for k, v in running.items()})
            if step % int(cfg.train.log_every) == 0 or step == steps:
                log_scalars(logger, {**{f"train/{k}": v for k, v in terms.items()}, "train/lr": sched.get_last_lr()[0],
                                     "train/scenes_per_s": meter.read(), "train/buffer_rows": len(rb)}, step)
            if step % int(cfg.train.checkpoint_every) == 0 or step == steps:
                rb.dumps(run_dir / "buffer_state")
                save_checkpoint(run_dir, {"model": planner.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                          "collector": collector.state_dict(), "rng": rng_state(), "step": step,
                                          "model_config": planner.config_dict(), "anchors": source["anchors"],
                                          "config": source["config"]})
    finally:
        bar.close()
        collector.shutdown()
    after = evaluate_agents(test, data["test_features"], {"idol (fine-tuned)": planner_agent(planner)}, scorer,
                            batch_size=int(cfg.eval.batch_size))
    report = {**before, **after}
    log_scalars(logger, {f"eval/{a}/{m}": v for a, row in report.items() for m, v in row.items()}, step)
    title = f"PDMS before / after reward fine-tuning ({int(test.shape[0])} test scenes, {version} scorer, values x 100)"
    write_report(run_dir, report, title)
    total_s = time.perf_counter() - wall
    dump_json(run_dir / "timing.json", {**timing, "total_s": total_s, "steps": steps})
    close_logger(logger)
    print(format_table(report, title))
    print(f"wall time {total_s:.0f} s (collecting + scoring {timing['collect_s']:.0f} s, model {timing['model_s']:.0f} s)")
    print(f"run folder: {run_dir}")
    return 0
