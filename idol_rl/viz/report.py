"""report.html: one self-contained page of a run's evaluation, beside report.md / report.json.

:func:`write_html_report` writes, in one HTML file that opens offline (every picture
embedded as a base64 PNG, no script, no external link):

* the PDMS table and the diagnostics tables: report.md's own markdown
  (:meth:`idol_rl.evaluation.Evaluation.markdown`) as HTML tables (:func:`markdown_html`), so
  the two reports never disagree;
* the training curves (:func:`idol_rl.viz.training_curves` of :func:`idol_rl.viz.run_scalars`)
  and the sub-metric bars (:func:`idol_rl.viz.submetric_bars`);
* a gallery of :func:`idol_rl.viz.scene_bev` pictures: the best and the worst scenes of the
  planner and, after fine-tuning, the most improved (before vs after, the pretrained
  planner's choice drawn beside the fine-tuned one), else the largest regret (oracle
  best-of-K minus chosen). :func:`gallery_picks` chooses them from the evaluation's
  per-scene rows.

The pictures are returned too (name -> RGB [H, W, 3] uint8), so a trainer logs the same
pixels as images (:func:`idol_rl.trainers.common.log_images`).
"""

from __future__ import annotations

import base64
import html
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from idol_rl.evaluation.agents import planner_agent
from idol_rl.viz.common import figure_rgb, png_bytes, write_public
from idol_rl.viz.curves import run_scalars, submetric_bars, training_curves
from idol_rl.viz.evidence import explain_scenes
from idol_rl.viz.scene import scene_bev
from idol_rl.viz.select import select_scenes

#: file name of the report (beside report.md)
REPORT_HTML = "report.html"
#: resolution of the report's pictures by default: a 12 x 8.5 in scene is 864 x 612 pixels
REPORT_DPI = 72
#: the gallery rows, in order: name -> heading
GALLERY_ROWS = {"best": "best scenes", "worst": "worst scenes", "regret": "largest regret (oracle best-of-K minus chosen)",
                "improved": "most improved by fine-tuning (before vs after)"}
#: the name of the pretrained planner's chosen plan in a fine-tuned run's gallery pictures
BEFORE_PLAN = "pretrained chosen"
STYLE = """body{font-family:sans-serif;margin:1.5em;max-width:1800px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}th,td{border:1px solid #bbb;padding:3px 7px}
th{background:#eee}td.num{text-align:right;font-variant-numeric:tabular-nums}img{max-width:100%;height:auto}
.row{display:flex;flex-wrap:wrap;gap:12px}figure{margin:0;flex:1 1 560px;max-width:880px}figcaption{font-size:13px}
.note{color:#777;font-size:13px}"""


@dataclass
class HTMLReport:
    """What :func:`write_html_report` wrote: ``path``, ``images`` (name -> RGB [H, W, 3]
    uint8: ``report/curves``, ``report/submetrics``, ``report/scene_<i>``), ``seconds``
    (its wall time) and ``notes`` (the parts it left out, and why)."""

    path: Path
    images: dict[str, np.ndarray] = field(default_factory=dict)
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------
def markdown_html(markdown: str) -> str:
    """HTML of report.md's markdown: ``#`` headings, pipe tables (a ``---:`` column is
    right-aligned) and paragraphs, every text escaped."""
    out, lines, i = [], markdown.splitlines(), 0
    while i < len(lines):
        line = lines[i].strip()
        if line.startswith("#"):
            level = min(len(line) - len(line.lstrip("#")), 6)
            out.append(f"<h{level}>{html.escape(line[level:].strip())}</h{level}>")
        elif line.startswith("|"):
            block = []
            while i < len(lines) and lines[i].strip().startswith("|"):
                block.append(_cells(lines[i]))
                i += 1
            out.append(_table(block))
            continue
        elif line:
            out.append(f"<p>{html.escape(line)}</p>")
        i += 1
    return "\n".join(out)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _table(block: list[list[str]]) -> str:
    """A pipe table: its header row, the alignment row (``---:``: right), the body rows."""
    if len(block) < 2 or not all(set(c) <= set("-: ") and c for c in block[1]):
        raise ValueError(f"markdown_html: a table needs a header row and an alignment row, got {block[:2]}")
    right = [c.endswith(":") for c in block[1]]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in block[0])
    cell = ('<td class="num">', "<td>")
    body = "\n".join("<tr>" + "".join(f"{cell[0] if j < len(right) and right[j] else cell[1]}{html.escape(c)}</td>"
                                      for j, c in enumerate(row)) + "</tr>" for row in block[2:])
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"


