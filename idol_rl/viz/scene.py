"""The bird's-eye picture of one scene and what a planner made of it.

:func:`scene_bev` draws, in the current rear-axle frame (x up, y to the left,
:mod:`idol_rl.viz.common`):

* the map: the drivable area of the lane corridors (rasterised by the sensors' own
  :func:`idol_rl.sensors.map_raster.drivable_mask`), the area polygons by kind
  (intersections, roundabout sectors, car parks), lane centrelines, the route, and the
  traffic-light polygons (red at t = 0: red, else green; filled where on the route, as TLC
  reads them). The scene contract has no crosswalk layer, so none is drawn. The raster
  (0.2 m) can hide a crack of a few centimetres between a lane corridor and an area polygon
  that the scorer (and :mod:`idol_rl.viz.events`) does see: an off-road marker on what looks
  like road is one;
* the objects at t = 0 as boxes, with their logged future tracks;
* the K candidates coloured by the planner's predicted (fused) score, the chosen candidate,
  the oracle (the best true aggregate of the K), the human (expert) trajectory and
  PDM-Closed, each named at its end with its aggregate;
* the ego box every 0.5 s along the tracker's simulated states of the chosen plan (of the
  human plan without a planner), and for every plan a marker at its first off-road step and
  its first contact with an object (:mod:`idol_rl.viz.events`);
* beside the map, every plan's sub-metrics and events.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from idol_rl.data.keys import CURRENT_INDEX, AreaKind, DrivingCommand, Family, LaneKind, ObjectClass
from idol_rl.sensors.grid import Grid
from idol_rl.sensors.map_raster import SceneMap, drivable_mask
from idol_rl.sim.geometry import box_corners
from idol_rl.sim.metrics import ego_boxes
from idol_rl.viz.common import CANDIDATE_CMAP, COLOURS, DPI, PLAN_LABELS, save_figure, show_raster, to_plot
from idol_rl.viz.evidence import SceneEvidence

ROAD = "#d9d9d9"
AREA_COLOURS = {AreaKind.INTERSECTION: "#c9c9e6", AreaKind.ROUNDABOUT: "#c3dde6", AreaKind.CARPARK: "#e6dcc3"}
OBJECT_COLOURS = {ObjectClass.VEHICLE: "#525252", ObjectClass.PEDESTRIAN: "#d95f02", ObjectClass.BICYCLE: "#7570b3"}
STATIC_COLOUR = "#a6761d"
ROUTE_COLOUR = "#74c476"
#: metres of map around the plans; raster resolution (m / px)
MARGIN_M, RESOLUTION_M = 12.0, 0.2
#: metric names as written beside the plans
METRIC_LABELS = {"nc": "NC", "dac": "DAC", "ddc": "DDC", "tlc": "TLC", "ep": "EP", "ttc": "TTC", "comfort": "C", "lk": "LK",
                 "hc": "HC", "ec": "EC", "pdms": "PDMS", "epdms": "EPDMS"}
#: the view is at least this wide (along y) for its length (along x)
ASPECT = 0.7
#: simulated steps between two drawn ego boxes (0.5 s)
BOX_EVERY = 5


def scene_bev(evidence: SceneEvidence, path: str | os.PathLike | None = None, *, dpi: int = DPI,
              figsize: tuple[float, float] = (12.0, 8.5)) -> Figure | Path:
    """The bird's-eye picture of a scene (module docstring). With ``path``, write it there as
    a PNG (atomically) and return the path; otherwise return the figure."""
    fig = Figure(figsize=figsize, layout="constrained")
    grid = fig.add_gridspec(1, 2, width_ratios=(2.4, 1.0))
    ax, side = fig.add_subplot(grid[0]), fig.add_subplot(grid[1])
    scene = evidence.scene
    lo, hi = _view(evidence)
    _draw_map(ax, scene, lo, hi)
    _draw_objects(ax, scene)
    norm = _draw_candidates(ax, evidence)
    _draw_plans(ax, evidence)
    ax.set_xlim(-hi[1], -lo[1])
    ax.set_ylim(lo[0], hi[0])
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m, left of the ego is left)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(_title(evidence))
    _side_panel(fig, side, evidence, norm)
    if path is None:
        return fig
    return save_figure(fig, path, dpi=dpi)


# --------------------------------------------------------------------------------------
def _view(evidence: SceneEvidence) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) box shown: every plan, its simulated states and the ego at t = 0, plus a
    margin, and the candidates as far as they stay within 30 m of that."""
    pts = [torch.zeros(1, 2)] + [p.trajectory[:, :2] for p in evidence.plans.values()] + [p.states[:, :2] for p in evidence.plans.values()]
    pts = torch.cat([p.float() for p in pts]).numpy()
    lo, hi = pts.min(0) - MARGIN_M, pts.max(0) + MARGIN_M
    if evidence.output is not None:
        cand = evidence.output["plan", "trajectory"][..., :2].reshape(-1, 2).float().numpy()
        lo, hi = np.maximum(np.minimum(lo, cand.min(0) - 2.0), lo - 30.0), np.minimum(np.maximum(hi, cand.max(0) + 2.0), hi + 30.0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 20.0)  # at least 40 m across
    half = np.maximum(half, half[::-1] * np.array([1.0, ASPECT]))  # no sliver of a map along a long straight plan
    return centre - half, centre + half


