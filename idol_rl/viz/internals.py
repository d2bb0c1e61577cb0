"""The planner's inputs and internals for one scene, on one page.

:func:`inputs_panel` draws, rows top to bottom:

1. the front camera image ("obs", "camera") and the LiDAR histogram ("obs", "lidar") the
   planner saw;
2. the BEV semantic targets: ("target", "bev_semantic") at t = 0 and
   ("target", "bev_semantic_future") at each imagined time (the expert's ego box);
3. the planner's predictions: the argmax of ("plan", "bev_logits") and of
   ("plan", "bev_future_logits"), decoded from the imagined states of the candidate
   ("plan", "decoded_future_index") (:func:`idol_rl.viz.explain_scenes` picks the anchor
   nearest the expert, as training does); the title gives the pixel accuracy against the
   target;
4. the world model's imagined states of the chosen candidate: ("plan", "latent_bev_change"),
   the per-token norm of B^(u) - B^(u-1) on the BEV token grid;
5. the inverse dynamics model's spatial map S of the chosen candidate after each refinement
   iteration (("plan", "idm_spatial_map_iterations"), else the last one
   ("plan", "idm_spatial_map")) and the last iteration's refinement attention over S, with
   the chosen candidate's path drawn on them.

Rows 3 to 5 need the planner's outputs; a row whose keys are absent (the IDM off, no
planner) is left out. Every map is drawn in the frame of :mod:`idol_rl.viz.common` (x up,
y to the left), on its metric extent.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from idol_rl.data.keys import BEVClass
from idol_rl.viz.common import BEV_CLASS_COLOURS, COLOURS, DPI, bev_class_image, save_figure, show_raster, to_plot
from idol_rl.viz.evidence import SceneEvidence


def inputs_panel(evidence: SceneEvidence, path: str | os.PathLike | None = None, *, dpi: int = DPI) -> Figure | Path:
    """The inputs and internals page of a scene (module docstring). With ``path``, write it
    there as a PNG (atomically) and return the path; otherwise return the figure."""
    rows = _rows(evidence)
    cols = max(len(r[1]) for r in rows)
    # the BEV semantic maps are half as tall as wide (x 0 .. 32 m, y -32 .. 32 m by default)
    heights = [0.62 if title.startswith("BEV") else 1.0 for title, _ in rows]
    fig = Figure(figsize=(3.0 * cols, 2.9 * sum(heights) + 0.6), layout="constrained")
    grid = fig.add_gridspec(len(rows), cols, height_ratios=heights)
    for r, (title, panels) in enumerate(rows):
        for c, (span, draw) in enumerate(_placed(panels, cols)):
            ax = fig.add_subplot(grid[r, span])
            draw(ax)
            if c == 0:
                ax.set_ylabel(title, fontsize=10, fontweight="bold")
    handles = [Patch(facecolor=BEV_CLASS_COLOURS[int(c)], edgecolor="#999999", label=c.name.lower().replace("_", " ")) for c in BEVClass]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(f"scene {evidence.index}: inputs and internals of the planner")
    if path is None:
        return fig
    return save_figure(fig, path, dpi=dpi)


def _placed(panels: list, cols: int) -> list:
    """(grid slice, draw) per panel of a row: a single wide panel (the camera) takes every
    column but the last one's panel."""
    if len(panels) == 2 and panels[0][0] == "wide":
        return [(slice(0, cols - 1), panels[0][1]), (slice(cols - 1, cols), panels[1][1])]
    return [(slice(c, c + 1), draw) for c, (_, draw) in enumerate(panels)]


