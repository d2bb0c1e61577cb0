"""Baseline agents, evaluate_agents against the scorer, the report files and `idol-rl eval`."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from tensordict import TensorDict

from idol_rl.cli import main
from idol_rl.data import load_scenes
from idol_rl.evaluation import (
    PDM_CLOSED,
    constant_velocity,
    evaluate_agents,
    format_table,
    human_log,
    train_ego_mlp,
    write_report,
)
from idol_rl.sim import PDMScorer


def test_constant_velocity_holds_the_speed_straight_ahead():
    ego = torch.zeros(2, 8)
    ego[0, 4:6] = torch.tensor([3.0, 4.0])  # 5 m/s
    traj = constant_velocity(TensorDict({"obs": {"ego_status": ego}}, batch_size=[2]))
    assert traj.shape == (2, 8, 3)
    torch.testing.assert_close(traj[0, :, 0], 5.0 * 0.5 * torch.arange(1, 9, dtype=torch.float32))
    assert traj[1].abs().sum() == 0 and traj[..., 1:].abs().sum() == 0


def test_ego_mlp_fits_its_training_set():
    gen = torch.Generator().manual_seed(0)
    ego = torch.randn(32, 8, generator=gen)
    expert = torch.randn(32, 8, 3, generator=gen)
    mlp = train_ego_mlp(ego, expert, steps=2, seed=0)
    batch = TensorDict({"obs": {"ego_status": ego}}, batch_size=[32])
    err0 = (mlp(batch) - expert).abs().mean()
    mlp = train_ego_mlp(ego, expert, steps=200, seed=0)
    assert (mlp(batch) - expert).abs().mean() < err0


def test_evaluate_agents_equals_the_scorer(small_dataset, tmp_path):
    scenes = load_scenes(small_dataset[0])[:5]
    scorer = PDMScorer("v1")
    report = evaluate_agents(scenes, None, {"human": human_log, "cv": constant_velocity, "pdm": PDM_CLOSED}, scorer, batch_size=2)
    batch = scenes.to_tensordict()
    ref = scorer(batch, batch["expert", "trajectory"][:, None])
    assert report["human"]["pdms"] == pytest.approx(float(ref["pdms"].mean()), abs=1e-6)
    pdm = scorer.pdm_closed(batch)  # its plan, scored against its 0.1 s states (the default normaliser)
    assert report["pdm"]["pdms"] == pytest.approx(float(scorer(batch, pdm[:, None])["pdms"].mean()), abs=1e-6)
    md, js = write_report(tmp_path, report, "t")
    assert json.loads(js.read_text()) == report
    assert md.read_text().strip() == format_table(report, "t")


def test_eval_command_on_a_pretrained_run(small_dataset, tmp_path, capsys):
    root = tmp_path / "data"
    shutil.copytree(small_dataset[0], root / "highway_train_n24_s3")
    run = tmp_path / "run"
    args = [f"data.root={root}", "data.train_scenes=24", "data.test_scenes=2", "data.seed=3", "data.workers=1", f"run_dir={run}",
            "train.steps=1", "reward_stage.steps=2", "buffer.batch_size=2", "progress=false", "logger=none", "threads=1", "eval.baselines=false", "eval.batch_size=2"]
    assert main(["pretrain", *args]) == 0
    pre = json.loads((run / "report.json").read_text())
    capsys.readouterr()
    assert main(["eval", f"checkpoint={run}", "baselines=false", "batch_size=2", "threads=1"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"report folder: {run / 'eval'}"
    again = json.loads((run / "eval" / "report.json").read_text())
    assert again == pre  # the strictly loaded checkpoint scores as the trained planner did
    # the diagnostics beside the report, the same for the run and for idol-rl eval
    diag = json.loads((run / "diagnostics.json").read_text())
    assert json.loads((run / "eval" / "diagnostics.json").read_text()) == diag
    heads = diag["planners"]["idol (ours)"]["heads"]
    assert set(heads) == {"nc", "dac", "ep", "ttc", "comfort"} and all("prior" in h for h in heads.values())
    assert diag["overall"]["idol (ours)"] == pre["idol (ours)"]["pdms"]
    rows = (run / "eval" / "per_scene.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 and rows[0].startswith("agent,scene_index,scene_id,seed,family,nc,")
    assert "Planner selection" in (run / "eval" / "report.md").read_text()
    assert main(["eval", "checkpoint=x", "nonsense=1"]) == 2
