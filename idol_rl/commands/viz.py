"""``idol-rl viz checkpoint=RUN out=DIR scenes=...``: pictures of a trained run, as PNG files
(:mod:`idol_rl.viz`): per selected test scene ``scene_<i>_bev.png`` (the bird's-eye scene,
candidates, chosen / oracle / human / PDM-Closed plans and their sub-metrics),
``scene_<i>_inputs.png`` (camera, LiDAR, BEV semantics predicted vs target, world model and
IDM maps) and ``episode_<i>.gif`` (the planner driving the closed loop from that scene's seed,
replanning every 0.5 s while the traffic reacts), and per run ``curves.png`` (the csv logs)
and ``submetrics.png`` (report.json)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, ListConfig, OmegaConf

#: file names of the pictures (stable: reports and READMEs link them)
SCENE_FILES = {"bev": "scene_{index}_bev.png", "inputs": "scene_{index}_inputs.png", "episode": "episode_{index}.gif"}
RUN_FILES = {"curves": "curves.png", "submetrics": "submetrics.png"}


def viz(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl viz`` (configs/viz.yaml)."""
    import torch

    from idol_rl.commands.schema import Viz, check_config

    check_config(cfg, Viz)
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    run = Path(cfg.checkpoint)
    if not run.exists():
        raise FileNotFoundError(f"checkpoint={cfg.checkpoint}: no run folder or checkpoint file there")
    run_dir = run if run.is_dir() else run.parent
    if cfg.report and not Path(cfg.report).exists():
        raise FileNotFoundError(f"report={cfg.report}: no such file or folder")
    out = Path(cfg.out) if cfg.out else run_dir / "viz"
    pictures = list(dict.fromkeys(cfg.pictures))
    written: list[Path] = []
    kinds = [p for p in pictures if p in SCENE_FILES]
    if kinds:
        written += _scene_pictures(cfg, run, out, kinds)
    if "curves" in pictures:
        written += _optional(lambda: _curves(run_dir, out / RUN_FILES["curves"], int(cfg.dpi)), "curves")
    if "submetrics" in pictures:
        written += _optional(lambda: _submetrics(cfg, run_dir, out / RUN_FILES["submetrics"]), "submetrics")
    for path in written:
        print(f"wrote {path}")
    return 0


def _optional(make, name: str) -> list[Path]:
    """A run picture whose source may be absent (a run logged without csv, a report not
    written yet): skipped with a note rather than failing the scene pictures already made."""
    try:
        return [make()]
    except FileNotFoundError as err:
        print(f"{name}: skipped: {err}")
        return []


def _curves(run_dir: Path, path: Path, dpi: int) -> Path:
    from idol_rl.viz import training_curves

    return training_curves(run_dir, path, dpi=dpi)


def _submetrics(cfg: DictConfig, run_dir: Path, path: Path) -> Path:
    from idol_rl.viz import submetric_bars

    if cfg.report:
        report = Path(cfg.report)
    else:
        report = next((p for p in (run_dir / "report.json", run_dir / "eval" / "report.json") if p.is_file()), run_dir / "report.json")
    return submetric_bars(report, path, dpi=int(cfg.dpi), title=f"sub-metrics per agent ({report})")


def _scene_pictures(cfg: DictConfig, run: Path, out: Path, kinds: list[str]) -> list[Path]:
    """The selected test scenes' pictures: the selector checked against the run's test split
    before any work, selectors scored over every test scene first."""
    import torch

    from idol_rl.data import load_scenes
    from idol_rl.data.keys import Split
    from idol_rl.evaluation import planner_agent, score_scenes
    from idol_rl.sensors.features import configured_sensors, load_features
    from idol_rl.trainers.common import load_checkpoint, run_scorer, run_split, sensor_overrides
    from idol_rl.trainers.finetune import planner_from_checkpoint
    from idol_rl.viz import explain_scenes, inputs_panel, parse_scene_selector, scene_bev, select_scenes

    state = load_checkpoint(run)
    run_cfg = OmegaConf.create(state["config"])
    d = run_cfg.data
    test = run_split(d, run_cfg.world.name, Split.TEST)
    spec = OmegaConf.to_container(cfg.scenes) if isinstance(cfg.scenes, ListConfig) else cfg.scenes
    how, what = parse_scene_selector(spec, int(d.test_scenes))
    scenes = load_scenes(test)
    features = load_features(test, configured_sensors(sensor_overrides(run_cfg.model)))
    reward = state["model_config"]["reward"]
    planner = planner_from_checkpoint(state, str(cfg.reward_candidates or reward["eval_candidates"] or reward["candidates"]))
    scorer = run_scorer(run_cfg)
    batch_size = int(cfg.batch_size)
    if how == "indices":
        indices = what
    else:
        scores = score_scenes(scenes, features, {"planner": planner_agent(planner)}, scorer, batch_size=batch_size, candidates=True)["planner"]
        agg = scorer.aggregate_key
        oracle = scores["candidates", agg].amax(-1)
        indices = select_scenes(how, what, scores[agg], oracle)
        print(f"scenes={cfg.scenes}: " + ", ".join(f"{i} ({agg} {float(scores[agg][i]):.2f}, oracle {float(oracle[i]):.2f})" for i in indices))
    draw = {"bev": scene_bev, "inputs": inputs_panel}
    written = []
    pictures = [k for k in kinds if k in draw]
    for start in range(0, len(indices) if pictures else 0, batch_size):
        idx = torch.tensor(indices[start : start + batch_size])
        batch = scenes[idx].to_tensordict()
        batch.update(features[idx].to_tensordict())
        for evidence in explain_scenes(batch, scorer, planner, indices=idx.tolist()):
            written += [draw[k](evidence, out / SCENE_FILES[k].format(index=evidence.index), dpi=int(cfg.dpi)) for k in pictures]
    if "episode" in kinds:
        written += _episodes(cfg, run_cfg, planner, indices, out)
    return written


def _episodes(cfg: DictConfig, run_cfg: DictConfig, planner, indices: list[int], out: Path) -> list[Path]:
    """``episode_<i>.gif`` per scene: the planner driving ``DriveClosedLoopEnv`` for
    ``episode_steps`` plans from the seed of test scene i (the run's world seed and families;
    a dataset scene that needed a second draw starts elsewhere), at the run's scorer version."""
    from idol_rl.envs import DriveClosedLoopEnv
    from idol_rl.sensors.features import configured_sensors
    from idol_rl.trainers.common import sensor_overrides
    from idol_rl.viz.episode import episode_animation, planner_policy
    from idol_rl.worlds.config import families

    env = DriveClosedLoopEnv(split="test", families=families(run_cfg.world.families), world_seed=int(run_cfg.data.seed),
                             max_steps=int(cfg.episode_steps), sensors=configured_sensors(sensor_overrides(run_cfg.model)),
                             version=str(run_cfg.scorer_version), render_mode="rgb_array")
    policy = planner_policy(planner)
    written = []
    for index in indices:
        path, episode = episode_animation(env, policy, out / SCENE_FILES["episode"].format(index=index), scene_index=index)
        ending = "ended by a contact or leaving the road" if episode.terminated else "ran its plans"
        print(f"episode from scene {index}: {len(episode.rewards)} plans, mean {env.scorer.aggregate_key} "
              f"{sum(episode.rewards) / len(episode.rewards):.2f}, route completion {episode.info['route_completion']:.2f} ({ending})")
        written.append(path)
    return written
