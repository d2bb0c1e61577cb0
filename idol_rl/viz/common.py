"""What every picture of :mod:`idol_rl.viz` shares: the plotting frame, the colours, and the
atomic PNG writer.

Frame: pictures show the current rear-axle frame of :mod:`idol_rl.data.keys` with x
(forward) pointing up and y (left) pointing left, so the horizontal plot axis is -y and the
vertical one is x (:func:`to_plot`). Rasters with rows along x and columns along y, both
ascending (the LiDAR histogram, the BEV semantic maps and the BEV token grid,
:mod:`idol_rl.sensors.config`), are drawn in that frame by :func:`show_raster`.

Figures are :class:`matplotlib.figure.Figure` objects made without pyplot: no display, no
global figure registry (nothing to close, nothing leaks between calls), rendered by Agg.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from idol_rl.data.dataset import atomic_write

#: default resolution: sharp on screen, enough for a two-column paper figure
DPI = 150

#: colours no colormap of a picture uses, so a plan is found by its pixels (tests do)
COLOURS = {
    "chosen": "#e6007e",
    "oracle": "#ff7f00",
    "human": "#00bfff",
    "pdm_closed": "#8c564b",
    "off_road": "#ff0000",
    "collision": "#8b00ff",
}
#: the colormap of the K candidates' predicted scores
CANDIDATE_CMAP = "viridis"
#: colours of the BEV semantic classes 0..7 (idol_rl.data.BEVClass)
BEV_CLASS_COLOURS = ("#ffffff", "#bdbdbd", "#f4e3c1", "#6f6f6f", "#8c6d31", "#3182bd", "#e6550d", "#e6007e")
#: plan names as written in pictures
PLAN_LABELS = {"chosen": "chosen", "oracle": "oracle (best of K)", "human": "human (expert)", "pdm_closed": "PDM-Closed"}


def to_plot(xy) -> tuple[np.ndarray, np.ndarray]:
    """Plot coordinates (horizontal, vertical) = (-y, x) of points [..., >= 2] (metres)."""
    xy = xy.detach().cpu().double().numpy() if isinstance(xy, torch.Tensor) else np.asarray(xy, dtype=np.float64)
    return -xy[..., 1], xy[..., 0]


def show_raster(ax: Axes, image, x_range: tuple[float, float], y_range: tuple[float, float], **imshow) -> None:
    """Draw a raster [H, W] or [H, W, C] with rows along x from ``x_range[0]`` and columns along
    y from ``y_range[0]`` (metres) in the plotting frame (x up, y to the left)."""
    image = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    ax.imshow(image[:, ::-1], origin="lower", extent=(-y_range[1], -y_range[0], x_range[0], x_range[1]), **imshow)


def bev_class_image(classes) -> np.ndarray:
    """An RGB image [H, W, 3] (floats in [0, 1]) of BEV semantic classes [H, W]."""
    from matplotlib.colors import to_rgb

    palette = np.array([to_rgb(c) for c in BEV_CLASS_COLOURS])
    classes = classes.detach().cpu().numpy() if isinstance(classes, torch.Tensor) else np.asarray(classes)
    return palette[np.clip(classes, 0, len(palette) - 1)]


def figure_rgb(fig: Figure, *, dpi: int = DPI) -> np.ndarray:
    """The figure rendered by Agg at ``dpi``: an RGB image [H, W, 3] uint8 (what a gymnasium
    ``rgb_array`` render, a GIF frame or a logger image holds). The figure is cleared afterwards."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    try:
        fig.set_dpi(dpi)
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        return np.array(canvas.buffer_rgba())[..., :3]  # a copy: the canvas buffer dies with the figure
    finally:
        fig.clear()


def png_bytes(image: np.ndarray) -> bytes:
    """PNG file bytes of an RGB image [H, W, 3] uint8."""
    from PIL import Image

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"png_bytes: expected an RGB image [H, W, 3] uint8, got {list(image.shape)} {image.dtype}")
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG at ``path`` through a temporary file and a rename (a reader never
    sees half a picture) and return the path. The figure is cleared afterwards."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        fig.clear()
    return write_public(path, buf.getvalue())


def write_public(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` at ``path`` atomically (a temporary file and a rename; the file gets
    the umask's permissions, as every :func:`~idol_rl.data.dataset.atomic_write` does).
    Returns the path."""
    return atomic_write(Path(path), lambda f: f.write(data))
