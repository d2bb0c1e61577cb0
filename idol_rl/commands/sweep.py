"""``idol-rl sweep``: N seeds of ``pretrain`` (and optionally ``finetune``) on the same data,
with means, 95% intervals and paired comparisons over the seeds.

Every seed's runs use the same configuration except the model / sampling ``seed``, so the
datasets, anchors and caches under ``data.root`` (a function of ``data.seed`` and the
sizes) are shared and built once. Seed ``s`` runs in ``run_dir/seed_<s>/pretrain`` (and
``run_dir/seed_<s>/finetune``, from that checkpoint); a stage whose folder already holds a
finished run of the same configuration is reused, an unfinished one is resumed, so a
killed sweep continues where it stopped. The report (``run_dir/report.md``,
``run_dir/report.json``) gives per agent and per metric the mean over the seeds, the
half-width of the two-sided 95% Student-t interval (n - 1 degrees of freedom) and every
seed's value, and the differences a reader needs, paired over the seeds (each seed's
difference, then their mean and interval): the planner minus constant velocity and minus
the ego-status MLP; fine-tuned minus pretrained. Every other number of a run's report.json
and of its diagnostics.json (the reward-learning diagnostics: oracle, regret, head AUCs, ...)
is aggregated over the seeds the same way.

The statistics are the small pure functions :func:`t_interval` and
:func:`paired_differences`; :func:`run_sweep` is the part :mod:`idol_rl.commands.ablate`
reuses.
"""

from __future__ import annotations

import json
import math
import re
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from numbers import Real
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

CONFIDENCE = 0.95
PLANNER = "idol (ours)"
BASELINES = ("constant velocity", "ego-status MLP")
PRETRAINED, FINETUNED = "idol (pretrained)", "idol (fine-tuned)"
#: (minuend, subtrahend) agent pairs whose per-seed differences each stage's report shows
COMPARISONS: dict[str, tuple[tuple[str, str], ...]] = {
    "pretrain": tuple((PLANNER, b) for b in BASELINES),
    "finetune": ((FINETUNED, PRETRAINED),),
}
#: table order of agents (others follow, alphabetically): report.json files hold sorted keys
AGENT_ORDER = (PLANNER, PRETRAINED, FINETUNED, *BASELINES, "PDM-Closed (privileged)", "human log")
#: keys each stage's configuration gets from the sweep (a user override of them is an error)
SET_BY_SWEEP: dict[str, tuple[str, ...]] = {
    "pretrain": ("seed", "run_dir", "resume"),
    "finetune": ("seed", "run_dir", "resume", "checkpoint"),
}
#: configuration keys that do not change a run's numbers (a finished run is reused whatever they are)
NOT_COMPARED = ("progress", "logger", "resume")
#: the evaluation's reward-learning diagnostics file beside report.json (idol_rl.evaluation.diagnostics)
DIAGNOSTICS = "diagnostics.json"


# --------------------------------------------------------------------------------------
# statistics (pure)
@dataclass(frozen=True)
class Interval:
    """Mean of per-seed values and the half-width of its two-sided Student-t interval
    (None for fewer than two values: no interval; mean NaN where a value is not finite)."""

    mean: float
    half_width: float | None
    values: tuple[float, ...]

    def to_json(self) -> dict[str, Any]:
        """Plain JSON (a non-finite number becomes null)."""
        def num(v):
            return v if v is not None and math.isfinite(v) else None

        return {"mean": num(self.mean), "ci95": num(self.half_width), "values": [num(v) for v in self.values]}


def t_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval:
    """Mean and the half-width t_{(1+c)/2, n-1} * s / sqrt(n) of the two-sided Student-t
    interval of the mean (s: sample standard deviation, n - 1 in the denominator)."""
    from scipy.stats import t

    vals = tuple(float(v) for v in values)
    n = len(vals)
    if n == 0:
        raise ValueError("t_interval: no values")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"t_interval: confidence must be in (0, 1), got {confidence}")
    if not all(math.isfinite(v) for v in vals):  # e.g. a diagnostic undefined for one seed
        return Interval(math.nan, None, vals)
    mean = statistics.mean(vals)  # exact (rational) arithmetic: equal values give that value and sd 0
    if n < 2:
        return Interval(mean, None, vals)
    sd = statistics.stdev(vals)
    return Interval(mean, float(t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n), vals)


