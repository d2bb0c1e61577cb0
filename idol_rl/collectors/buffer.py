"""Replay buffers of scored candidates, built from the hydra ``buffer`` group (configs/buffer).

Rows are the numeric TensorDicts a :class:`~idol_rl.collectors.CandidateCollector` yields
(scene index, expert trajectory, candidates, labels); sensor features are *not* stored, they
are gathered from the memory-mapped feature cache by ``scene_index`` at sampling time (not
``index``: the buffer overwrites that key with the storage position), so a row
costs K x (24 + metrics) floats whatever the image sizes.

* storage ``memmap``: :class:`torchrl.data.LazyMemmapStorage` in a folder on disk
  (memory-mapped: a navtrain-sized buffer is never loaded whole; ``dumps`` / ``loads``
  persist and restore it with its write cursor and sampler state);
* storage ``tensor``: :class:`torchrl.data.LazyTensorStorage` in RAM;
* sampler ``uniform`` (:class:`RandomSampler`) or ``prioritized``
  (:class:`PrioritizedSampler`, priority = the reward-head error of the row, updated by
  the trainer through ``update_tensordict_priority``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import PrioritizedSampler, RandomSampler

PRIORITY_KEY = "td_error"  #: the reward-head error of a row (prioritised sampling)
BUFFER_KEYS = ("storage", "capacity", "sampler", "alpha", "beta", "batch_size", "dir")


def make_replay_buffer(cfg: Mapping, *, run_dir: str | os.PathLike | None = None) -> TensorDictReplayBuffer:
    """A :class:`TensorDictReplayBuffer` from a ``buffer`` config.

    Keys (configs/buffer/*.yaml; every key is read): ``storage`` (memmap | tensor),
    ``capacity`` (rows), ``sampler`` (uniform | prioritized), ``alpha`` and ``beta``
    (prioritised-replay exponents), ``batch_size`` (rows per ``sample()``), ``dir`` (memmap
    folder; relative paths are taken under ``run_dir``; null: ``run_dir/buffer``).
    """
    cfg = dict(cfg)
    unknown = sorted(set(cfg) ^ set(BUFFER_KEYS))
    if unknown:
        raise ValueError(f"buffer: keys {unknown} do not match the expected {list(BUFFER_KEYS)}")
    capacity = int(cfg["capacity"])
    if capacity < 1:
        raise ValueError(f"buffer.capacity must be >= 1, got {capacity}")
    if cfg["storage"] == "memmap":
        folder = Path(cfg["dir"] or "buffer")
        if not folder.is_absolute():
            if run_dir is None:
                raise ValueError("buffer.storage=memmap with a relative buffer.dir needs a run folder")
            folder = Path(run_dir) / folder
        storage = LazyMemmapStorage(capacity, scratch_dir=str(folder), existsok=True)
    elif cfg["storage"] == "tensor":
        storage = LazyTensorStorage(capacity)
    else:
        raise ValueError(f"buffer.storage must be 'memmap' or 'tensor', got {cfg['storage']!r}")
    if cfg["sampler"] == "uniform":
        sampler = RandomSampler()
    elif cfg["sampler"] == "prioritized":
        sampler = PrioritizedSampler(capacity, alpha=float(cfg["alpha"]), beta=float(cfg["beta"]))
    else:
        raise ValueError(f"buffer.sampler must be 'uniform' or 'prioritized', got {cfg['sampler']!r}")
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=int(cfg["batch_size"]), priority_key=PRIORITY_KEY)


def reward_head_error(td, metrics) -> torch.Tensor:
    """Per-row priority [B]: mean over metrics and candidates of |sigmoid(logit) - label|."""
    errs = [(torch.sigmoid(td.get(("plan", "metric_logit", m)).detach()) - td.get(("candidates", m))).abs().mean(-1) for m in metrics]
    return torch.stack(errs, -1).mean(-1)
