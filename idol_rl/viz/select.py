"""Which scenes to draw: ``scenes=N`` (the first N), a list of indices, ``worst:N`` (the N of
lowest planner aggregate) or ``regret:N`` (the N where the planner loses most to the oracle,
the best of its own K candidates)."""

from __future__ import annotations

import re
from collections.abc import Sequence

import torch

SELECTORS = ("worst", "regret")


def parse_scene_selector(spec, num_scenes: int) -> tuple[str, list[int] | int]:
    """``("indices", [i, ...])`` or ``(selector, N)`` of a ``scenes=`` value, checked against a
    split of ``num_scenes``: an int N in 1..num_scenes, a list of indices in [0, num_scenes),
    or ``"worst:N"`` / ``"regret:N"``. ValueError naming what is wrong."""
    if isinstance(spec, bool):
        raise ValueError(f"scenes={spec!r}: expected N, a list of indices, or worst:N / regret:N")
    if isinstance(spec, str) and re.fullmatch(r"\s*\d+\s*", spec):
        spec = int(spec)
    if isinstance(spec, int):
        if not 1 <= spec <= num_scenes:
            raise ValueError(f"scenes={spec}: the first N scenes need 1 <= N <= {num_scenes} (the split's scenes)")
        return "indices", list(range(spec))
    if isinstance(spec, str):
        found = re.fullmatch(r"\s*(\w+)\s*:\s*(\d+)\s*", spec)
        if not found or found.group(1) not in SELECTORS:
            raise ValueError(f"scenes='{spec}': unknown selector; use N, a list of indices, or one of "
                             f"{[s + ':N' for s in SELECTORS]}")
        count = int(found.group(2))
        if not 1 <= count <= num_scenes:
            raise ValueError(f"scenes='{spec}': N must be in 1..{num_scenes} (the split's scenes)")
        return found.group(1), count
    if isinstance(spec, Sequence):
        indices = []
        for i in spec:
            if isinstance(i, bool) or not isinstance(i, int):
                raise ValueError(f"scenes={list(spec)}: scene indices must be integers, got {i!r}")
            if not 0 <= i < num_scenes:
                raise ValueError(f"scenes={list(spec)}: scene index {i} is out of range: the split has {num_scenes} scenes (0..{num_scenes - 1})")
            indices.append(i)
        if not indices:
            raise ValueError("scenes=[]: no scene to draw")
        return "indices", indices
    raise ValueError(f"scenes={spec!r}: expected N, a list of indices, or worst:N / regret:N")


def select_scenes(selector: str, count: int, aggregate: torch.Tensor, oracle: torch.Tensor | None = None) -> list[int]:
    """The ``count`` scene indices a selector picks from per-scene planner scores: ``worst``
    by ascending ``aggregate`` [N], ``regret`` by descending ``oracle - aggregate`` [N]
    (ties: the lower index first)."""
    if selector == "worst":
        key = aggregate.double()
    elif selector == "regret":
        if oracle is None:
            raise ValueError("select_scenes('regret'): needs the oracle's per-scene aggregate")
        key = -(oracle.double() - aggregate.double())
    else:
        raise ValueError(f"unknown scene selector '{selector}' (one of {list(SELECTORS)})")
    return torch.argsort(key, stable=True)[:count].tolist()