def _rows(evidence: SceneEvidence) -> list[tuple[str, list]]:
    scene, out, geo = evidence.scene, evidence.output, evidence.geometry
    keys = set(scene.keys(True, True)) | (set(out.keys(True, True)) if out is not None else set())
    rng, cx = float(geo["lidar_range_m"]), float(geo.get("lidar_center_x_m", 0.0))
    square = ((cx - rng, cx + rng), (-rng, rng))  # the LiDAR / token grid's (x range, y range)
    xr, yr = tuple(geo["bev_x_range_m"]), tuple(geo["bev_y_range_m"])
    times = [f"{t:g} s" for t in evidence.future_times_s] or None
    rows = []
    sensors = []
    if ("obs", "camera") in keys:
        sensors.append(("wide", lambda ax: _image(ax, scene["obs", "camera"], "front camera")))
    if ("obs", "lidar") in keys:
        sensors.append(("one", lambda ax: _map(ax, scene["obs", "lidar"][0], *square, "LiDAR histogram", cmap="gray_r", vmin=0, vmax=1)))
    if sensors:
        rows.append(("sensors", sensors))
    if ("target", "bev_semantic") in keys:
        future = scene["target", "bev_semantic_future"] if ("target", "bev_semantic_future") in keys else torch.zeros(0)
        labels = times or [f"u = {u + 1}" for u in range(len(future))]
        rows.append(("BEV target", [("one", _classes(scene["target", "bev_semantic"], xr, yr, "t = 0"))]
                     + [("one", _classes(future[u], xr, yr, f"t = {labels[u]}")) for u in range(len(future))]))
    if out is None:
        return rows
    chosen = evidence.chosen
    path = out["plan", "trajectory"][chosen]
    pred_now = out["plan", "bev_logits"].argmax(0)
    pred_future = out["plan", "bev_future_logits"].argmax(1)  # [U, H, W]
    target_future = scene["target", "bev_semantic_future"] if ("target", "bev_semantic_future") in keys else None
    decoded = int(out["plan", "decoded_future_index"])
    row = [("one", _classes(pred_now, xr, yr, "t = 0" + _accuracy(pred_now, scene, ("target", "bev_semantic"), keys)))]
    for u in range(pred_future.shape[0]):
        acc = "" if target_future is None else f" (acc {float((pred_future[u] == target_future[u]).float().mean()):.2f})"
        row.append(("one", _classes(pred_future[u], xr, yr, f"t = {times[u] if times else u + 1}{acc}")))
    rows.append((f"BEV predicted (future of #{decoded})", row))
    change = out["plan", "latent_bev_change"][chosen]  # [U, G, G]
    rows.append((f"world model #{chosen}", [("one", _token_map(change[u], square, f"|B(u) - B(u-1)|, t = {times[u] if times else u + 1}", path))
                                           for u in range(change.shape[0])]))
    spatial = []
    if ("plan", "idm_spatial_map_iterations") in keys:
        maps = out["plan", "idm_spatial_map_iterations"][chosen]  # [L, G, G]
        spatial = [("one", _token_map(maps[i], square, f"|S|, iteration {i + 1}", path)) for i in range(maps.shape[0])]
    elif ("plan", "idm_spatial_map") in keys:
        spatial = [("one", _token_map(out["plan", "idm_spatial_map"][chosen], square, "|S|, last iteration", path))]
    if ("plan", "refinement_attention") in keys:
        spatial.append(("one", _token_map(out["plan", "refinement_attention"][chosen], square, "refinement attention over S", path)))
    if spatial:
        rows.append((f"IDM #{chosen}", spatial))
    return rows


def _accuracy(pred: torch.Tensor, scene, key, keys) -> str:
    return f" (acc {float((pred == scene[key]).float().mean()):.2f})" if key in keys else ""


def _image(ax, camera: torch.Tensor, title: str) -> None:
    ax.imshow(camera.permute(1, 2, 0).cpu().numpy())
    ax.set_title(title, fontsize=9)
    ax.axis("off")


def _map(ax, image, x_range, y_range, title: str, **imshow) -> None:
    show_raster(ax, image, x_range, y_range, interpolation="nearest", **imshow)
    ax.plot(0, 0, marker="^", color=COLOURS["chosen"], ms=6, mec="black", mew=0.5)  # the ego rear axle, facing up
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)


def _classes(classes: torch.Tensor, x_range, y_range, title: str):
    return lambda ax: _map(ax, bev_class_image(classes), x_range, y_range, title)


def _token_map(values: torch.Tensor, square: tuple[tuple[float, float], tuple[float, float]], title: str, path: torch.Tensor):
    """``square``: the token grid's (x range, y range)."""
    x_range, y_range = square

    def draw(ax):
        _map(ax, values.float(), x_range, y_range, title, cmap="magma")
        ax.figure.colorbar(ax.images[-1], ax=ax, fraction=0.05, pad=0.02).ax.tick_params(labelsize=6)
        xy = np.concatenate([np.zeros((1, 2)), path[:, :2].float().numpy()])
        ax.plot(*to_plot(xy), color=COLOURS["chosen"], lw=1.5)
        ax.set_xlim(-y_range[1], -y_range[0])
        ax.set_ylim(*x_range)
    return draw