def image_html(image: np.ndarray, alt: str) -> str:
    """An ``<img>`` of an RGB image [H, W, 3] uint8, embedded as a base64 PNG."""
    data = base64.b64encode(png_bytes(image)).decode("ascii")
    h, w = image.shape[:2]
    return f'<img src="data:image/png;base64,{data}" width="{w}" height="{h}" alt="{html.escape(alt)}">'


# --------------------------------------------------------------------------------------
def per_scene(rows: list[Mapping], agent: str, column: str) -> torch.Tensor:
    """One column [N] float64 of an evaluation's per-scene rows (per_scene.csv) for one agent,
    by scene index. KeyError naming the agents (or columns) there are."""
    mine = sorted((r for r in rows if r["agent"] == agent), key=lambda r: r["scene_index"])
    if not mine:
        raise KeyError(f"no per-scene rows of agent '{agent}' (agents: {sorted({r['agent'] for r in rows})})")
    if column not in mine[0] or mine[0][column] == "":
        raise KeyError(f"agent '{agent}' has no per-scene '{column}' (columns: {sorted(k for k, v in mine[0].items() if v != '')})")
    return torch.tensor([float(r[column]) for r in mine], dtype=torch.float64)


def gallery_picks(rows: list[Mapping], aggregate: str, agent: str, *, count: int, before: str | None = None) -> dict[str, list[int]]:
    """The scene indices of each gallery row (:data:`GALLERY_ROWS`), ``count`` each: ``best``
    and ``worst`` by the agent's aggregate, then ``improved`` (after - before, the largest
    first; with ``before``, the pretrained agent) or ``regret`` (oracle - chosen). Ties: the
    lower index first."""
    if count < 0:
        raise ValueError(f"gallery_picks: count must be >= 0, got {count}")
    agg = per_scene(rows, agent, aggregate)
    count = min(count, int(agg.numel()))
    if count == 0:
        return {}
    picks = {"best": select_scenes("worst", count, -agg), "worst": select_scenes("worst", count, agg)}
    if before is not None:
        picks["improved"] = select_scenes("worst", count, -(agg - per_scene(rows, before, aggregate)))
    else:
        picks["regret"] = select_scenes("regret", count, agg, per_scene(rows, agent, f"oracle_{aggregate}"))
    return picks


def _caption(rows: list[Mapping], index: int, aggregate: str, agent: str, before: str | None) -> str:
    mine = {r["agent"]: r for r in rows if r["scene_index"] == index}
    row, name = mine[agent], aggregate.upper()
    text = f"scene {index} ({row['family']}): {name} {float(row[aggregate]):.2f}"
    if before is not None:
        text += f" (pretrained {float(mine[before][aggregate]):.2f})"
    if row.get(f"oracle_{aggregate}", "") != "":
        text += f", oracle {float(row[f'oracle_{aggregate}']):.2f}, regret {float(row['regret']):.2f}"
    return text


def scene_pictures(scenes: TensorDictBase, features: TensorDictBase, indices: list[int], scorer, planner, *,
                   before_planner=None, dpi: int = REPORT_DPI, batch_size: int = 8) -> dict[int, np.ndarray]:
    """scene index -> :func:`idol_rl.viz.scene_bev` RGB image of the planner on those test
    scenes; with ``before_planner``, its chosen plan is drawn too (:data:`BEFORE_PLAN`)."""
    out = {}
    for start in range(0, len(indices), batch_size):
        idx = torch.tensor(indices[start : start + batch_size])
        batch = scenes[idx].to_tensordict()
        batch.update(features[idx].to_tensordict())
        extra = None if before_planner is None else {BEFORE_PLAN: planner_agent(before_planner)(batch)}
        for evidence in explain_scenes(batch, scorer, planner, indices=idx.tolist(), extra_plans=extra):
            out[evidence.index] = figure_rgb(scene_bev(evidence), dpi=dpi)
    return out


