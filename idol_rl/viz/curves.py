"""Pictures of a run: its training curves (the csv logs) and its sub-metrics per agent
(report.json).

A run with ``logger=csv`` keeps torchrl's CSVLogger files: ``RUN/csv/<experiment>/scalars/
<name>.csv``, one ``step,value`` row per logged step (``train/loss_*``, ``train/lr``,
``train/scenes_per_s``, ...; ``eval/...`` once per evaluation).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from idol_rl.data.keys import ALL_METRICS
from idol_rl.viz.common import DPI, save_figure

#: the scalar groups drawn as curves (evaluation scalars are a point per evaluation)
CURVE_GROUPS = ("train",)
#: points of the running mean drawn over the raw curve
SMOOTH = 10


def read_scalars(run_dir: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar of a run's csv logs: ``<experiment>/<name>`` (``pretrain/train/loss_map``)
    -> (steps [n], values [n]) sorted by step. FileNotFoundError when the run has no csv logs."""
    root = Path(run_dir) / "csv"
    files = sorted(root.glob("*/scalars/**/*.csv"))
    if not files:
        raise FileNotFoundError(f"no csv logs under '{root}' (a run writes them with logger=csv)")
    out = {}
    for file in files:
        rows = np.loadtxt(file, delimiter=",", ndmin=2)
        if rows.size == 0:
            continue
        experiment = file.relative_to(root).parts[0]
        name = file.relative_to(root / experiment / "scalars").with_suffix("").as_posix()
        order = np.argsort(rows[:, 0], kind="stable")
        out[f"{experiment}/{name}"] = (rows[order, 0], rows[order, 1])
    return out


def read_losses(run_dir: str | os.PathLike, experiment: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The per-step loss terms of a run's ``losses.json`` (written by pretrain and finetune
    whatever the logger) as :func:`read_scalars` names them: ``<experiment>/train/<term>`` ->
    (steps 1..n, values). FileNotFoundError when the run has none."""
    path = Path(run_dir) / "losses.json"
    if not path.is_file():
        raise FileNotFoundError(f"no losses.json in '{run_dir}' (pretrain and finetune write one at the end of training)")
    history = json.loads(path.read_text())
    terms = list(dict.fromkeys(k for row in history for k in row))
    out = {}
    for term in terms:
        rows = [(i + 1, row[term]) for i, row in enumerate(history) if term in row]
        out[f"{experiment}/train/{term}"] = (np.array([r[0] for r in rows], dtype=np.float64), np.array([r[1] for r in rows], dtype=np.float64))
    return out


def run_scalars(run_dir: str | os.PathLike, experiment: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A run's training scalars: the loss terms of every step (losses.json, :func:`read_losses`),
    and the other scalars of its csv logs (:func:`read_scalars`, with ``logger=csv``: the lr,
    the throughput, ... every ``train.log_every`` steps). FileNotFoundError when it has neither."""
    out = {}
    for read in (lambda: read_losses(run_dir, experiment), lambda: read_scalars(run_dir)):
        try:
            out.update({k: v for k, v in read().items() if k not in out})
        except FileNotFoundError:
            pass
    if not out:
        raise FileNotFoundError(f"'{run_dir}' has neither losses.json nor csv logs (logger=csv)")
    return out


def training_curves(run: str | os.PathLike | Mapping, path: str | os.PathLike | None = None, *, dpi: int = DPI,
                    groups: tuple[str, ...] = CURVE_GROUPS) -> Figure | Path:
    """One panel per training scalar of the run (every loss term, the learning rate, the
    throughput; each experiment of the run, pretrain / finetune, in its own panels): the raw
    values and their running mean over ``SMOOTH`` points, losses on a log axis when positive.
    ``run``: a run folder (its csv logs) or scalars already read (:func:`run_scalars`).
    With ``path``, write a PNG (atomically) and return the path; otherwise the figure."""
    source = run if isinstance(run, Mapping) else read_scalars(run)
    scalars = {name: v for name, v in source.items() if name.split("/")[1] in groups and len(v[0]) > 1}
    where = "the scalars given" if isinstance(run, Mapping) else f"the csv logs of '{run}'"
    if not scalars:
        raise FileNotFoundError(f"{where} hold no {'/'.join(groups)} scalar with two points or more")
    names = sorted(scalars, key=_curve_order)
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig = Figure(figsize=(4.0 * cols, 2.8 * rows), layout="constrained")
    for i, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, i + 1)
        steps, values = scalars[name]
        ax.plot(steps, values, color="#9ecae1", lw=0.8)
        if len(values) >= SMOOTH:
            mean = np.convolve(values, np.ones(SMOOTH) / SMOOTH, mode="valid")
            ax.plot(steps[SMOOTH - 1:], mean, color="#08519c", lw=1.5)
        if name.rsplit("/", 1)[-1].startswith("loss") and (values > 0).all():
            ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    name = "" if isinstance(run, Mapping) else f" of {Path(run).name}"
    fig.suptitle(f"training curves{name} (light: logged, dark: mean of the last {SMOOTH} logged)")
    return fig if path is None else save_figure(fig, path, dpi=dpi)


def _curve_order(name: str) -> tuple:
    """The total loss first, the other loss terms, then lr, then the rest."""
    leaf = name.rsplit("/", 1)[-1]
    rank = 0 if leaf == "loss_total" else 1 if leaf.startswith("loss") else 2 if leaf.startswith("lr") else 3
    return (name.split("/")[0], rank, name)


def read_report(report: str | os.PathLike | Mapping) -> dict[str, dict[str, float]]:
    """agent -> metric -> value of a report.json (a file, or a run / report folder holding
    one), or of an already read mapping."""
    if isinstance(report, Mapping):
        return {a: dict(m) for a, m in report.items()}
    path = Path(report)
    if path.is_dir():
        path = path / "report.json"
    if not path.is_file():
        raise FileNotFoundError(f"no report.json at '{path}' (idol-rl pretrain / eval writes one)")
    return json.loads(path.read_text())


def submetric_bars(report: str | os.PathLike | Mapping, path: str | os.PathLike | None = None, *, dpi: int = DPI,
                   title: str | None = None) -> Figure | Path:
    """Grouped bars of every sub-metric (in the scorer's order) and the aggregate (values x 100) per agent of a
    report.json (:func:`read_report`), the aggregate last and its value written on the bar.
    With ``path``, write a PNG (atomically) and return the path; otherwise the figure."""
    table = read_report(report)
    if not table:
        raise ValueError("submetric_bars: the report holds no agent")
    agents = list(table)
    given = list(next(iter(table.values())))
    aggregate = [m for m in given if m in ("pdms", "epdms")]
    metrics = [m for m in ALL_METRICS if m in given] + [m for m in given if m not in ALL_METRICS and m not in aggregate] + aggregate
    width = 0.8 / len(agents)
    fig = Figure(figsize=(max(8.0, 1.2 * len(metrics) * max(1, len(agents) / 3)), 4.5), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(metrics))
    for i, agent in enumerate(agents):
        values = [100 * table[agent].get(m, math.nan) for m in metrics]
        bars = ax.bar(x + (i - (len(agents) - 1) / 2) * width, values, width, label=agent)
        for bar, m, v in zip(bars, metrics, values, strict=True):
            if m in aggregate:
                ax.text(bar.get_x() + bar.get_width() / 2, v + 1, f"{v:.1f}", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, [m.upper() for m in metrics])
    ax.set_ylabel("score x 100")
    ax.set_ylim(0, 115)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(len(agents), 3), loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ax.set_title(title or "sub-metrics per agent")
    return fig if path is None else save_figure(fig, path, dpi=dpi)
