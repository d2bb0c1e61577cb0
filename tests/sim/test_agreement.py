"""Agreement of the batched scorer with the independent per-trajectory shapely reference
(tests/sim/reference) on random scenes x proposals, sub-metric by sub-metric.

Proposals per scene: the expert, perturbed experts, fixed "anchor" plans, random plans and
PDM-Closed itself. Scenes: the embedded highway world (slow test, >= 2,000 scene x proposal
pairs per version) and randomised hand-built scenes (fast test). The figures are printed
(``pytest -s``); every sub-metric must agree on >= 99.5 % of the pairs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from idol_rl.data.keys import CURRENT_INDEX, PLAN_STEPS, PLAN_STRIDE
from idol_rl.sim import PDMScorer
from tests.sim.builders import random_plans, random_scene, stack_scenes
from tests.sim.reference import score_reference

AGREEMENT = 0.995
TOLERANCE = {"ep": 1e-3, "pdms": 1e-3, "epdms": 1e-3}  # continuous values; the rest are exact


def anchor_plans() -> torch.Tensor:
    """[12, 8, 3] fixed plans: 4 speeds x (straight, gentle left, gentle right)."""
    t = np.arange(1, 41) * 0.1
    plans = []
    for v in (0.0, 5.0, 10.0, 15.0):
        for yaw_rate in (0.0, 0.06, -0.06):
            h = yaw_rate * t
            x = np.cumsum(v * np.cos(h) * 0.1)
            y = np.cumsum(v * np.sin(h) * 0.1)
            plans.append(np.stack([x, y, h], -1)[4::5])
    return torch.tensor(np.array(plans), dtype=torch.float32)


def proposals(scenes, rng: np.random.Generator, per_scene: int) -> torch.Tensor:
    """[B, per_scene, 8, 3]: expert, 3 perturbed experts, anchors and random plans."""
    b = scenes.batch_size[0]
    expert = scenes["expert", "trajectory"]  # [B, 8, 3]
    anchors = anchor_plans()
    out = []
    for i in range(b):
        speed = float(scenes["world", "ego", "velocity"][i, CURRENT_INDEX, 0])
        noise = torch.tensor(rng.normal(0, [0.8, 0.4, 0.05], size=(3, PLAN_STEPS, 3)), dtype=torch.float32)
        ramp = torch.linspace(0.25, 1.0, PLAN_STEPS)[None, :, None]
        rows = [expert[i : i + 1], expert[i][None] + noise * ramp]
        rows.append(anchors[rng.choice(len(anchors), size=4, replace=False)])
        rows.append(random_plans(rng, per_scene - 8, speed))
        out.append(torch.cat(rows)[:per_scene])
    return torch.stack(out)


def previous_plans(scenes) -> torch.Tensor:
    """[B, 8, 3]: the logged ego poses at t = 0.0 .. 3.5 s (a previous plan that was followed)."""
    pose = scenes["world", "ego", "pose"]
    return pose[:, CURRENT_INDEX : CURRENT_INDEX + PLAN_STEPS * PLAN_STRIDE : PLAN_STRIDE]


def compare(version: str, scenes, plans: torch.Tensor, *, previous: torch.Tensor | None = None, label: str = "") -> dict[str, float]:
    scorer = PDMScorer(version)
    pdm = scorer.pdm_closed(scenes)
    plans = torch.cat([plans, pdm[:, None]], 1)  # PDM-Closed scored as a candidate too
    b, k = plans.shape[:2]
    kw = {} if previous is None else {"previous_trajectory": previous}
    ours = scorer(scenes, plans, pdm_closed=pdm, **kw)
    keys = scorer.metric_keys + (scorer.aggregate_key,)
    agree = {m: 0 for m in keys}
    classes: dict[str, list] = {}
    for i in range(b):
        scene = scenes[i]
        for j in range(k):
            ref = score_reference(scene, plans[i, j], pdm[i], version, None if previous is None else previous[i])
            for m in keys:
                ok = abs(float(ref[m]) - float(ours[m][i, j])) <= TOLERANCE.get(m, 1e-6)
                agree[m] += ok
                if not ok:
                    classes.setdefault(m, []).append((i, j, float(ref[m]), float(ours[m][i, j])))
    n = b * k
    rates = {m: agree[m] / n for m in keys}
    print(f"\nagreement {label} {version} over {n} scene x proposal pairs:")
    for m in keys:
        print(f"  {m:8s} {rates[m]:.4%}  ({n - agree[m]} disagree){'  e.g. ' + str(classes[m][:3]) if m in classes else ''}")
    return rates


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_agreement_on_hand_built_scenes(version):
    rng = np.random.default_rng({"v1": 11, "v2": 12}[version])
    scenes = stack_scenes([random_scene(rng, i) for i in range(12)])
    plans = proposals(scenes, rng, 10)
    previous = previous_plans(scenes) if version == "v2" else None
    rates = compare(version, scenes, plans, previous=previous, label="hand-built")
    assert min(rates.values()) >= AGREEMENT, rates


@pytest.mark.slow
@pytest.mark.parametrize("version", ["v1", "v2"])
def test_agreement_on_the_highway_world(version):
    """>= 2,000 pairs per version: 64 world scenes x (31 proposals + PDM-Closed)."""
    from idol_rl.worlds.highway import generate_scenes

    scenes, _ = generate_scenes(64, seed={"v1": 101, "v2": 202}[version])
    rng = np.random.default_rng(3)
    plans = proposals(scenes, rng, 31)
    total: dict[str, float] = {}
    half = scenes.batch_size[0] // 2
    for part, prev in ((slice(0, half), False), (slice(half, None), True)):
        sc = scenes[part].clone()
        previous = previous_plans(sc) if (prev and version == "v2") else None
        rates = compare(version, sc, plans[part], previous=previous, label="highway world")
        for m, r in rates.items():
            total[m] = total.get(m, 0.0) + r / 2
    assert plans.shape[0] * (plans.shape[1] + 1) >= 2000
    assert min(total.values()) >= AGREEMENT, total
    assert not math.isnan(sum(total.values()))
