"""A light bird's-eye frame of a scene for environments and animations.

:func:`drive_frame` draws the map and the objects of :func:`idol_rl.viz.scene_bev` (the same
drawing code) in a fixed window around the ego, the ego box at t = 0 and any plans, with no
scoring: a gymnasium ``rgb_array`` render (:class:`idol_rl.envs.DriveEnv`,
:class:`idol_rl.envs.DriveClosedLoopEnv`) and each frame of an episode animation
(:func:`idol_rl.viz.episode_animation`) are one such frame. The window is fixed in the
current rear-axle frame, so consecutive frames have the same size and the world moves under
the ego.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from tensordict import TensorDictBase

from idol_rl.data.keys import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from idol_rl.sim.geometry import box_corners
from idol_rl.viz.common import COLOURS, figure_rgb, to_plot
from idol_rl.viz.scene import _draw_map, _draw_objects, _with_origin

#: the window (m) drawn around the ego, current rear-axle frame: behind to ahead, right to left
VIEW_X_M, VIEW_Y_M = (-16.0, 56.0), (-30.0, 30.0)
#: figure size (inches) and resolution of a frame: 400 x 480 pixels
FRAME_SIZE_IN, FRAME_DPI = (5.0, 6.0), 80
#: colours of plans without one of their own in :data:`idol_rl.viz.common.COLOURS`
PLAN_COLOURS = ("#e6007e", "#00bfff", "#ff7f00", "#17becf")


def drive_frame(scene: TensorDictBase, plans: Mapping[str, torch.Tensor] | None = None, *, title: str | None = None,
                tracks: bool = True, figsize: tuple[float, float] = FRAME_SIZE_IN) -> Figure:
    """The frame of one scene (batch size []): the map, the objects at t = 0 (with their logged
    future tracks when ``tracks``; a closed loop's observation scene has only a
    constant-velocity guess of them, so it passes False), the ego box and ``plans`` (name ->
    [8, 3] rear-axle poses, current frame), in the window :data:`VIEW_X_M` x :data:`VIEW_Y_M`."""
    if scene.batch_dims != 0:
        raise ValueError(f"drive_frame: expected one scene (batch size []), got batch size {list(scene.batch_size)}")
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.add_subplot()
    lo, hi = np.array([VIEW_X_M[0], VIEW_Y_M[0]]), np.array([VIEW_X_M[1], VIEW_Y_M[1]])
    _draw_map(ax, scene, lo, hi)
    _draw_objects(ax, scene, tracks=tracks)
    ego = box_corners(torch.tensor([EGO_REAR_AXLE_TO_CENTER, 0.0]), torch.tensor(0.0), EGO_LENGTH, EGO_WIDTH)  # [4, 2]
    ax.add_patch(Polygon(np.stack(to_plot(ego), -1), closed=True, facecolor=COLOURS["chosen"], edgecolor="black", lw=0.8, zorder=9))
    colours = iter(PLAN_COLOURS)
    for name, traj in (plans or {}).items():
        traj = torch.as_tensor(traj, dtype=torch.float32)
        if tuple(traj.shape) != (8, 3):
            raise ValueError(f"drive_frame: plan '{name}' must be [8, 3] poses, got {list(traj.shape)}")
        ax.plot(*to_plot(_with_origin(traj)), color=COLOURS.get(name) or next(colours, "#7f7f7f"), lw=2.2, marker="o", ms=3,
                label=name, zorder=8)
    if plans:
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85)
    ax.set_xlim(-VIEW_Y_M[1], -VIEW_Y_M[0])
    ax.set_ylim(*VIEW_X_M)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=8)
    return fig


def drive_frame_rgb(scene: TensorDictBase, plans: Mapping[str, torch.Tensor] | None = None, *, title: str | None = None,
                    tracks: bool = True, dpi: int = FRAME_DPI) -> np.ndarray:
    """:func:`drive_frame` as an RGB image [H, W, 3] uint8 (400 x 480 at the default dpi)."""
    return figure_rgb(drive_frame(scene, plans, title=title, tracks=tracks), dpi=dpi)