def _draw_map(ax, scene, lo: np.ndarray, hi: np.ndarray) -> None:
    grid = Grid(float(lo[0]), float(lo[0]) + RESOLUTION_M * round((hi[0] - lo[0]) / RESOLUTION_M),
                float(lo[1]), float(lo[1]) + RESOLUTION_M * round((hi[1] - lo[1]) / RESOLUTION_M), RESOLUTION_M)
    m = SceneMap.of(scene)
    road = drivable_mask(m, grid, areas=False)  # [H, W] the lane corridors; areas are drawn by kind below
    rgba = np.zeros((*road.shape, 4))
    rgba[road > 0] = (*(int(ROAD[i : i + 2], 16) / 255 for i in (1, 3, 5)), 1.0)
    show_raster(ax, rgba, (grid.x_min, grid.x_max), (grid.y_min, grid.y_max), zorder=0, interpolation="nearest")
    mp = scene["world", "map"]
    for poly, vv, kind, ok in zip(mp["area_polygon"], mp["area_vertex_valid"], mp["area_kind"].tolist(), mp["area_valid"].tolist(), strict=True):
        if ok and int(vv.sum()) >= 3:
            ax.add_patch(Polygon(np.stack(to_plot(poly[vv]), -1), closed=True, facecolor=AREA_COLOURS.get(kind, ROAD), edgecolor="none", zorder=0.5))
    for pts, kind in zip(m.lanes, m.kinds, strict=True):
        ax.plot(*to_plot(pts), color="white", lw=0.8, ls="-" if kind == LaneKind.LANE else ":", zorder=1)
    route = scene["world", "route"]
    ax.plot(*to_plot(route["centerline"][route["valid"]]), color=ROUTE_COLOUR, lw=5, alpha=0.45, solid_capstyle="round", zorder=1.5, label="route")
    lights = scene["world", "lights"]
    for poly, vv, red, on_route, ok in zip(lights["polygon"], lights["vertex_valid"], lights["red"][:, 0].tolist(),
                                           lights["on_route"].tolist(), lights["valid"].tolist(), strict=True):
        if ok and int(vv.sum()) >= 3:  # the lights TLC reads (on the route) filled, the others outlined
            colour = "#e31a1c" if red else "#33a02c"
            ax.add_patch(Polygon(np.stack(to_plot(poly[vv]), -1), closed=True, facecolor=colour if on_route else "none",
                                 alpha=0.4 if on_route else 0.5, edgecolor=colour, lw=0.6, zorder=1.6))


