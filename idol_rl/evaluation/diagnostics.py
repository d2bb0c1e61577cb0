"""Reward-learning diagnostics of a planner on a test split: what a researcher looks at first.

From the per-scene scores of :func:`idol_rl.evaluation.agents.score_scenes` (with
``candidates=True``: every one of a planner's K candidates scored against the scene's
PDM-Closed reference) :func:`diagnose` computes, for each planner:

* selection: oracle best-of-K (mean over scenes of the best candidate's aggregate), the
  chosen candidate's aggregate, top-1 regret (oracle - chosen), the share of scenes whose
  chosen candidate is an oracle one (ties count) and the regret split by why the chosen
  candidate fails (the first multiplicative sub-metric that is 0 for it, else ``other``);
* ranking: the per-scene Spearman correlation over the K candidates of the fused score and
  of the imitation logit with the true aggregate (mean over scenes; constant rows skipped);
* per sigmoid head m: AUC (over all (scene, candidate) pairs and within scene) and Brier
  score of sigmoid(("plan", "metric_logit", m)) against the true sub-metric, beside the same
  numbers of the per-anchor prior of the training labels (the metric cache's mean label of
  anchor k, which is what ``init.anchor_prior`` starts the head at): a head that learned
  nothing scene-dependent scores like its prior within scene.

and, for every agent, the sub-metrics and aggregate per world family (``("meta",
"family")``, an :class:`idol_rl.data.Family` value) and one per-scene row (as NAVSIM writes
one per token). :class:`Evaluation` writes report.md (the PDMS table, then the diagnostics
tables), report.json (agent -> metric -> mean, unchanged), diagnostics.json and
per_scene.csv.

Labels and positives: NC and DDC take values 0, 0.5 and 1, the other multiplicative and
binary sub-metrics 0 or 1; their positive class is ``label == 1``. EP is continuous: its AUC
is against ``label >= 0.5`` and its Brier score against the soft label (Brier is always
against the label itself).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from idol_rl.data.dataset import atomic_write_text
from idol_rl.data.keys import Family
from idol_rl.evaluation.agents import format_table, mean_scores, write_report
from idol_rl.sim import PDMScorer
from idol_rl.sim.aggregate import MULTIPLIERS

#: sub-metrics with continuous labels: AUC against label >= 0.5 (the others: label == 1)
CONTINUOUS_METRICS = frozenset({"ep"})
#: the prior's probabilities are clamped as RewardModel.init_prior clamps them
PRIOR_EPS = 1e-3
OTHER = "other"
FAMILY_KEY = ("meta", "family")
#: per-scene identity columns of per_scene.csv, read from the scenes where present
ID_KEYS = {"scene_id": ("meta", "scene_id"), "seed": ("meta", "seed")}


# --------------------------------------------------------------------------------------
# metric helpers (pure, batched over leading dims)
def average_ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks 1..M along the last dim, tied values sharing their mean rank: [..., M] -> float64."""
    x = x.double()
    m = x.shape[-1]
    sorted_x, order = x.sort(dim=-1, stable=True)
    new_run = torch.ones_like(sorted_x, dtype=torch.bool)
    new_run[..., 1:] = sorted_x[..., 1:] != sorted_x[..., :-1]
    run = new_run.long().cumsum(-1) - 1  # [..., M] tie-run id along each row
    pos = torch.arange(1, m + 1, dtype=torch.float64).expand_as(x)
    total = torch.zeros_like(x).scatter_add_(-1, run, pos)
    count = torch.zeros_like(x).scatter_add_(-1, run, torch.ones_like(x))
    mean_rank = (total / count.clamp_min(1.0)).gather(-1, run)
    return torch.empty_like(x).scatter_(-1, order, mean_rank)