def paired_differences(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """Per-seed differences a_i - b_i of two runs paired by seed (same length; None, a value
    missing from JSON, counts as NaN)."""
    if len(a) != len(b):
        raise ValueError(f"paired_differences: {len(a)} values against {len(b)}: pairs need equal lengths")
    return [_float(x) - _float(y) for x, y in zip(a, b, strict=True)]


def _float(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _is_number(v: Any) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def agent_rows(report: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """The agent entries of a run's report.json: top-level entries whose values are all numbers
    (agent -> metric -> value); anything else (e.g. ``diagnostics``) is not an agent."""
    return {name: {m: float(v) for m, v in row.items()} for name, row in report.items()
            if isinstance(row, Mapping) and row and all(_is_number(v) for v in row.values())}


def other_values(report: Mapping[str, Any]) -> dict[str, float]:
    """Every number in the non-agent entries of a report.json, by its slash-joined path
    (``diagnostics/oracle/pdms``), so diagnostics are aggregated over seeds like the agents."""
    agents = agent_rows(report)
    out: dict[str, float] = {}

    def walk(node: Any, path: str) -> None:
        if _is_number(node):
            out[path] = float(node)
        elif isinstance(node, Mapping):
            for k, v in node.items():
                walk(v, f"{path}/{k}")

    for name, node in report.items():
        if name not in agents:
            walk(node, str(name))
    return out


def _ordered(names, order: Sequence[str]) -> list[str]:
    rank = {n: i for i, n in enumerate(order)}
    return sorted(names, key=lambda n: (rank.get(n, len(order)), n))


def agent_order(names) -> list[str]:
    """Agents in table order: :data:`AGENT_ORDER` (``idol (...)`` variants after the planner
    rows), then the rest alphabetically."""
    return _ordered(names, [*AGENT_ORDER[:3], *sorted(n for n in names if n.startswith("idol (") and n not in AGENT_ORDER),
                            *AGENT_ORDER[3:]])


def metric_order(names) -> list[str]:
    """Metrics in the scorer's order, the aggregate scores last, unknown names in between."""
    from idol_rl.data.keys import ALL_METRICS

    known = [*ALL_METRICS, *sorted(n for n in names if n not in ALL_METRICS and n not in ("pdms", "epdms")), "pdms", "epdms"]
    return _ordered(names, known)


def summarize_stage(stage: str, reports: Sequence[Mapping[str, Any]], confidence: float = CONFIDENCE) -> dict[str, Any]:
    """Aggregate one stage's report.json files, one per seed (in seed order): per agent and
    metric, per other number, and per comparison of :data:`COMPARISONS` whose agents exist,
    an interval over the seeds (``Interval.to_json``). Only entries every seed has count."""
    if not reports:
        raise ValueError(f"summarize_stage({stage!r}): no reports")
    rows = [agent_rows(r) for r in reports]
    agents: dict[str, dict[str, Any]] = {}
    for name in agent_order(rows[0]):
        metrics = [m for m in metric_order(rows[0][name]) if all(m in r.get(name, {}) for r in rows)]
        if metrics:
            agents[name] = {m: t_interval([r[name][m] for r in rows], confidence).to_json() for m in metrics}
    others = [other_values(r) for r in reports]
    other = {p: t_interval([o[p] for o in others], confidence).to_json() for p in others[0] if all(p in o for o in others)}
    comparisons: dict[str, dict[str, Any]] = {}
    for a, b in COMPARISONS.get(stage, ()):
        if a in agents and b in agents:
            metrics = [m for m in agents[a] if m in agents[b]]
            comparisons[f"{a} - {b}"] = {
                m: t_interval(paired_differences(agents[a][m]["values"], agents[b][m]["values"]), confidence).to_json()
                for m in metrics}
    return {"agents": agents, "other": other, "comparisons": comparisons}


# --------------------------------------------------------------------------------------
# markdown
def aggregate_metric(metrics: Sequence[str]) -> str:
    """The aggregate score among a report's metric names (EPDMS, PDMS, else the last one)."""
    for m in ("epdms", "pdms"):
        if m in metrics:
            return m
    return list(metrics)[-1]


def format_interval(entry: Mapping[str, Any], scale: float = 100.0, signed: bool = False, spec: str = ".1f") -> str:
    """``mean ± half-width`` of an ``Interval.to_json`` entry, x ``scale`` in format ``spec``
    (the mean alone for one seed, ``n/a`` where a seed's value is not a number)."""
    if entry["mean"] is None:
        return "n/a"
    mean = format(scale * entry["mean"], ("+" if signed else "") + spec)
    return mean if entry["ci95"] is None else f"{mean} ± {format(scale * entry['ci95'], spec)}"


def interval_caption(seeds: Sequence[int], confidence: float = CONFIDENCE) -> str:
    """What the ± means, for a table caption."""
    n = len(seeds)
    if n < 2:
        return f"one seed ({list(seeds)}): means only, no interval"
    return (f"mean ± half-width of the two-sided {100 * confidence:.0f}% Student-t interval over n = {n} seeds "
            f"{list(seeds)} ({n - 1} degree{'s' if n > 2 else ''} of freedom)")


def _table(head: str, rows: Mapping[str, Mapping[str, Any]], signed: bool = False) -> list[str]:
    metrics = list(next(iter(rows.values())))
    lines = [f"| {head} | " + " | ".join(metrics) + " |", "|---|" + "---:|" * len(metrics)]
    lines += [f"| {name} | " + " | ".join(format_interval(row[m], signed=signed) if m in row else "" for m in metrics) + " |"
              for name, row in rows.items()]
    return lines


def _per_seed(head: str, rows: Mapping[str, Mapping[str, Any]], metric: str, seeds: Sequence[int], signed: bool = False) -> list[str]:
    fmt = "{:+.1f}" if signed else "{:.1f}"

    def cell(v: float | None) -> str:
        return "n/a" if v is None else fmt.format(100 * v)

    lines = [f"| {head} ({metric}) | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---|" + "---:|" * len(seeds)]
    lines += [f"| {name} | " + " | ".join(cell(v) for v in row[metric]["values"]) + " |"
              for name, row in rows.items() if metric in row]
    return lines


def format_stage(stage: str, summary: Mapping[str, Any], seeds: Sequence[int], title: str) -> str:
    """The markdown of one stage: mean ± interval per agent and metric, the per-seed values of
    the aggregate score, the paired comparisons and the other (diagnostic) numbers."""
    agents = summary["agents"]
    metric = aggregate_metric(list(next(iter(agents.values()))))
    lines = [f"### {title}", "", f"{interval_caption(seeds)}; values x 100.", "", *_table("agent", agents), "",
             *_per_seed("agent", agents, metric, seeds)]
    if summary["comparisons"]:
        lines += ["", "Differences paired over seeds (each seed's difference; its mean ± the 95% interval as above):", "",
                  *_table("difference", summary["comparisons"], signed=True), "",
                  *_per_seed("difference", summary["comparisons"], metric, seeds, signed=True)]
    if summary["other"]:
        lines += ["", "Other numbers of report.json and diagnostics.json, as written (not x 100):", "", "| entry | mean | " +
                  " | ".join(f"seed {s}" for s in seeds) + " |", "|---|---:|" + "---:|" * len(seeds)]
        lines += [f"| {p} | {format_interval(e, scale=1.0, spec='.4g')} | " +
                  " | ".join("n/a" if v is None else f"{v:.4g}" for v in e["values"]) + " |" for p, e in summary["other"].items()]
    wall = summary.get("timing", {}).get("total_s")
    if wall:
        lines += ["", f"Wall time per seed ({stage}, s): " + ", ".join(f"seed {s} {v:.0f}" for s, v in zip(seeds, wall, strict=True))]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# running the seeds
def _as_list(value: Any, key: str) -> list:
    if isinstance(value, ListConfig | list | tuple):
        return list(OmegaConf.to_container(value) if isinstance(value, ListConfig) else value)
    raise ValueError(f"{key} must be a list, got {value!r}")


def check_seeds(seeds: Any, key: str = "seeds") -> list[int]:
    """A non-empty list of distinct integer seeds."""
    out = _as_list(seeds, key)
    if not out or not all(isinstance(s, int) and not isinstance(s, bool) for s in out):
        raise ValueError(f"{key} must be a non-empty list of integers, got {out!r}")
    if len(set(out)) != len(out):
        raise ValueError(f"{key} lists a seed twice: {out!r}")
    return out


def check_overrides(stage: str, overrides: Any, key: str | None = None) -> list[str]:
    """A stage's pass-through overrides: ``key=value`` strings that compose with
    ``configs/<stage>.yaml`` (strictly), none of the keys the sweep sets itself. Errors name
    the sweep key (``pretrain`` / ``finetune``) and the bad override."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from idol_rl.cli import ConfigKeyError, compose

    key = key or stage
    out = [str(o) for o in _as_list(overrides, key)]
    for o in out:
        name = o.lstrip("+~").split("=", 1)[0]
        if "=" not in o:
            raise ValueError(f"{key}: override {o!r} is not key=value (quote list items holding '=': '{key}=[\"a.b=1\"]')")
        if name in SET_BY_SWEEP[stage]:
            raise ValueError(f"{key}: override {o!r} sets '{name}', which the sweep sets for each seed "
                             f"({', '.join(SET_BY_SWEEP[stage])}; seeds come from seeds=[...])")
    probe = ["checkpoint=unused"] if stage == "finetune" else []
    bad = (HydraException, OmegaConfBaseException, ConfigKeyError)
    try:
        compose(stage, [*probe, *out])
    except bad as err:
        for o in out:  # name the override that fails on its own, when one does
            try:
                compose(stage, [*probe, o])
            except bad as one:
                raise ValueError(f"{key}: bad override {o!r} for `idol-rl {stage}`: {_hydra_message(one)}") from None
        raise ValueError(f"{key}: overrides {out} do not compose for `idol-rl {stage}`: {_hydra_message(err)}") from None
    return out


def _hydra_message(err: BaseException) -> str:
    """Hydra's error in one line, without its hints about ``+key`` (refused here) and search paths."""
    text = str(err).split("Config search path")[0]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("To append")]
    if err.__cause__ is not None:
        lines.append(f"({str(err.__cause__).splitlines()[0]})")
    return " ".join(lines)


def stage_config(stage: str, overrides: Sequence[str], seed: int, run_dir: Path, checkpoint: Path | None = None) -> DictConfig:
    """The composed configuration of one seed's stage (the sweep's keys after the user's)."""
    from idol_rl.cli import compose

    mine = [f"seed={seed}", f"run_dir={quote(run_dir)}", "resume=true"]
    if checkpoint is not None:
        mine.append(f"checkpoint={quote(checkpoint)}")
    return compose(stage, [*overrides, *mine])


def quote(path: str | Path) -> str:
    """A path as a quoted hydra override value (folder names may hold '=', ',' or spaces).
    Hydra unescapes backslashes only before a quote or the closing quote, so only those double."""
    body = re.sub(r"(\\*)('|$)", lambda m: 2 * m.group(1) + ("\\'" if m.group(2) else ""), str(path))
    return f"'{body}'"


def finished(run_dir: Path) -> bool:
    """A stage's run is finished when its report.json and timing.json (written last) exist."""
    return (run_dir / "report.json").is_file() and (run_dir / "timing.json").is_file()


def check_reusable(stage: str, cfg: DictConfig) -> None:
    """Refuse a ``cfg.run_dir`` that holds a run of another configuration (the keys are named);
    keys that only the run or only ``cfg`` has (the configuration files changed since) are
    accepted with a note."""
    run_dir = Path(cfg.run_dir)
    stored = run_dir / "config.json"
    if not stored.is_file():
        return
    from idol_rl.device import resolve_device
    from idol_rl.trainers.common import config_differences

    wanted = cfg
    if "device" in cfg:  # config.json records the device the run resolved (auto -> cpu / cuda:N)
        wanted = cfg.copy()
        wanted.device = str(resolve_device(cfg.device))
    changed, unmatched = config_differences(json.loads(stored.read_text()), wanted, NOT_COMPARED)
    if changed:
        raise ValueError(f"'{run_dir}' holds a {stage} run of another configuration ({'; '.join(changed[:6])}"
                         f"{'; ...' if len(changed) > 6 else ''}); use another run_dir= or remove it")
    if unmatched:
        more = f" and {len(unmatched) - 4} more" if len(unmatched) > 4 else ""
        print(f"sweep: note: reusing '{run_dir}', configured before keys were added or removed: {unmatched[:4]}{more}", flush=True)


def run_stage(stage: str, cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any], bool]:
    """Run (or resume) one seed's stage in ``cfg.run_dir`` unless a finished run is there (the
    caller checks the folder with :func:`check_reusable` first); return its report
    (:func:`read_report`), its timing.json and whether it ran now."""
    run_dir = Path(cfg.run_dir)
    ran = not finished(run_dir)
    if ran:
        if stage == "pretrain":
            from idol_rl.commands.train import pretrain as entry
        else:
            from idol_rl.commands.train import finetune as entry
        code = entry(cfg)
        if code:
            raise RuntimeError(f"{stage} in '{run_dir}' exited with code {code}")
    return read_report(run_dir), json.loads((run_dir / "timing.json").read_text()), ran


def read_report(run_dir: Path) -> dict[str, Any]:
    """A run's report.json, with its diagnostics.json (when the run wrote one) as the entry
    ``"diagnostics.json"``: a non-agent entry, aggregated like the other numbers."""
    report = json.loads((run_dir / "report.json").read_text())
    diagnostics = run_dir / DIAGNOSTICS
    if diagnostics.is_file():
        report[DIAGNOSTICS] = json.loads(diagnostics.read_text())
    return report


def _timing(timings: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    return {k: [float(t[k]) for t in timings] for k, v in timings[0].items() if _is_number(v) and all(_is_number(t.get(k)) for t in timings)}


def run_sweep(run_dir: Path, seeds: Sequence[int], pretrain: Sequence[str], finetune: Sequence[str] | None = None) -> dict[str, Any]:
    """Run every seed's pretrain (and, with ``finetune`` overrides, finetune) in
    ``run_dir/seed_<s>/<stage>``, reusing finished runs, and write ``run_dir/report.md`` and
    ``run_dir/report.json``; return the report.json content.

    ``pretrain`` / ``finetune`` are the pass-through overrides of every seed (checked first,
    so a bad one fails before any run starts).
    """
    seeds = check_seeds(list(seeds))
    overrides = {"pretrain": check_overrides("pretrain", pretrain)}
    if finetune is not None:
        overrides["finetune"] = check_overrides("finetune", finetune)
    run_dir = Path(run_dir)
    wall = time.perf_counter()
    plan = []  # (seed, stage, config), every folder checked before the first run starts
    for seed in seeds:
        base = run_dir / f"seed_{seed}"
        plan.append((seed, "pretrain", stage_config("pretrain", overrides["pretrain"], seed, base / "pretrain")))
        if "finetune" in overrides:
            plan.append((seed, "finetune", stage_config("finetune", overrides["finetune"], seed, base / "finetune",
                                                        checkpoint=base / "pretrain")))
    for _, stage, cfg in plan:
        check_reusable(stage, cfg)
    results: dict[str, dict[str, list]] = {stage: {"reports": [], "timings": [], "ran": []} for stage in overrides}
    for seed, stage, cfg in plan:
        report, timing, ran = run_stage(stage, cfg)
        print(f"sweep: seed {seed} {stage} {'ran' if ran else 'reused'} ({cfg.run_dir})", flush=True)
        for k, v in zip(("reports", "timings", "ran"), (report, timing, ran), strict=True):
            results[stage][k].append(v)
    out: dict[str, Any] = {"seeds": seeds, "confidence": CONFIDENCE, "interval": "two-sided Student-t over seeds (n - 1 dof)",
                           "overrides": overrides}
    p = plan[0][2]
    data = f"data.root={p.data.root}, data.seed={p.data.seed}, {p.data.train_scenes} train / {p.data.test_scenes} test scenes"
    titles = {"pretrain": f"pretrain: {p.world.name} test split, {p.scorer_version} scorer, same data for every seed ({data})",
              "finetune": f"finetune of each seed's pretrained checkpoint, same test split ({data})"}
    parts = []
    for stage, res in results.items():
        summary = summarize_stage(stage, res["reports"])
        summary["timing"] = _timing(res["timings"])
        summary["reused_seeds"] = [s for s, ran in zip(seeds, res["ran"], strict=True) if not ran]
        out[stage] = summary
        parts.append(format_stage(stage, summary, seeds, titles[stage]))
    out["sweep_wall_s"] = time.perf_counter() - wall
    from idol_rl.data.dataset import atomic_write_text
    from idol_rl.trainers.common import dump_json

    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "report.md", "\n\n".join(parts) + "\n")
    dump_json(run_dir / "report.json", out)
    return out


def sweep(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl sweep`` (configs/sweep.yaml)."""
    run_dir = Path(cfg.run_dir)
    run_sweep(run_dir, check_seeds(cfg.seeds), cfg.pretrain, cfg.finetune)
    print((run_dir / "report.md").read_text())
    print(f"sweep folder: {run_dir}")
    return 0
