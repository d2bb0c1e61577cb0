"""The ``device`` key of the training and evaluation commands: where the model, its inputs, the
loss and the scorer run.

``auto`` (the default) is CUDA when torch sees a GPU, else the CPU; ``cpu``, ``cuda`` and
``cuda:N`` name one. Under ``torchrun`` (WORLD_SIZE > 1) ``auto`` and ``cuda`` give each rank
its own GPU, ``cuda:LOCAL_RANK``. Data, replay buffers and checkpoints stay on the CPU:
batches are moved to the device where a step starts, and a checkpoint holds CPU tensors only
(:func:`cpu_state`), so a run trained on a GPU resumes, fine-tunes and evaluates on a CPU and
the other way round. On the CPU nothing is moved or copied: a ``device=cpu`` run computes
exactly what it computed before the key existed.
"""

from __future__ import annotations

import os
import re
from typing import Any

import torch
from tensordict import TensorDictBase

#: what the ``device`` key accepts (for error messages and the configs' comments)
DEVICE_CHOICES = "auto | cpu | cuda | cuda:N"


def resolve_device(value: Any, key: str = "device") -> torch.device:
    """The torch device a ``device`` value names (see the module docstring). Raises ValueError
    naming ``key`` for a value outside :data:`DEVICE_CHOICES` and for CUDA without a GPU."""
    text = str(value).strip().lower()
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    if text == "cpu":
        return torch.device("cpu")
    match = re.fullmatch(r"cuda(?::(\d+))?", text)
    if match is None:
        raise ValueError(f"key '{key}' must be one of {DEVICE_CHOICES}, got {value!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"key '{key}'={value!r} but torch sees no CUDA device (torch {torch.__version__}, "
                         f"CUDA build {torch.version.cuda}): use {key}=cpu or {key}=auto")
    count = torch.cuda.device_count()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if match.group(1) is None:
        index = int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else torch.cuda.current_device()
    else:
        index = int(match.group(1))
        if world > 1:
            raise ValueError(f"key '{key}'={value!r} names one GPU for every rank of a torchrun launch (WORLD_SIZE={world}): "
                             f"use {key}=cuda (each rank takes cuda:LOCAL_RANK)")
    if index >= count:
        raise ValueError(f"key '{key}'={value!r}: cuda:{index} does not exist (torch sees {count} CUDA device(s))")
    return torch.device("cuda", index)


def to_device(td: TensorDictBase, device: torch.device) -> TensorDictBase:
    """``td`` on ``device``: itself when it is already there (no copy on the CPU), else moved,
    without blocking the host when it goes from the CPU to a GPU (a pinned source then overlaps
    the copy with the host's work; a pageable one is copied as a blocking copy would)."""
    device = torch.device(device)
    if td.device == device or (td.device is None and all(t.device == device for t in td.values(True, True))):
        return td
    return td.to(device, non_blocking=device.type == "cuda")


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of a module's first parameter (or buffer); the CPU for a module with neither."""
    for t in (*module.parameters(), *module.buffers()):
        return t.device
    return torch.device("cpu")


def cpu_state(obj: Any) -> Any:
    """``obj`` (nested dicts, lists and tuples of tensors and plain data: a checkpoint's state)
    with every tensor on the CPU. A CPU tensor is returned as itself, so a CPU run's checkpoint
    is unchanged, and so is every container holding only CPU tensors (the very object: a
    state dict keeps its ``_metadata``); a GPU run's loads with ``map_location`` anywhere."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        moved = {k: cpu_state(v) for k, v in obj.items()}
        if all(moved[k] is v for k, v in obj.items()):
            return obj
        out = type(obj)(moved)
        if hasattr(obj, "_metadata"):  # a module's state dict: load_state_dict reads its modules' versions
            out._metadata = obj._metadata
        return out
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        moved = [cpu_state(v) for v in obj]
        return obj if all(a is b for a, b in zip(moved, obj, strict=True)) else type(obj)(moved)
    return obj


def on_cpu(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` itself when it is on the CPU, else a CPU copy of it (for the CPU-side readers
    of a GPU run's planner: the report's pictures, the fine-tuning collector)."""
    import copy

    return module if module_device(module).type == "cpu" else copy.deepcopy(module).cpu()