def _draw_objects(ax, scene, *, tracks: bool = True) -> None:
    """The objects at t = 0 as boxes and, with ``tracks``, their logged future tracks."""
    obj = scene["world", "objects"]
    valid = obj["valid"]  # [M, T]
    for m in torch.nonzero(valid[:, CURRENT_INDEX]).flatten().tolist():
        pose, size = obj["pose"][m].float(), obj["size"][m].float()
        colour = OBJECT_COLOURS.get(int(obj["class"][m]), STATIC_COLOUR) if bool(obj["is_agent"][m]) else STATIC_COLOUR
        corners = box_corners(pose[CURRENT_INDEX, :2], pose[CURRENT_INDEX, 2], size[0], size[1])  # [4, 2]
        ax.add_patch(Polygon(np.stack(to_plot(corners), -1), closed=True, facecolor=colour, edgecolor="black", lw=0.5, alpha=0.85, zorder=3))
        future = pose[CURRENT_INDEX:][valid[m, CURRENT_INDEX:]]
        if tracks and len(future) > 1:
            ax.plot(*to_plot(future), color=colour, lw=1.0, alpha=0.55, zorder=2.5)
            ax.plot(*to_plot(future[-1]), "o", color=colour, ms=2.5, alpha=0.7, zorder=2.5)


def _with_origin(traj: torch.Tensor) -> torch.Tensor:
    """Poses [..., 8, 3] with the ego's pose at t = 0 (the origin) in front: [..., 9, 2]."""
    xy = traj[..., :2].float()
    return torch.cat([torch.zeros_like(xy[..., :1, :]), xy], -2)


def _draw_candidates(ax, evidence: SceneEvidence) -> Normalize | None:
    if evidence.output is None:
        return None
    traj, score = evidence.output["plan", "trajectory"], evidence.output["plan", "score"].float()
    norm = Normalize(float(score.min()), float(score.max()) if float(score.max()) > float(score.min()) else float(score.min()) + 1e-6)
    cmap = ScalarMappable(norm, CANDIDATE_CMAP)
    for k in torch.argsort(score).tolist():  # the best scored drawn last, on top
        ax.plot(*to_plot(_with_origin(traj[k])), color=cmap.to_rgba(float(score[k])), lw=0.8, alpha=0.75, zorder=4)
    return norm


def _draw_plans(ax, evidence: SceneEvidence) -> None:
    # widths decrease up the stack, so plans that coincide stay visible as nested bands
    styles = {"human": dict(lw=6.0, zorder=6), "oracle": dict(lw=3.8, marker="o", ms=4.5, zorder=7),
              "chosen": dict(lw=2.2, marker="o", ms=3.0, zorder=8), "pdm_closed": dict(lw=1.4, ls="--", zorder=8.5)}
    boxed = "chosen" if "chosen" in evidence.plans else "human"
    extra = iter(("#17becf", "#bcbd22", "#7f7f7f", "#9467bd"))
    for name, plan in evidence.plans.items():
        colour = COLOURS.get(name) or next(extra, "#7f7f7f")
        style = styles.get(name, dict(lw=2.0, ls="-.", zorder=8.5))
        if name == boxed:
            _draw_ego_boxes(ax, plan.states, colour)
        ax.plot(*to_plot(_with_origin(plan.trajectory)), color=colour, label=PLAN_LABELS.get(name, name), **style)
        end = to_plot(plan.trajectory[-1])
        if name != "pdm_closed":
            ax.annotate(f"{PLAN_LABELS.get(name, name).split(' ')[0]} {plan.metrics[evidence.aggregate]:.2f}", end, xytext=(6, 4),
                        textcoords="offset points", color=colour, fontsize=9, fontweight="bold", zorder=10)
        _draw_events(ax, plan)
    ax.legend(loc="lower left", fontsize=8, framealpha=0.85)


