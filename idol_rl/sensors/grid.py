"""Metric raster grids in the current rear-axle frame and the scene accessors the sensors share.

A :class:`Grid` follows the axis convention of :mod:`idol_rl.sensors.config`: row i along x
ascending from ``x_min``, column j along y ascending from ``y_min``; pixel (i, j) has its
centre at (x_min + (i + 0.5) r, y_min + (j + 0.5) r).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX, NUM_LOG

#: fractional bits of the sub-pixel coordinates handed to OpenCV's drawing functions
CV_SHIFT = 4


class SensorInputError(ValueError):
    """A scene handed to a sensor lacks a key or has the wrong shape; the message names it."""


@dataclass(frozen=True)
class Grid:
    """An axis-aligned raster over x in [x_min, x_max), y in [y_min, y_max) at ``resolution`` m/px."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        """[H, W]: rows along x, columns along y."""
        return (int(round((self.x_max - self.x_min) / self.resolution)),
                int(round((self.y_max - self.y_min) / self.resolution)))

    def centres(self, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel-centre coordinates: x of each row [H], y of each column [W] (metres)."""
        h, w = self.shape
        x = self.x_min + (torch.arange(h, dtype=torch.float64) + 0.5) * self.resolution  # [H]
        y = self.y_min + (torch.arange(w, dtype=torch.float64) + 0.5) * self.resolution  # [W]
        return x.to(dtype), y.to(dtype)

    def cv_points(self, xy: np.ndarray) -> np.ndarray:
        """(x, y) metres [..., 2] -> OpenCV (column, row) points with ``CV_SHIFT`` fractional
        bits (OpenCV puts integer coordinates at pixel centres)."""
        u = (xy[..., 1] - self.y_min) / self.resolution - 0.5
        v = (xy[..., 0] - self.x_min) / self.resolution - 0.5
        return np.round(np.stack([u, v], -1) * (1 << CV_SHIFT)).astype(np.int32)

    def cv_length(self, metres: float) -> int:
        """A length in metres as shifted OpenCV units."""
        return int(round(metres / self.resolution * (1 << CV_SHIFT)))

    def pixel_of(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(row, column) integer indices [...] of points [..., 2] (may lie outside the grid)."""
        row = torch.floor((xy[..., 0] - self.x_min) / self.resolution).long()
        col = torch.floor((xy[..., 1] - self.y_min) / self.resolution).long()
        return row, col


def _get(scene: TensorDictBase, key: tuple[str, ...], shape: tuple) -> torch.Tensor:
    """``scene[key]`` as a plain tensor, checked against a per-scene shape (None = any size)."""
    if key not in scene.keys(include_nested=True, leaves_only=True):
        raise SensorInputError(f"scene lacks key '{'.'.join(key)}' (expected shape {list(shape)})")
    value = scene.get(key)
    value = value.as_subclass(torch.Tensor) if isinstance(value, torch.Tensor) else torch.as_tensor(value)
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise SensorInputError(f"key '{'.'.join(key)}': expected shape {want} for one scene (batch size []), got {list(value.shape)}")
    return value


def check_single_scene(scene: TensorDictBase, who: str) -> None:
    if not isinstance(scene, TensorDictBase):
        raise SensorInputError(f"{who} expects a scene TensorDict, got {type(scene).__name__}")
    if scene.batch_dims != 0:
        raise SensorInputError(f"{who} renders one scene (batch size []), got batch size {list(scene.batch_size)}; index the batch first")


@dataclass(frozen=True)
class Boxes:
    """Object boxes at one log step (valid ones only): centre [N, 2], heading [N], size [N, 3]
    (length, width, height), object class [N] (idol_rl.data.ObjectClass)."""

    centre: torch.Tensor
    heading: torch.Tensor
    size: torch.Tensor
    cls: torch.Tensor

    def __len__(self) -> int:
        return int(self.centre.shape[0])


def objects_at(scene: TensorDictBase, index: int = CURRENT_INDEX) -> Boxes:
    """The valid object boxes of a scene at log ``index`` (0..NUM_LOG-1; t = 0 is CURRENT_INDEX)."""
    if not 0 <= index < NUM_LOG:
        raise SensorInputError(f"log index {index} outside 0..{NUM_LOG - 1}")
    pose = _get(scene, ("world", "objects", "pose"), (None, NUM_LOG, 3))
    m = pose.shape[0]
    size = _get(scene, ("world", "objects", "size"), (m, 3))
    cls = _get(scene, ("world", "objects", "class"), (m,))
    valid = _get(scene, ("world", "objects", "valid"), (m, NUM_LOG))[:, index]
    p = pose[valid, index].float()  # [N, 3]
    return Boxes(p[:, :2], p[:, 2], size[valid].float(), cls[valid].long())
