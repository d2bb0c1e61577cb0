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
from idol_rl.sim.metrics import ego_boxes
from tests.sim.builders import random_plans, random_scene, stack_scenes
from tests.sim.reference import score_reference, score_reference_human_filtered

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


KINK_DEG = 60.0  # joins sharper than this: shapely's buffer != the union of edge corridors
KINK_MARGIN = 4.0  # m: pairs whose ego corners come this close to such a join are reported apart


def kinks(scene) -> torch.Tensor:
    """[n, 2] interior centreline vertices of a scene where a lane piece turns by more than
    KINK_DEG (the world writes a few pieces whose last point doubles back)."""
    mp = scene["world", "map"]
    c = mp["lane_centerline"].double()
    v = mp["lane_point_valid"] & mp["lane_valid"][..., None]
    d = c[:, 1:] - c[:, :-1]
    ev = v[:, 1:] & v[:, :-1]
    h = torch.atan2(d[..., 1], d[..., 0])
    turn = torch.remainder(h[:, 1:] - h[:, :-1] + math.pi, 2 * math.pi) - math.pi
    sharp = (turn.abs() > math.radians(KINK_DEG)) & ev[:, 1:] & ev[:, :-1]
    return c[:, 1:-1][sharp]


def compare(version: str, scenes, plans: torch.Tensor, *, previous: torch.Tensor | None = None, label: str = "",
            human_filter: bool = False) -> dict[str, tuple[int, int]]:
    """Per metric (agreeing pairs, compared pairs) over the pairs away from centreline kinks;
    prints those figures and the ones of all pairs. ``human_filter``: v2 with NAVSIM's human
    filter on both sides (else off: every sub-metric as the proposal scores it)."""
    scorer = PDMScorer(version, human_filter=human_filter)
    reference = score_reference_human_filtered if human_filter else score_reference
    pdm = scorer.pdm_closed_states(scenes)  # [B, 41, 3]: the EP normaliser NAVSIM tracks
    plans = torch.cat([plans, pdm[:, None, 5::5]], 1)  # PDM-Closed's plan scored as a candidate too
    b, k = plans.shape[:2]
    kw = {} if previous is None else {"previous_trajectory": previous}
    ours = scorer(scenes, plans, pdm_closed=pdm, return_states=True, **kw)
    corners = ego_boxes(ours["states"].double())[2].flatten(2, 3)  # [B, K, 164, 2]
    keys = scorer.metric_keys + (scorer.aggregate_key,)
    agree = {m: [0, 0] for m in keys}  # away from kinks
    agree_all = {m: 0 for m in keys}
    classes: dict[str, list] = {}
    for i in range(b):
        scene = scenes[i]
        kk = kinks(scene)
        near = torch.zeros(k, dtype=torch.bool)
        if kk.numel():
            near = torch.cdist(corners[i], kk[None].expand(k, -1, -1)).amin((1, 2)) < KINK_MARGIN
            near |= near[-1].clone()  # PDM-Closed (the last row) normalises every EP of the scene
        for j in range(k):
            prev = None if previous is None else previous[i]
            ref = reference(scene, plans[i, j], pdm[i], prev) if human_filter else reference(scene, plans[i, j], pdm[i], version, prev)
            for m in keys:
                ok = abs(float(ref[m]) - float(ours[m][i, j])) <= TOLERANCE.get(m, 1e-6)
                agree_all[m] += ok
                if not near[j]:
                    agree[m][0] += ok
                    agree[m][1] += 1
                if not ok:
                    classes.setdefault(m, []).append((i, j, "near kink" if near[j] else "", float(ref[m]), float(ours[m][i, j])))
    n = b * k
    compared = agree[keys[0]][1]
    print(f"\nagreement {label} {version}: {n} scene x proposal pairs, {n - compared} of them within {KINK_MARGIN} m of a centreline kink")
    for m in keys:
        a, c = agree[m]
        print(f"  {m:8s} away from kinks {a / max(c, 1):.4%} of {c}   all pairs {agree_all[m] / n:.4%} ({n - agree_all[m]} disagree)"
              f"{'  e.g. ' + str(classes[m][:3]) if m in classes else ''}")
    return agree


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_agreement_on_hand_built_scenes(version):
    rng = np.random.default_rng({"v1": 11, "v2": 12}[version])
    scenes = stack_scenes([random_scene(rng, i) for i in range(12)])
    plans = proposals(scenes, rng, 10)
    previous = previous_plans(scenes) if version == "v2" else None
    counts = compare(version, scenes, plans, previous=previous, label="hand-built")
    assert all(c == 132 for _, c in counts.values())  # the hand-built maps have no kinks
    assert min(a / c for a, c in counts.values()) >= AGREEMENT, counts


def test_agreement_with_the_human_filter_on_hand_built_scenes():
    """v2 as NAVSIM scores it by default: the human filter on, the human scored alone and
    without its past."""
    rng = np.random.default_rng(13)
    scenes = stack_scenes([random_scene(rng, i) for i in range(12)])
    plans = proposals(scenes, rng, 10)
    counts = compare("v2", scenes, plans, previous=previous_plans(scenes), label="hand-built, human filter", human_filter=True)
    assert min(a / c for a, c in counts.values()) >= AGREEMENT, counts




@pytest.mark.slow
@pytest.mark.parametrize("version", ["v1", "v2"])
def test_agreement_on_the_highway_world(version):
    """>= 2,000 compared pairs per version: 80 world scenes x (31 proposals + PDM-Closed),
    minus the pairs that pass near a centreline kink (reported separately: there shapely's
    flat-cap buffer and the contract's union-of-edge-corridors wording differ)."""
    from idol_rl.worlds.highway import generate_scenes

    scenes, _ = generate_scenes(80, seed={"v1": 101, "v2": 202}[version])
    rng = np.random.default_rng(3)
    plans = proposals(scenes, rng, 31)
    total = {}
    quarter = scenes.batch_size[0] // 4
    for q in range(4):
        part = slice(q * quarter, (q + 1) * quarter)
        sc = scenes[part].clone()
        previous = previous_plans(sc) if (q % 2 and version == "v2") else None
        for m, (a, c) in compare(version, sc, plans[part], previous=previous, label=f"highway world part {q}").items():
            total[m] = (total.get(m, (0, 0))[0] + a, total.get(m, (0, 0))[1] + c)
    print(f"\nhighway world {version} total (away from kinks):", {m: f"{a / c:.4%} of {c}" for m, (a, c) in total.items()})
    assert min(c for _, c in total.values()) >= 2000
    assert min(a / c for a, c in total.values()) >= AGREEMENT, total