def auc(score: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """ROC AUC of ``score`` for the boolean labels ``positive`` along the last dim (Mann-Whitney
    U from average ranks, so a tie between a positive and a negative counts 1/2):
    [..., M] -> [...] float64; NaN where the row lacks positives or negatives."""
    positive = positive.bool()
    ranks = average_ranks(score)
    p = positive.sum(-1).double()
    n = (~positive).sum(-1).double()
    u = (ranks * positive).sum(-1) - p * (p + 1) / 2
    return torch.where((p > 0) & (n > 0), u / (p * n).clamp_min(1.0), torch.full_like(u, math.nan))


def brier(prob: torch.Tensor, label: torch.Tensor) -> float:
    """Brier score: mean squared difference of probabilities and (soft) labels in [0, 1]."""
    return float(((prob.double() - label.double()) ** 2).mean())


def spearman(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Spearman rank correlation of x and y along the last dim (Pearson of average ranks):
    [..., M] -> [...] float64; NaN where x or y is constant along the row."""
    rx, ry = average_ranks(x), average_ranks(y)
    dx, dy = rx - rx.mean(-1, keepdim=True), ry - ry.mean(-1, keepdim=True)
    den = ((dx**2).sum(-1) * (dy**2).sum(-1)).sqrt()
    return torch.where(den > 0, (dx * dy).sum(-1) / den.clamp_min(1e-300), torch.full_like(den, math.nan))


def nanmean(x: torch.Tensor) -> float:
    """Mean of the non-NaN entries (NaN when there are none)."""
    x = x[~torch.isnan(x)]
    return float(x.double().mean()) if x.numel() else math.nan


def positive_labels(metric: str, label: torch.Tensor) -> torch.Tensor:
    """The positive class of a sub-metric's labels: label >= 0.5 for continuous ones
    (:data:`CONTINUOUS_METRICS`), label == 1 for the others."""
    return label >= 0.5 if metric in CONTINUOUS_METRICS else label == 1


# --------------------------------------------------------------------------------------
# one planner
def selection_diagnostics(candidates: TensorDictBase, chosen: torch.Tensor, aggregate_key: str, version: str) -> dict[str, Any]:
    """How well the planner picks among its own candidates.

    Args:
        candidates: TensorDict with one entry [N, K] per sub-metric and ``aggregate_key``:
            the true scores of every candidate of N scenes.
        chosen: [N] int64, the index of the candidate the planner executes.
        aggregate_key, version: the scorer's aggregate ("pdms" / "epdms") and version; the
            regret is split by the first of ``MULTIPLIERS[version]`` that is 0 for the chosen
            candidate, else ``other``.

    Returns: ``candidates`` (K), ``chosen`` (mean aggregate of the chosen candidates),
    ``oracle`` (mean of the best of K), ``regret`` (mean of oracle - chosen), ``oracle_pick``
    (share of scenes whose chosen candidate scores the best of K), ``regret_by_failure``
    (reason -> the reason's part of ``regret``: they sum to it), ``regret_share`` (reason ->
    its share of the total regret, 0 when there is none) and ``scenes_by_failure`` (reason ->
    number of scenes).
    """
    score = candidates[aggregate_key]  # [N, K]
    n, k = score.shape
    rows = torch.arange(n)
    oracle = score.amax(-1)  # [N]
    picked = score[rows, chosen]  # [N]
    regret = (oracle - picked).double()
    reason = torch.full((n,), -1, dtype=torch.long)  # index into the multipliers, -1: other
    multipliers = MULTIPLIERS[version]
    for i in reversed(range(len(multipliers))):  # the first zero multiplier wins
        reason = torch.where(candidates[multipliers[i]][rows, chosen] == 0, i, reason)
    names = (*multipliers, OTHER)
    total = float(regret.sum())
    by, share, scenes = {}, {}, {}
    for i, name in enumerate(names):
        mask = reason == (i if name != OTHER else -1)
        part = float(regret[mask].sum())
        by[name], share[name], scenes[name] = part / n, part / total if total > 0 else 0.0, int(mask.sum())
    return {"candidates": int(k), "chosen": float(picked.double().mean()), "oracle": float(oracle.double().mean()),
            "regret": float(regret.mean()), "oracle_pick": float((picked == oracle).double().mean()),
            "regret_by_failure": by, "regret_share": share, "scenes_by_failure": scenes}


def head_diagnostics(logit: torch.Tensor, label: torch.Tensor, metric: str, prior: torch.Tensor | None = None) -> dict[str, Any]:
    """AUC and Brier score of one sigmoid head, and of the per-anchor prior alone.

    Args:
        logit: [N, K] the head's logits ("plan", "metric_logit", metric).
        label: [N, K] the true sub-metric of each candidate, in [0, 1].
        metric: its name (which positive class: :func:`positive_labels`).
        prior: optional [K] mean training label of each anchor (the metric cache); its
            probability is the mean clamped to [PRIOR_EPS, 1 - PRIOR_EPS].

    Returns: ``positive`` (the rule), ``positive_rate``, ``auc`` (all N x K pairs pooled),
    ``auc_within`` (mean over the ``scenes_with_both`` scenes that have both classes of the
    per-scene AUC over K), ``brier`` (against the soft label), and with a prior ``prior`` =
    the same three numbers of the prior's probability.
    """
    if logit.shape != label.shape or logit.dim() != 2:
        raise ValueError(f"head_diagnostics('{metric}'): logit {list(logit.shape)} and label {list(label.shape)} must both be [N, K]")
    positive = positive_labels(metric, label)
    out: dict[str, Any] = {"positive": "label >= 0.5" if metric in CONTINUOUS_METRICS else "label == 1",
                           "positive_rate": float(positive.double().mean())}
    within = auc(logit, positive)  # [N]
    out["scenes_with_both"] = int((~torch.isnan(within)).sum())
    out.update(_auc_brier(torch.sigmoid(logit.double()), label, positive, within))
    if prior is not None:
        if prior.shape != (logit.shape[1],):
            raise ValueError(f"head_diagnostics('{metric}'): prior expected shape [{logit.shape[1]}], got {list(prior.shape)}")
        prob = prior.double().clamp(PRIOR_EPS, 1 - PRIOR_EPS).expand_as(label)  # [N, K]
        out["prior"] = _auc_brier(prob, label, positive, auc(prob, positive))
    return out


def _auc_brier(prob: torch.Tensor, label: torch.Tensor, positive: torch.Tensor, within: torch.Tensor) -> dict[str, float]:
    return {"auc": float(auc(prob.reshape(-1), positive.reshape(-1))), "auc_within": nanmean(within), "brier": brier(prob, label)}


def ranking_diagnostics(scores: TensorDictBase, aggregate_key: str) -> dict[str, Any]:
    """Per-scene Spearman correlation, over a planner's K candidates, of its fused score
    (``spearman_score``) and of its imitation logit (``spearman_imitation``) with the true
    aggregate; means over the scenes where neither side is constant (``scenes_ranked``:
    those of the fused score)."""
    truth = scores["candidates", aggregate_key]  # [N, K]
    fused = spearman(scores["plan", "score"], truth)  # [N]
    return {"spearman_score": nanmean(fused), "spearman_imitation": nanmean(spearman(scores["plan", "imitation_logit"], truth)),
            "scenes_ranked": int((~torch.isnan(fused)).sum())}


def planner_diagnostics(scores: TensorDictBase, scorer: PDMScorer, prior: Mapping[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """``selection``, ``ranking`` and ``heads`` (metric -> :func:`head_diagnostics`) of one
    planner from its :func:`score_scenes` TensorDict [N] (``candidates=True``); ``prior``:
    metric -> [K] mean training label per anchor (``label_priors`` of the metric cache)."""
    if "chosen" not in scores.keys():
        raise KeyError("planner_diagnostics: the scores lack 'chosen' / ('candidates', m): score the planner with score_scenes(..., candidates=True)")
    cand = scores.get("candidates")
    names = [m for m in scores.get(("plan", "metric_logit")).keys() if m in cand.keys()]
    missing = sorted(set(names) - set(prior or names))
    if missing:
        raise KeyError(f"planner_diagnostics: the prior lacks the heads {missing} (it has {sorted(prior)})")
    heads = {m: head_diagnostics(scores["plan", "metric_logit", m], cand[m], m, None if prior is None else prior[m]) for m in names}
    return {"selection": selection_diagnostics(cand, scores["chosen"], scorer.aggregate_key, scorer.version),
            "ranking": ranking_diagnostics(scores, scorer.aggregate_key), "heads": heads}


# --------------------------------------------------------------------------------------
# every agent
def family_names(scenes: TensorDictBase) -> list[str]:
    """Each scene's family name (``highway_dense`` ...; ``all`` when the scenes carry none)."""
    n = int(scenes.shape[0])
    if FAMILY_KEY not in scenes.keys(include_nested=True):
        return ["all"] * n
    known = {int(f): f.name.lower() for f in Family}
    return [known.get(int(v), f"family_{int(v)}") for v in scenes[FAMILY_KEY].tolist()]


def scene_columns(td: TensorDictBase, scorer: PDMScorer) -> dict[str, torch.Tensor]:
    """The per-scene values [N] of one agent: its sub-metrics and aggregate, and for a planner
    scored with candidates ``chosen`` (index), ``oracle_<aggregate>`` and ``regret``."""
    agg = scorer.aggregate_key
    cols = {m: td[m] for m in (*scorer.metric_keys, agg)}
    if "chosen" in td.keys():
        oracle = td["candidates", agg].amax(-1)
        cols.update({"chosen": td["chosen"], f"oracle_{agg}": oracle, "regret": oracle - td[agg]})
    return cols


def family_breakdown(scores: Mapping[str, TensorDictBase], families: list[str], scorer: PDMScorer) -> dict[str, dict[str, dict[str, float]]]:
    """agent -> family -> {``scenes``: count, column: mean} over :func:`scene_columns` (not
    ``chosen``), the families present in :class:`Family` order (unknown ones after them)."""
    known = [f.name.lower() for f in Family]
    order = sorted(set(families), key=lambda f: (known.index(f) if f in known else len(known), f))
    index = torch.tensor([order.index(f) for f in families])
    out = {}
    for name, td in scores.items():
        cols = {c: v for c, v in scene_columns(td, scorer).items() if c != "chosen"}
        rows = {}
        for i, fam in enumerate(order):
            mask = index == i
            rows[fam] = {"scenes": int(mask.sum()), **{c: float(v[mask].double().mean()) for c, v in cols.items()}}
        out[name] = rows
    return out


def per_scene_rows(scenes: TensorDictBase, scores: Mapping[str, TensorDictBase], scorer: PDMScorer) -> list[dict[str, Any]]:
    """One row per (agent, scene), agents in order, scenes in order: ``agent``,
    ``scene_index`` (position in the test split), ``scene_id`` / ``seed`` (where the scenes
    have them), ``family``, then :func:`scene_columns` (empty for agents without candidates)."""
    n = int(scenes.shape[0])
    ids = {c: scenes[k].tolist() for c, k in ID_KEYS.items() if k in scenes.keys(include_nested=True)}
    families = family_names(scenes)
    extra = ("chosen", f"oracle_{scorer.aggregate_key}", "regret")
    rows = []
    for name, td in scores.items():
        cols = {c: v.tolist() for c, v in scene_columns(td, scorer).items()}
        for i in range(n):
            row = {"agent": name, "scene_index": i, **{c: v[i] for c, v in ids.items()}, "family": families[i]}
            row.update({c: cols[c][i] if c in cols else "" for c in (*scorer.metric_keys, scorer.aggregate_key, *extra)})
            rows.append(row)
    return rows


def format_csv(rows: list[dict[str, Any]]) -> str:
    """CSV text of :func:`per_scene_rows` (floats with 6 decimals)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: f"{v:.6f}" if isinstance(v, float) else v for k, v in row.items()})
    return buf.getvalue()


def format_diagnostics(diag: Mapping[str, Any]) -> str:
    """Markdown tables of :func:`diagnose`'s ``diagnostics``: planner selection, reward heads
    against the prior, per-family aggregate of every agent."""
    agg, parts = diag["aggregate"], []
    planners = diag["planners"]
    if planners:
        reasons = list(next(iter(planners.values()))["selection"]["regret_by_failure"])
        lines = ["### Planner selection over its own candidates (values x 100; Spearman over the K candidates, mean over scenes)", "",
                 f"| planner | K | chosen {agg} | oracle best-of-K | regret | oracle pick % | "
                 + " | ".join(f"regret {r}" if r == OTHER else f"regret {r}=0" for r in reasons)
                 + " | Spearman score | Spearman imitation |",
                 "|---|---:|" + "---:|" * (6 + len(reasons))]
        for name, p in planners.items():
            s, r = p["selection"], p["ranking"]
            lines.append(f"| {name} | {s['candidates']} | {100 * s['chosen']:.1f} | {100 * s['oracle']:.1f} | {100 * s['regret']:.1f} | "
                         f"{100 * s['oracle_pick']:.1f} | " + " | ".join(f"{100 * s['regret_by_failure'][c]:.1f}" for c in reasons)
                         + f" | {r['spearman_score']:.2f} | {r['spearman_imitation']:.2f} |")
        parts.append("\n".join(lines))
        lines = ["### Reward heads against the per-anchor prior of the training labels (AUC: all pairs / within scene)", "",
                 "| planner | head | positive | pos. rate | AUC | prior AUC | within AUC | prior within | scenes | Brier | prior Brier |",
                 "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name, p in planners.items():
            for m, h in p["heads"].items():
                pr = h.get("prior", {})
                lines.append(f"| {name} | {m} | {h['positive']} | {h['positive_rate']:.2f} | {_f(h['auc'])} | {_f(pr.get('auc'))} | "
                             f"{_f(h['auc_within'])} | {_f(pr.get('auc_within'))} | {h['scenes_with_both']} | {_f(h['brier'])} | "
                             f"{_f(pr.get('brier'))} |")
        parts.append("\n".join(lines))
    families = diag["families"]
    order = list(next(iter(families.values())))
    first = next(iter(families.values()))
    lines = [f"### {agg} per family (values x 100)", "",
             "| agent | " + " | ".join(f"{f} ({first[f]['scenes']})" for f in order) + f" | all ({diag['scenes']}) |",
             "|---|" + "---:|" * (len(order) + 1)]
    for name, rows in families.items():
        lines.append(f"| {name} | " + " | ".join(f"{100 * rows[f][agg]:.1f}" for f in order)
                     + f" | {100 * diag['overall'][name]:.1f} |")
    parts.append("\n".join(lines))
    return "\n\n".join(parts)


def _f(x: float | None) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.3f}"


@dataclass
class Evaluation:
    """An evaluation of agents on a test split: ``table`` (agent -> metric -> mean, what
    report.json holds), ``diagnostics`` (JSON-able, see :func:`diagnose`) and ``rows`` (the
    per-scene rows of per_scene.csv)."""

    table: dict[str, dict[str, float]]
    diagnostics: dict[str, Any] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)

    def markdown(self, title: str) -> str:
        """The PDMS table and, after it, the diagnostics tables."""
        return format_table(self.table, title) + "\n\n" + format_diagnostics(self.diagnostics)

    def scalars(self) -> dict[str, float]:
        """Flat name -> value for a logger: agent/metric means, and per planner its
        selection and ranking figures (``<planner>/diag/<name>``)."""
        out = {f"{a}/{m}": v for a, row in self.table.items() for m, v in row.items()}
        for name, p in self.diagnostics["planners"].items():
            for part in ("selection", "ranking"):
                out.update({f"{name}/diag/{k}": float(v) for k, v in p[part].items() if not isinstance(v, dict)})
        return out

    def write(self, run_dir: str | os.PathLike, title: str) -> dict[str, Path]:
        """report.md, report.json (agent -> metric -> value, as :func:`write_report`),
        diagnostics.json (NaN as null) and per_scene.csv in ``run_dir``, each atomically."""
        run_dir = Path(run_dir)
        md, js = write_report(run_dir, self.table, title, extra_markdown=format_diagnostics(self.diagnostics))
        diag, per_scene = run_dir / "diagnostics.json", run_dir / "per_scene.csv"
        atomic_write_text(diag, json.dumps(_json_safe(self.diagnostics), indent=2, allow_nan=False) + "\n")
        atomic_write_text(per_scene, format_csv(self.rows))
        return {"report.md": md, "report.json": js, "diagnostics.json": diag, "per_scene.csv": per_scene}


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def diagnose(scenes: TensorDictBase, scores: Mapping[str, TensorDictBase], scorer: PDMScorer,
             priors: Mapping[str, torch.Tensor] | None = None) -> Evaluation:
    """The whole evaluation of :func:`score_scenes`' per-scene ``scores`` (agent ->
    TensorDict [N]) of the test ``scenes`` [N].

    ``diagnostics`` holds ``scorer`` (version), ``aggregate`` (its key), ``scenes`` (N),
    ``overall`` (agent -> mean aggregate), ``planners`` (for each agent scored with
    candidates: :func:`planner_diagnostics` with ``priors``, metric -> [K]) and ``families``
    (:func:`family_breakdown`).
    """
    n = int(scenes.shape[0])
    for name, td in scores.items():
        if td.batch_size != (n,):
            raise ValueError(f"diagnose: scores['{name}'] has batch size {list(td.batch_size)}, the scenes [{n}]")
    table = mean_scores(scores, scorer)
    planners = {name: planner_diagnostics(td, scorer, priors) for name, td in scores.items() if "chosen" in td.keys()}
    diagnostics = {"scorer": scorer.version, "aggregate": scorer.aggregate_key, "scenes": n,
                   "overall": {name: row[scorer.aggregate_key] for name, row in table.items()},
                   "planners": planners, "families": family_breakdown(scores, family_names(scenes), scorer)}
    return Evaluation(table, diagnostics, per_scene_rows(scenes, scores, scorer))
