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
    from idol_rl.device import on_cpu, resolve_device
    from idol_rl.trainers.common import dump_json, load_checkpoint, run_scorer, scorer_label, write_report_html
    from idol_rl.trainers.finetune import planner_from_checkpoint
    from idol_rl.trainers.pretrain import PLANNER_AGENT, evaluate, prepare_data

    check_config(cfg, Eval)
    device = resolve_device(cfg.device)
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    state = load_checkpoint(cfg.checkpoint)
    run_cfg = OmegaConf.create(state["config"])
    run_cfg.progress = bool(cfg.progress)
    run_cfg.eval.batch_size = int(cfg.batch_size)
    run_cfg.eval.ego_mlp_steps = int(cfg.ego_mlp_steps)
    candidates = cfg.reward_candidates or state["model_config"]["reward"]["eval_candidates"] or state["model_config"]["reward"]["candidates"]
    planner = planner_from_checkpoint(state, str(candidates)).to(device)  # the checkpoint's CPU tensors, on the device
    data = prepare_data(run_cfg, build=False)
    evaluation = evaluate(run_cfg, planner, data, with_baselines=bool(cfg.baselines))
    run_dir = Path(cfg.checkpoint) if Path(cfg.checkpoint).is_dir() else Path(cfg.checkpoint).parent
    out = Path(cfg.out) if cfg.out else run_dir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    title = f"PDMS of {cfg.checkpoint} on {run_cfg.data.test_scenes} test scenes ({scorer_label(run_cfg)}, values x 100)"
    evaluation.write(out, title)
    dump_json(out / "eval_config.json", {**OmegaConf.to_container(cfg, resolve=True), "device": str(device)})
    write_report_html(cfg.report, out, evaluation, title, run_dir=run_dir, experiment="finetune" if "finetune_config" in state else "pretrain",
                      scenes=load_scenes(data["test"]), features=data["test_features"], scorer=run_scorer(run_cfg),
                      planner=on_cpu(planner), agent=PLANNER_AGENT, batch_size=int(cfg.batch_size))
    print(evaluation.markdown(title))
    print(f"device: {device}")
    print(f"report folder: {out}")
    return 0