def _draw_ego_boxes(ax, states: torch.Tensor, colour: str) -> None:
    """The ego box every 0.5 s along simulated states [41, 11], the first one filled."""
    corners = ego_boxes(states.float())[2]  # [41, 4, 2]
    for t in range(0, corners.shape[0], BOX_EVERY):
        ax.add_patch(Polygon(np.stack(to_plot(corners[t]), -1), closed=True, facecolor=colour if t == 0 else "none",
                             alpha=0.35 if t == 0 else 0.6, edgecolor=colour, lw=0.9, zorder=5))


def _draw_events(ax, plan) -> None:
    """At the plan's first off-road step and first contact: the ego box outlined and a marker
    (on the corners off the road; at the box centre for a contact)."""
    centre, _, corners = ego_boxes(plan.states.float())
    for kind, marker in (("off_road", "X"), ("collision", "*")):
        steps = torch.nonzero(getattr(plan, kind)).flatten()
        if steps.numel():
            t = int(steps[0])
            ax.add_patch(Polygon(np.stack(to_plot(corners[t]), -1), closed=True, facecolor="none", edgecolor=COLOURS[kind], lw=1.6, zorder=11))
            at = corners[t][plan.off_road_corners[t]] if kind == "off_road" else centre[t]
            ax.plot(*to_plot(at), marker=marker, color=COLOURS[kind], ms=14, mec="black", mew=0.8, ls="none", zorder=12)


def _title(evidence: SceneEvidence) -> str:
    meta = evidence.scene.get("meta", None)
    parts = [f"scene {evidence.index}"]
    if meta is not None and "family" in meta.keys():
        family = int(meta["family"])
        parts.append(Family(family).name.lower() if family in Family._value2member_map_ else f"family {family}")
    command = int(evidence.scene["world", "route", "command"])
    parts.append(f"command {DrivingCommand(command).name.lower()}")
    return ", ".join(parts)


def _metric_line(metrics: dict[str, float], keys) -> str:
    return "  ".join(f"{METRIC_LABELS.get(m, m)} {metrics[m]:.2f}" for m in keys)


def _side_panel(fig: Figure, side, evidence: SceneEvidence, norm: Normalize | None) -> None:
    side.axis("off")
    y = 0.98
    if evidence.chosen is not None:
        side.text(0.0, y, f"K = {evidence.output['plan', 'trajectory'].shape[0]} candidates; chosen #{evidence.chosen}, "
                  f"oracle #{evidence.oracle}", fontsize=9, va="top", transform=side.transAxes)
        y -= 0.05
    for name, plan in evidence.plans.items():
        label = PLAN_LABELS.get(name, name)
        agg = f"{METRIC_LABELS.get(evidence.aggregate, evidence.aggregate)} {plan.metrics[evidence.aggregate]:.3f}"
        half = (len(evidence.metric_keys) + 1) // 2
        lines = [f"{label}: {agg}", _metric_line(plan.metrics, evidence.metric_keys[:half]), _metric_line(plan.metrics, evidence.metric_keys[half:])]
        events = [f"{kind.replace('_', '-')} at {int(torch.nonzero(getattr(plan, kind)).flatten()[0]) / 10:.1f} s"
                  for kind in ("off_road", "collision") if bool(getattr(plan, kind).any())]
        if events:
            lines.append("first " + ", ".join(events))
        side.text(0.0, y, "\n".join(lines), fontsize=8.5, va="top", family="monospace", color=COLOURS.get(name, "#333333"),
                  transform=side.transAxes)
        y -= 0.03 * len(lines) + 0.025
    side.text(0.0, y, f"markers: X corners off the road at the first off-road step,\n* first contact (ego box of that step outlined;\n"
              f"boxes every {BOX_EVERY / 10:.1f} s along the tracked plan)", fontsize=8, va="top", transform=side.transAxes)
    if norm is not None:
        cax = side.inset_axes((0.05, 0.04, 0.9, 0.03))
        fig.colorbar(ScalarMappable(norm, CANDIDATE_CMAP), cax=cax, orientation="horizontal", label="candidate predicted score (fused)")
