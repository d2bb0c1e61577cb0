"""``idol-rl eval checkpoint=RUN``: score a trained planner (and the baselines) on its test split:
report.md (PDMS table and diagnostics), report.json, diagnostics.json, per_scene.csv,
eval_config.json (its keys and the resolved device) and (``report.html=true``) report.html in ``out``."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf


def eval_command(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl eval`` (configs/eval.yaml)."""
    import torch

    from idol_rl.commands.schema import Eval, check_config
    from idol_rl.data import load_scenes
    from idol_rl.data.distributed import Backend
    from idol_rl.device import on_cpu, resolve_device
    from idol_rl.trainers.common import (
        checkpoint_file,
        dump_json,
        load_checkpoint,
        run_scorer,
        scorer_label,
        scorer_traffic,
        write_report_html,
    )
    from idol_rl.trainers.finetune import planner_from_checkpoint
    from idol_rl.trainers.pretrain import PLANNER_AGENT, evaluation_report, fit_ego_mlp, prepare_data
    from idol_rl.trainers.sharded_eval import EvalShard, remove_store, score_test_shards

    check_config(cfg, Eval)
    if int(cfg.shard_size) % int(cfg.batch_size):
        raise ValueError(f"key 'shard_size' must be a multiple of batch_size={cfg.batch_size} (a shard is whole scoring batches), "
                         f"got {cfg.shard_size}")
    backend = Backend.from_config(cfg)
    device = resolve_device(cfg.device)
    if backend.name == "ray" and device.type != "cpu":
        if str(cfg.device) != "auto":
            raise ValueError(f"device={cfg.device}: backend=ray scores on Ray tasks of 1 CPU each, which see no GPU; "
                             "use device=cpu (or backend=local)")
        device = torch.device("cpu")  # auto: where the shards run
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    state = load_checkpoint(cfg.checkpoint)
    run_cfg = OmegaConf.create(state["config"])
    run_cfg.progress = bool(cfg.progress)
    run_cfg.eval.batch_size = int(cfg.batch_size)
    run_cfg.eval.ego_mlp_steps = int(cfg.ego_mlp_steps)
    candidates = str(cfg.reward_candidates or state["model_config"]["reward"]["eval_candidates"] or state["model_config"]["reward"]["candidates"])
    planner = planner_from_checkpoint(state, candidates).to(device)  # the checkpoint's CPU tensors, on the device
    data = prepare_data(run_cfg, build=False)
    run_dir = checkpoint_file(cfg.checkpoint).parent
    out = Path(cfg.out) if cfg.out else run_dir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    # the test scenes in shards, each scored by a worker that loads the checkpoint itself; the
    # ego-status MLP (fitted on the train split, not per scene) is fitted here once and shipped as a file
    work = EvalShard(str(checkpoint_file(cfg.checkpoint).resolve()), candidates, str(Path(data["test"]).resolve()), data["sensors"],
                     str(run_cfg.scorer_version), scorer_traffic(run_cfg), int(cfg.batch_size), str(device),
                     threads=int(cfg.threads))
    mlp = fit_ego_mlp(run_cfg, load_scenes(data["train"])) if bool(cfg.baselines) else None
    scores = score_test_shards(work, int(load_scenes(data["test"]).shape[0]), out, shard_size=int(cfg.shard_size),
                               backend=backend, ego_mlp=mlp, progress=bool(cfg.progress))
    evaluation = evaluation_report(run_cfg, planner.metrics, data, scores)
    title = f"PDMS of {cfg.checkpoint} on {run_cfg.data.test_scenes} test scenes ({scorer_label(run_cfg)}, values x 100)"
    evaluation.write(out, title)
    remove_store(out)
    dump_json(out / "eval_config.json", {**OmegaConf.to_container(cfg, resolve=True), "device": str(device)})
    write_report_html(cfg.report, out, evaluation, title, run_dir=run_dir, experiment="finetune" if "finetune_config" in state else "pretrain",
                      scenes=load_scenes(data["test"]), features=data["test_features"], scorer=run_scorer(run_cfg),
                      planner=on_cpu(planner), agent=PLANNER_AGENT, batch_size=int(cfg.batch_size))
    print(evaluation.markdown(title))
    print(f"device: {device}")
    print(f"report folder: {out}")
    return 0