# --------------------------------------------------------------------------------------
def write_html_report(out_dir: str | os.PathLike, evaluation, title: str, *, run_dir: str | os.PathLike, experiment: str,
                      scenes: TensorDictBase | None = None, features: TensorDictBase | None = None, scorer=None, planner=None,
                      agent: str = "", before_planner=None, before_agent: str | None = None, gallery: int = 2,
                      dpi: int = REPORT_DPI, batch_size: int = 8) -> HTMLReport:
    """Write ``out_dir/report.html`` (module docstring) atomically and return what it holds.

    Args:
        evaluation: the :class:`idol_rl.evaluation.Evaluation` report.md was written from.
        title: report.md's title.
        run_dir, experiment: the training run whose curves are drawn (:func:`run_scalars`;
            a run without csv logs or losses.json gets a note instead).
        scenes, features, scorer, planner: the test split (scenes and feature cache [N], in
            the evaluation's order), the scorer and the planner of the gallery; without them,
            no gallery.
        agent: the planner's name in the evaluation (needed for a gallery); ``before_agent`` / ``before_planner``:
            the pretrained one's (a fine-tuning run: the ``improved`` row).
        gallery: scenes per gallery row (0: none); dpi: the pictures' resolution.
    """
    t0 = time.perf_counter()
    path = Path(out_dir) / REPORT_HTML
    report = HTMLReport(path)
    parts = [f"<h1>idol-rl report: {html.escape(Path(out_dir).resolve().name)}</h1>",
             f'<p class="note">run {html.escape(str(run_dir))}; written {time.strftime("%Y-%m-%d %H:%M:%S")}; the tables are report.md\'s</p>',
             '<section id="tables">', markdown_html(evaluation.markdown(title)), "</section>"]
    missing = {}
    try:
        report.images["report/curves"] = figure_rgb(training_curves(run_scalars(run_dir, experiment)), dpi=dpi)
    except FileNotFoundError as err:  # a run logged without csv and without losses.json (an older run)
        missing["report/curves"] = f"training curves: {err}"
        report.notes.append(missing["report/curves"])
    report.images["report/submetrics"] = figure_rgb(submetric_bars(evaluation.table), dpi=dpi)
    for key, heading in (("report/curves", "Training curves"), ("report/submetrics", "Sub-metrics per agent")):
        parts.append(f'<section id="{key.split("/")[1]}"><h2>{heading}</h2>')
        parts.append(image_html(report.images[key], heading) if key in report.images else f'<p class="note">{html.escape(missing[key])}</p>')
        parts.append("</section>")
    parts.append('<section id="gallery"><h2>Scenes</h2>')
    if gallery > 0 and planner is not None and scenes is not None:
        if not agent or features is None or scorer is None:
            raise ValueError("write_html_report: a gallery needs the planner's agent name, the test features and the scorer "
                             f"(got agent={agent!r}, features {'given' if features is not None else 'None'}, "
                             f"scorer {'given' if scorer is not None else 'None'})")
        aggregate = scorer.aggregate_key
        picks = gallery_picks(evaluation.rows, aggregate, agent, count=gallery, before=before_agent)
        wanted = list(dict.fromkeys(i for row in picks.values() for i in row))
        pictures = scene_pictures(scenes, features, wanted, scorer, planner, before_planner=before_planner, dpi=dpi,
                                  batch_size=batch_size)
        for row, indices in picks.items():
            parts.append(f'<h3>{html.escape(GALLERY_ROWS[row])}</h3><div class="row">')
            for i in indices:
                caption = _caption(evaluation.rows, i, aggregate, agent, before_agent)
                parts.append(f"<figure>{image_html(pictures[i], caption)}<figcaption>{html.escape(caption)}</figcaption></figure>")
            parts.append("</div>")
        report.images.update({f"report/scene_{i}": image for i, image in pictures.items()})
    else:
        report.notes.append("gallery: off (report.gallery=0)" if gallery <= 0 else "gallery: no planner or scenes given")
        parts.append(f'<p class="note">{html.escape(report.notes[-1])}</p>')
    parts.append("</section>")
    page = (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{html.escape(title)}</title>\n'
            f"<style>\n{STYLE}\n</style>\n</head>\n<body>\n" + "\n".join(parts) + "\n</body>\n</html>\n")
    write_public(path, page.encode("utf-8"))
    report.seconds = time.perf_counter() - t0
    return report
