"""``idol-rl ablate``: the IDOL paper's ablations on the embedded world, as config switches.

Each row of ``configs/ablate.yaml`` (``rows``: label, the paper's navtest PDMS, pretrain
overrides of ``configs/model`` switches) is run over the same seeds on the same data by
:func:`idol_rl.commands.sweep.run_sweep`, in ``run_dir/variants/<overrides>`` (rows with
equal overrides share one run: IDM + 2 iterations, dual branch and MLN fusion are all the
default planner). One table in the paper's layout follows (rows = variant): the planner's
aggregate score and sub-metrics as mean ± half-width of the 95% Student-t interval over
the seeds, its selection diagnostics (oracle best-of-K, top-1 regret, the share of scenes
whose pick is an oracle one), its difference to the default planner paired over the seeds
(same seed, same data), and the training and wall time of each variant.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from numbers import Real
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from idol_rl.commands.sweep import (
    CONFIDENCE,
    DIAGNOSTICS,
    PLANNER,
    aggregate_metric,
    check_overrides,
    check_seeds,
    format_interval,
    interval_caption,
    paired_differences,
    run_sweep,
    t_interval,
)

ROW_KEYS = ("label", "paper_pdms", "overrides")
#: the planner's selection diagnostics the table shows beside the metrics (diagnostics.json,
#: idol_rl.evaluation.diagnostics): column -> its entry in the sweep's "other" numbers
SELECTION_COLUMNS = {"oracle": "oracle", "top-1 regret": "regret", "oracle picked %": "oracle_pick"}


def selection_entries(other: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`SELECTION_COLUMNS` intervals of a sweep stage's ``other`` numbers (a run
    without diagnostics.json has none: its cells read n/a)."""
    prefix = f"{DIAGNOSTICS}/planners/{PLANNER}/selection/"
    return {col: other[prefix + key] for col, key in SELECTION_COLUMNS.items() if prefix + key in other}


def select_rows(rows: Mapping[str, Any], variants: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """The rows to run, in table order (``variants``: names of ``rows``, or None for all);
    each row checked to hold exactly :data:`ROW_KEYS`."""
    table = {str(k): dict(v) for k, v in rows.items()}
    for name, row in table.items():
        if set(row) != set(ROW_KEYS):
            raise ValueError(f"rows.{name} must hold exactly {list(ROW_KEYS)}, got {sorted(row)}")
        if row["paper_pdms"] is not None and not (isinstance(row["paper_pdms"], Real) and not isinstance(row["paper_pdms"], bool)):
            raise ValueError(f"rows.{name}.paper_pdms must be a number or null, got {row['paper_pdms']!r}")
    if variants is None:
        return table
    names = [str(v) for v in variants]
    unknown = [v for v in names if v not in table]
    if unknown:
        raise ValueError(f"variants: unknown row(s) {unknown}; known: {list(table)}")
    if len(set(names)) != len(names):
        raise ValueError(f"variants lists a row twice: {names}")
    return {n: table[n] for n in names}


def variant_folder(overrides: Sequence[str]) -> str:
    """A readable folder name for a variant's overrides ("default" for none)."""
    if not overrides:
        return "default"
    return "+".join(o.removeprefix("model.").replace("/", "_") for o in sorted(overrides))


def ablation_table(rows: Mapping[str, Mapping[str, Any]], reference: str | None) -> str:
    """The markdown table of :func:`ablate`'s report rows (values x 100)."""
    first = next(iter(rows.values()))["metrics"]
    agg = aggregate_metric(list(first))
    metrics = [agg, *(m for m in first if m != agg)]
    ref = f"Δ {agg} vs {reference}" if reference else f"Δ {agg} vs default (not run)"
    lines = [f"| variant | paper {agg} (navtest) | " + " | ".join([*metrics, *SELECTION_COLUMNS]) + f" | {ref} | train s / seed | wall s |",
             "|---|" + "---:|" * (len(metrics) + len(SELECTION_COLUMNS) + 4)]
    for row in rows.values():
        paper = "" if row["paper_pdms"] is None else f"{row['paper_pdms']:.1f}"
        if row["delta"] is not None:
            delta = format_interval(row["delta"], signed=True)
        else:
            delta = "(reference)" if reference and not row["overrides"] else ""
        selection = [format_interval(row["selection"][c]) if c in row["selection"] else "n/a" for c in SELECTION_COLUMNS]
        cells = [paper, *(format_interval(row["metrics"][m]) for m in metrics), *selection, delta,
                 f"{row['train_s_per_seed']:.0f}", f"{row['wall_s']:.0f}"]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablate(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl ablate`` (configs/ablate.yaml)."""
    wall = time.perf_counter()
    run_dir = Path(cfg.run_dir)
    seeds = check_seeds(cfg.seeds)
    variants = None if cfg.variants is None else OmegaConf.to_container(cfg.variants)
    rows = select_rows(OmegaConf.to_container(cfg.rows), variants)
    common = check_overrides("pretrain", cfg.pretrain)
    runs: dict[tuple[str, ...], str] = {}  # overrides -> folder, in order of first use
    for name, row in rows.items():
        check_overrides("pretrain", [*common, *row["overrides"]], key=f"rows.{name}.overrides")  # all before any run
        runs.setdefault(tuple(sorted(row["overrides"])), variant_folder(row["overrides"]))
    results = {key: run_sweep(run_dir / "variants" / folder, seeds, [*common, *key]) for key, folder in runs.items()}
    reference = next((r["label"] for r in rows.values() if not r["overrides"]), None)
    agg = None
    report_rows: dict[str, dict[str, Any]] = {}
    for name, row in rows.items():
        key = tuple(sorted(row["overrides"]))
        stage = results[key]["pretrain"]
        metrics = stage["agents"][PLANNER]
        agg = agg or aggregate_metric(list(metrics))
        delta = None
        if reference is not None and key:
            base = results[()]["pretrain"]["agents"][PLANNER][agg]["values"]
            delta = t_interval(paired_differences(metrics[agg]["values"], base)).to_json()
        timing = stage["timing"]
        report_rows[name] = {"name": name, **row, "run_dir": str(run_dir / "variants" / runs[key]), "metrics": metrics,
                             "selection": selection_entries(stage["other"]), "delta": delta,
                             "train_s_per_seed": sum(timing.get("train_s", [0.0])) / len(seeds),
                             "wall_s": sum(timing.get("total_s", [0.0]))}
    caption = (f"Ablations of the IDOL planner ({PLANNER}, values x 100): {interval_caption(seeds)}; every variant on the "
               f"same data and seeds, Δ paired over seeds; train s / seed and wall s (all seeds, data preparation "
               f"included where a run built it) as measured when each run ran")
    text = f"### {caption}\n\n{ablation_table(report_rows, reference)}\n"
    from idol_rl.data.dataset import atomic_write_text
    from idol_rl.trainers.common import dump_json

    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "report.md", text)
    dump_json(run_dir / "report.json", {"seeds": seeds, "confidence": CONFIDENCE, "pretrain": common, "reference": reference,
                                        "rows": list(report_rows.values()), "ablate_wall_s": time.perf_counter() - wall})
    print(text)
    print(f"ablation folder: {run_dir}")
    return 0
