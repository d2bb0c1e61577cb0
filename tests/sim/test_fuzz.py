"""Fuzz: generated bad scenes and plans into ``validate`` and the scorer (issue 13).

Every mutation below breaks the contract of :mod:`idol_rl.data.keys` (a key dropped, a shape
or dtype changed, a NaN / inf written, the batch dimensions changed) or of the scorer's
plans. Each must be refused with a documented error (``SceneValidationError``, ValueError
or TypeError, naming the key), never crash deep inside nor be accepted. A second test feeds
valid but extreme scenes (empty maps, no objects, far-away or huge coordinates, every mask
off) through the whole scorer: the sub-metrics must come out finite and in [0, 1].
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from idol_rl.data import validate
from idol_rl.data.keys import SCENE_KEYS
from idol_rl.data.validate import SceneValidationError
from idol_rl.sim import PDMScorer
from idol_rl.sim.scorer import _NEEDED
from tests.sim.builders import random_plans, random_scene, stack_scenes

DOCUMENTED = (SceneValidationError, ValueError, TypeError)
SCORER = PDMScorer("v1")
_RNG = np.random.default_rng(21)
BASE = stack_scenes([random_scene(_RNG, 0)])
PLANS = random_plans(_RNG, 2, 8.0)[None]  # [1, 2, 8, 3]
REQUIRED = sorted({s.key for s in SCENE_KEYS} & set(BASE.keys(include_nested=True, leaves_only=True)))
FLOAT_KEYS = [k for k in REQUIRED if BASE.get(k).is_floating_point()]
SCORER_KEYS = {s.key for s in _NEEDED}  # what the scorer reads (and checks); it ignores the rest
KINDS = ("drop", "extra_dim", "drop_dim", "resize", "dtype", "nan", "inf", "batch")
DTYPES = (torch.float64, torch.float16, torch.int32, torch.int64, torch.uint8, torch.bool)


def _mutate(td: TensorDict, key: tuple[str, ...], kind: str, r: int) -> TensorDict:
    """A copy of ``td`` with one contract violation at ``key``. A mutation that cannot apply
    to the entry (NaN into an integer entry, a dimension removed from a vector, a size grown
    where it is 0) becomes an extra trailing dimension instead, so every example is bad."""
    td = td.clone()
    value = td.get(key)
    if kind in ("nan", "inf") and not (value.is_floating_point() and value.numel() and key in FLOAT_KEYS):
        kind = "extra_dim"
    if kind == "drop_dim" and (value.ndim < 2 or value.shape[-1] == 0):
        kind = "extra_dim"
    dim = 1 + r % max(value.ndim - 1, 1)
    if kind == "resize" and (value.ndim < 2 or value.shape[dim] == 0):
        kind = "extra_dim"
    if kind == "drop":
        td.del_(key)
    elif kind == "extra_dim":
        _replace(td, key, value.unsqueeze(-1).repeat_interleave(2, -1))
    elif kind == "drop_dim":
        _replace(td, key, value[..., 0])
    elif kind == "resize":
        _replace(td, key, torch.cat([value, value.narrow(dim, 0, 1)], dim))
    elif kind == "dtype":
        others = [d for d in DTYPES if d != value.dtype]
        _replace(td, key, value.to(others[r % len(others)]))
    elif kind in ("nan", "inf"):
        flat = value.clone().reshape(-1)
        flat[r % flat.numel()] = float("nan") if kind == "nan" else (float("inf") if r % 2 else -float("inf"))
        _replace(td, key, flat.reshape(value.shape))
    elif kind == "batch":
        return td.unsqueeze(0) if r % 2 else torch.stack([td, td], 1)
    return td


def _replace(td: TensorDict, key, value: torch.Tensor) -> None:
    """Put ``value`` at ``key`` (its leading batch dimension is kept, so the TensorDict accepts it)."""
    td.del_(key)
    td.set(key, value)


@settings(max_examples=10_000, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large])
@given(key=st.sampled_from(REQUIRED), kind=st.sampled_from(KINDS), r=st.integers(0, 10_000))
def test_bad_scenes_are_refused_with_a_documented_error(key, kind, r):
    bad = _mutate(BASE, key, kind, r)
    name = ".".join(key)
    if kind == "batch":  # validate takes any batch shape (one scene, a batch, a dataset); the scorer wants [B]
        validate(bad)
    else:
        with pytest.raises(DOCUMENTED) as err:
            validate(bad)
        assert name in str(err.value), f"{kind} at {name}: {err.value}"
    if kind == "batch" or key in SCORER_KEYS:
        with pytest.raises(DOCUMENTED):
            SCORER(bad, PLANS)


@settings(max_examples=2_000, deadline=None, derandomize=True, database=None)
@given(kind=st.sampled_from(("shape", "nan", "dtype", "batch", "type")), r=st.integers(0, 10_000))
def test_bad_plans_are_refused_with_a_documented_error(kind, r):
    if kind == "shape":
        shapes = [(1, 2, 8), (1, 2, 7, 3), (2, 2, 8, 3), (1, 2, 8, 2), (2, 8, 3), (0, 2, 8, 3)]
        plans = torch.zeros(shapes[r % len(shapes)])
    elif kind == "nan":
        plans = PLANS.clone().reshape(-1)
        plans[r % plans.numel()] = float("nan") if r % 3 else float("inf")
        plans = plans.reshape(PLANS.shape)
    elif kind == "dtype":
        plans = PLANS.to((torch.int64, torch.int32, torch.bool)[r % 3])
    elif kind == "batch":
        plans = PLANS[None]
    else:
        plans = PLANS.numpy() if r % 2 else PLANS.tolist()
    with pytest.raises(DOCUMENTED):
        SCORER(BASE, plans)


def test_zero_candidates_give_empty_results():
    out = SCORER(BASE, torch.zeros(1, 0, 8, 3))
    assert all(out[m].shape == (1, 0) for m in (*SCORER.metric_keys, SCORER.aggregate_key))


def _extreme(td: TensorDict, kind: str, r: int) -> TensorDict:
    """A valid scene at the edges of the contract."""
    td = td.clone()
    if kind == "no_valid_objects":
        td["world", "objects", "valid"].zero_()
    elif kind == "no_valid_lanes":
        td["world", "map", "lane_valid"].zero_()
        td["world", "map", "lane_point_valid"].zero_()
    elif kind == "no_valid_areas":
        td["world", "map", "area_valid"].zero_()
        td["world", "lights", "valid"].zero_()
    elif kind == "far_map":
        td["world", "map", "lane_centerline"].add_(1e4 * (1 + r % 7))
        td["world", "route", "centerline"].add_(1e4)
    elif kind == "huge_speed":
        td["world", "ego", "velocity"].mul_(1e3)
    elif kind == "degenerate_lanes":
        td["world", "map", "lane_centerline"].zero_()
        td["world", "map", "lane_width"].zero_()
    return td


@settings(max_examples=24, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(("no_valid_objects", "no_valid_lanes", "no_valid_areas", "far_map", "huge_speed", "degenerate_lanes")),
       r=st.integers(0, 1000), scale=st.sampled_from((1.0, 1e3, -1e3)))
def test_valid_but_extreme_scenes_score_finite_values_in_the_unit_interval(kind, r, scale):
    scene = validate(_extreme(BASE, kind, r))
    plans = PLANS * scale
    try:
        out = SCORER(scene, plans)
    except DOCUMENTED:
        return
    for m in (*SCORER.metric_keys, SCORER.aggregate_key):
        v = out[m]
        assert torch.isfinite(v).all() and (v >= 0).all() and (v <= 1).all(), f"{kind}, plans x {scale}: {m} = {v}"
