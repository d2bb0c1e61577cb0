"""Validation of scene TensorDicts against the contract in :mod:`idol_rl.data.keys`."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import ALL_KEYS, SCENE_KEYS, KeySpec


class SceneValidationError(ValueError):
    """A scene TensorDict does not follow the contract; the message names the key."""


def _fmt(shape) -> str:
    return "[" + ", ".join(str(d) for d in shape) + "]"


def validate(
    td: TensorDictBase,
    specs: Iterable[KeySpec] | None = None,
    *,
    required: Iterable[KeySpec] | None = SCENE_KEYS,
    check_finite: bool = True,
) -> TensorDictBase:
    """Check ``td`` against the key contract and return it unchanged.

    Args:
        td: a scene TensorDict with any batch shape (``[]`` for one scene, ``[N]`` for a
            dataset, ``[B]`` for a batch).
        specs: the entries to check when present; by default every key the contract
            names (scene, sensor, candidate and plan keys).
        required: entries that must be present (default: the scene keys a world writes);
            ``None`` or ``()`` to only check what is there.
        check_finite: also reject NaN / inf in floating entries.

    Raises:
        SceneValidationError: naming the key, the expected and the actual shape or dtype,
            or the number of non-finite values found.
    """
    specs = tuple(ALL_KEYS if specs is None else specs)
    required_keys = {s.key for s in (required or ())}
    batch = tuple(td.batch_size)
    symbols: dict[str, tuple[int, str]] = {}
    problems: list[str] = []
    for spec in specs:
        if spec.key not in td.keys(include_nested=True, leaves_only=True):
            if spec.key in required_keys:
                problems.append(f"missing key '{spec.name}' (expected shape {_fmt(batch + spec.shape)}, dtype {spec.dtype})")
            continue
        value = td.get(spec.key)
        if not isinstance(value, torch.Tensor):
            problems.append(f"key '{spec.name}' holds a {type(value).__name__}, expected a tensor")
            continue
        actual = tuple(value.shape)
        expected_rank = len(batch) + len(spec.shape)
        if len(actual) != expected_rank or actual[: len(batch)] != batch:
            problems.append(f"key '{spec.name}': expected shape {_fmt(batch + spec.shape)}, got {_fmt(actual)}")
            continue
        for want, got in zip(spec.shape, actual[len(batch):], strict=True):
            if isinstance(want, int):
                if want != got:
                    problems.append(f"key '{spec.name}': expected shape {_fmt(batch + spec.shape)}, got {_fmt(actual)}")
                    break
            else:
                seen = symbols.setdefault(want, (got, spec.name))
                if seen[0] != got:
                    problems.append(
                        f"key '{spec.name}': size '{want}' is {got} but '{seen[1]}' has {want}={seen[0]} "
                        f"(shape {_fmt(actual)})"
                    )
                    break
        if value.dtype != spec.dtype:
            problems.append(f"key '{spec.name}': expected dtype {spec.dtype}, got {value.dtype}")
            continue
        if check_finite and spec.finite and value.is_floating_point():
            bad = (~torch.isfinite(value)).sum().item()
            if bad:
                nan = torch.isnan(value).sum().item()
                problems.append(f"key '{spec.name}': {bad} non-finite values ({nan} NaN, {bad - nan} inf)")
    if problems:
        raise SceneValidationError("invalid scene TensorDict:\n  " + "\n  ".join(problems))
    return td
