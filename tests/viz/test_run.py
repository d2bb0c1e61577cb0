"""The run pictures (training curves from csv logs, sub-metric bars from report.json) and
the scene selectors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from idol_rl.viz import parse_scene_selector, read_scalars, select_scenes, submetric_bars, training_curves

REPORT = {"idol (ours)": {"comfort": 0.99, "dac": 0.88, "ep": 0.71, "nc": 0.97, "pdms": 0.78, "ttc": 0.94},
          "human log": {"comfort": 0.95, "dac": 0.99, "ep": 0.88, "nc": 1.0, "pdms": 0.93, "ttc": 0.98}}


def fake_run(tmp_path):
    """A run folder with torchrl CSVLogger files (step,value rows, unsorted) and a report.json."""
    train = tmp_path / "run" / "csv" / "pretrain" / "scalars" / "train"
    train.mkdir(parents=True)
    steps = np.arange(10, 310, 10)
    for name, values in {"loss_total": 20 / np.sqrt(steps), "loss_im": 3 / np.sqrt(steps), "lr": 2e-4 * np.cos(steps / 400),
                         "scenes_per_s": 2 + 0 * steps}.items():
        rows = np.stack([steps, values], 1)[::-1]
        np.savetxt(train / f"{name}.csv", rows, delimiter=",", fmt=["%d", "%.8g"])
    ev = tmp_path / "run" / "csv" / "pretrain" / "scalars" / "eval" / "idol (ours)"
    ev.mkdir(parents=True)
    (ev / "pdms.csv").write_text("300,0.78\n")
    (tmp_path / "run" / "report.json").write_text(json.dumps(REPORT))
    return tmp_path / "run"


def test_read_scalars_and_training_curves(tmp_path):
    run = fake_run(tmp_path)
    scalars = read_scalars(run)
    assert set(scalars) == {"pretrain/train/loss_total", "pretrain/train/loss_im", "pretrain/train/lr", "pretrain/train/scenes_per_s",
                            "pretrain/eval/idol (ours)/pdms"}
    steps, values = scalars["pretrain/train/loss_im"]
    assert (np.diff(steps) > 0).all() and values[0] == pytest.approx(3 / np.sqrt(10))
    fig = training_curves(run)
    assert [ax.get_title() for ax in fig.axes] == ["pretrain/train/loss_total", "pretrain/train/loss_im", "pretrain/train/lr",
                                                   "pretrain/train/scenes_per_s"]  # total, the terms, lr, the rest; no eval point
    path = training_curves(run, tmp_path / "curves.png", dpi=60)
    assert imread(path).shape[:2] == (round(2.8 * 60), 4 * 4 * 60) and path.stat().st_size > 10_000
    with pytest.raises(FileNotFoundError, match="no csv logs under"):
        read_scalars(tmp_path / "nothing")


def test_submetric_bars_from_report_json(tmp_path):
    run = fake_run(tmp_path)
    fig = submetric_bars(run)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["NC", "DAC", "EP", "TTC", "COMFORT", "PDMS"]  # scorer order, aggregate last
    heights = sorted(round(b.get_height(), 6) for b in ax.patches)
    assert heights == sorted(round(100 * v, 6) for row in REPORT.values() for v in row.values())
    path = submetric_bars(REPORT, tmp_path / "submetrics.png", dpi=60)
    image = imread(path)[..., :3]
    assert image.shape[:2] == (round(4.5 * 60), 8 * 60) and path.stat().st_size > 5_000
    assert (np.abs(image - np.array(to_rgb("C0"))) < 0.02).all(-1).sum() > 200  # the first agent's bars
    with pytest.raises(FileNotFoundError, match="no report.json"):
        submetric_bars(tmp_path / "nothing")


def test_scene_selectors():
    assert parse_scene_selector(3, 10) == ("indices", [0, 1, 2])
    assert parse_scene_selector("2", 10) == ("indices", [0, 1])
    assert parse_scene_selector([4, 9], 10) == ("indices", [4, 9])
    assert parse_scene_selector("worst:4", 10) == ("worst", 4)
    assert parse_scene_selector("regret: 2", 10) == ("regret", 2)
    for bad, says in ((0, "1 <= N <= 10"), (11, "1 <= N <= 10"), ([3, 10], "scene index 10 is out of range"), ([-1], "out of range"),
                      ("best:3", "unknown selector"), ("worst:0", "N must be in 1..10"), ("worst", "unknown selector"), ([], "no scene"),
                      ([1.5], "must be integers"), (True, "expected N")):
        with pytest.raises(ValueError, match=says):
            parse_scene_selector(bad, 10)
    agg = torch.tensor([0.9, 0.1, 0.5, 0.1])
    oracle = torch.tensor([1.0, 0.2, 1.0, 1.0])
    assert select_scenes("worst", 3, agg) == [1, 3, 2]  # ties: the lower index first
    assert select_scenes("regret", 2, agg, oracle) == [3, 2]
    with pytest.raises(ValueError, match="oracle"):
        select_scenes("regret", 2, agg)


def test_run_scalars_fall_back_to_losses_json(tmp_path):
    """A run logged with wandb (no csv) still has its loss terms per step in losses.json."""
    from idol_rl.viz import read_losses, run_scalars

    run = tmp_path / "run"
    run.mkdir()
    (run / "losses.json").write_text(json.dumps([{"loss_total": 3.0, "loss_im": 1.0}, {"loss_total": 2.0}, {"loss_total": 1.5, "loss_im": 0.5}]))
    scalars = run_scalars(run, "finetune")
    assert {k: [a.tolist() for a in v] for k, v in scalars.items()} == {k: [a.tolist() for a in v] for k, v in read_losses(run, "finetune").items()}
    steps, values = scalars["finetune/train/loss_im"]
    assert steps.tolist() == [1, 3] and values.tolist() == [1.0, 0.5]
    assert [ax.get_title() for ax in training_curves(scalars).axes] == ["finetune/train/loss_total", "finetune/train/loss_im"]
    both = fake_run(tmp_path)  # csv logs every 10 steps; losses.json every step, which wins for the loss terms
    (both / "losses.json").write_text(json.dumps([{"loss_total": 1.0 / (i + 1)} for i in range(40)]))
    scalars = run_scalars(both, "pretrain")
    assert len(scalars["pretrain/train/loss_total"][0]) == 40 and len(scalars["pretrain/train/lr"][0]) == 30
    with pytest.raises(FileNotFoundError, match="no losses.json"):
        read_losses(tmp_path / "nothing", "pretrain")
    with pytest.raises(FileNotFoundError, match="neither losses.json nor csv logs"):
        run_scalars(tmp_path / "nothing", "pretrain")
