"""Reward-learning diagnostics: the metric helpers on known answers, the diagnostics of a tiny
planner (and of an oracle one) on a tiny world, the report files."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torch import nn

from idol_rl.data import load_scenes
from idol_rl.data.keys import Family
from idol_rl.evaluation import (
    PDM_CLOSED,
    auc,
    average_ranks,
    brier,
    constant_velocity,
    diagnose,
    evaluate_agents,
    head_diagnostics,
    human_log,
    planner_agent,
    score_scenes,
    selection_diagnostics,
    spearman,
)
from idol_rl.evaluation.diagnostics import nanmean, positive_labels
from idol_rl.sim import PDMScorer

nan = math.nan


# --- helpers on known answers -------------------------------------------------------------
def test_average_ranks_share_ties_along_the_last_dim():
    x = torch.tensor([[3.0, 1.0, 1.0, 2.0], [5.0, 5.0, 5.0, 5.0], [0.0, -1.0, 7.0, 0.0]])
    expected = torch.tensor([[4.0, 1.5, 1.5, 3.0], [2.5, 2.5, 2.5, 2.5], [2.5, 1.0, 4.0, 2.5]], dtype=torch.float64)
    torch.testing.assert_close(average_ranks(x), expected)
    gen = torch.Generator().manual_seed(0)
    y = torch.randint(0, 4, (5, 9), generator=gen).float()
    for row, ranks in zip(y, average_ranks(y), strict=True):
        torch.testing.assert_close(ranks, torch.from_numpy(stats.rankdata(row.numpy())))


def test_auc_known_answers():
    pos = torch.tensor([False, False, True, True])
    assert float(auc(torch.tensor([1.0, 2.0, 3.0, 4.0]), pos)) == 1.0  # perfect ranking
    assert float(auc(torch.tensor([4.0, 3.0, 2.0, 1.0]), pos)) == 0.0  # reversed
    assert float(auc(torch.ones(4), pos)) == 0.5  # all tied
    assert float(auc(torch.tensor([0.1, 0.4, 0.35, 0.8]), pos)) == 0.75  # one of four pairs misordered
    assert float(auc(torch.tensor([0.1, 0.5, 0.5, 0.9]), pos)) == 0.875  # a tie across the classes counts 1/2
    assert math.isnan(auc(torch.tensor([1.0, 2.0]), torch.tensor([True, True])))  # one class only
    rows = auc(torch.tensor([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0], [1.0, 1.0, 1.0]]), torch.tensor([[0, 0, 1], [0, 0, 1], [1, 1, 1]]))
    torch.testing.assert_close(rows, torch.tensor([1.0, 0.0, nan], dtype=torch.float64), equal_nan=True)


def test_auc_equals_the_pairwise_definition_with_ties():
    gen = torch.Generator().manual_seed(1)
    score = torch.randint(0, 5, (200,), generator=gen).float()
    positive = torch.rand(200, generator=gen) < 0.3
    sp, sn = score[positive][:, None], score[~positive][None]
    expected = float(((sp > sn).double() + 0.5 * (sp == sn).double()).mean())
    assert float(auc(score, positive)) == pytest.approx(expected, abs=1e-12)


def test_brier_spearman_nanmean_positives():
    assert brier(torch.tensor([1.0, 0.0, 0.5]), torch.tensor([1.0, 1.0, 0.5])) == pytest.approx(1 / 3)
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0], [2.0, 2.0, 2.0, 2.0]])
    y = torch.tensor([[1.0, 8.0, 27.0, 64.0], [4.0, 3.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0]])
    torch.testing.assert_close(spearman(x, y), torch.tensor([1.0, -1.0, nan], dtype=torch.float64), equal_nan=True)
    gen = torch.Generator().manual_seed(2)
    a, b = torch.randint(0, 4, (12,), generator=gen).float(), torch.randint(0, 4, (12,), generator=gen).float()
    assert float(spearman(a, b)) == pytest.approx(stats.spearmanr(a.numpy(), b.numpy()).statistic, abs=1e-12)
    assert nanmean(torch.tensor([1.0, nan, 3.0])) == 2.0 and math.isnan(nanmean(torch.tensor([nan])))
    label = torch.tensor([0.0, 0.5, 1.0, 0.7])
    assert positive_labels("nc", label).tolist() == [False, False, True, False]
    assert positive_labels("ep", label).tolist() == [False, True, True, True]


def test_selection_diagnostics_on_a_hand_made_case():
    # 3 scenes x 3 candidates; v1 multipliers nc, dac
    pdms = torch.tensor([[0.9, 0.2, 0.9], [0.0, 0.8, 0.5], [0.0, 0.6, 0.3]])
    nc = torch.tensor([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    dac = torch.tensor([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
    cand = TensorDict({"pdms": pdms, "nc": nc, "dac": dac}, batch_size=[3, 3])
    s = selection_diagnostics(cand, torch.tensor([2, 0, 0]), "pdms", "v1")
    assert s["candidates"] == 3
    assert s["oracle"] == pytest.approx((0.9 + 0.8 + 0.6) / 3) and s["chosen"] == pytest.approx(0.9 / 3)
    assert s["regret"] == pytest.approx((0.0 + 0.8 + 0.6) / 3)
    assert s["oracle_pick"] == pytest.approx(1 / 3)  # scene 0: a tie with the best counts
    # scene 1's chosen candidate has NC = 0 (and DAC = 0: the first multiplier names it), scene 2's DAC = 0
    assert s["regret_by_failure"] == pytest.approx({"nc": 0.8 / 3, "dac": 0.6 / 3, "other": 0.0})
    assert s["regret_share"] == pytest.approx({"nc": 0.8 / 1.4, "dac": 0.6 / 1.4, "other": 0.0})
    assert s["scenes_by_failure"] == {"nc": 1, "dac": 1, "other": 1}
    assert sum(s["regret_by_failure"].values()) == pytest.approx(s["regret"])


def test_head_diagnostics_against_a_prior():
    label = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    logit = torch.tensor([[3.0, -3.0, 2.0], [-1.0, 1.0, 2.0]])  # ranks every scene right
    prior = torch.tensor([0.9, 0.1, 0.5])  # anchor 0 is usually good: wrong in scene 1
    h = head_diagnostics(logit, label, "dac", prior)
    assert h["auc"] == 1.0 and h["auc_within"] == 1.0 and h["scenes_with_both"] == 2
    assert h["positive"] == "label == 1" and h["positive_rate"] == pytest.approx(4 / 6)
    p = h["prior"]
    assert p["auc_within"] == pytest.approx((1.0 + 0.0) / 2)  # scene 0 right, scene 1 reversed
    assert p["brier"] == pytest.approx(float(((prior[None] - label) ** 2).mean()))
    assert h["brier"] == pytest.approx(float(((torch.sigmoid(logit) - label) ** 2).mean()))
    with pytest.raises(ValueError, match=r"prior expected shape \[3\], got \[2\]"):
        head_diagnostics(logit, label, "dac", prior[:2])
    with pytest.raises(ValueError, match=r"must both be \[N, K\]"):
        head_diagnostics(logit[0], label[0], "dac")


# --- a tiny world ------------------------------------------------------------------------
class OraclePlanner(nn.Module):
    """A fake planner that scores its own 16 candidates (constant velocity at 0 .. 1.4 x the speed
    and the expert)
    with the scorer and selects the best: its fused score is the true PDMS, its metric logits
    the true sub-metrics (clamped logit)."""

    def __init__(self, scorer: PDMScorer, metrics):
        super().__init__()
        self.scorer, self.metrics = scorer, tuple(metrics)
        self.in_keys = ["world", "expert", "obs"]

    def forward(self, td):
        b = td.shape[0]
        cv = constant_velocity(td)  # [B, 8, 3]
        cand = torch.stack([cv * (0.1 * f) for f in range(15)] + [human_log(td)], 1)  # [B, 16, 8, 3]
        scores = self.scorer(td, cand, pdm_closed=self.scorer.pdm_closed(td))
        plan = {"trajectory": cand, "score": scores["pdms"], "imitation_logit": -(cand - human_log(td)[:, None]).norm(dim=(-1, -2)),
                "selected": cand[torch.arange(b), scores["pdms"].argmax(-1)],
                "metric_logit": {m: torch.logit(scores[m].clamp(1e-3, 1 - 1e-3)) for m in self.metrics}}
        return TensorDict({"plan": plan}, batch_size=[b])


@pytest.fixture(scope="module")
def tiny(small_dataset):
    """8 scenes of the shared dataset with random camera / LiDAR (the diagnostics only need the
    planner's outputs), a 16-anchor idol_small planner, the v1 scorer, a prior."""
    scenes = load_scenes(small_dataset[0])[:8]
    gen = torch.Generator().manual_seed(0)
    features = TensorDict({"obs": {"camera": torch.randint(0, 255, (8, 3, 32, 128), generator=gen, dtype=torch.uint8),
                                   "lidar": torch.rand(8, 1, 64, 64, generator=gen)}}, batch_size=[8])
    from idol_rl.modules import IDOLPlanner

    torch.manual_seed(0)
    anchors = torch.cumsum(torch.rand(16, 8, 3, generator=gen) * torch.tensor([2.0, 0.1, 0.01]), 1)
    planner = IDOLPlanner.from_config("idol_small", anchors=anchors)
    scorer = PDMScorer("v1")
    prior = {m: torch.rand(16, generator=gen) for m in planner.metrics}
    agents = {"planner": planner_agent(planner), "oracle": planner_agent(OraclePlanner(scorer, planner.metrics)),
              "cv": constant_velocity, "pdm": PDM_CLOSED}
    scores = score_scenes(scenes, features, agents, scorer, batch_size=3, candidates=True)
    return scenes, features, agents, scorer, prior, scores, diagnose(scenes, scores, scorer, prior)


def test_candidate_scores_agree_with_scoring_the_selected_plan(tiny):
    scenes, features, agents, scorer, _, scores, evaluation = tiny
    # the selected trajectories scored alone (the first 4 scenes: one batch)
    plain = evaluate_agents(scenes[:4], features[:4], {"planner": agents["planner"]}, scorer, batch_size=4)
    for m, v in plain["planner"].items():
        assert float(scores["planner"][m][:4].mean()) == pytest.approx(v, abs=1e-5), m
    td = scores["planner"]
    assert td["candidates", "pdms"].shape == (8, 16) and td["plan", "metric_logit", "nc"].shape == (8, 16)
    torch.testing.assert_close(td["chosen"], td["plan", "score"].argmax(-1))


def test_planner_selection_is_consistent(tiny):
    _, _, _, _, _, scores, evaluation = tiny
    diag = evaluation.diagnostics
    for name in ("planner", "oracle"):
        td = scores[name]
        oracle = td["candidates", "pdms"].amax(-1)
        assert bool((oracle >= td["pdms"]).all())
        s = diag["planners"][name]["selection"]
        assert s["regret"] == pytest.approx(s["oracle"] - s["chosen"], abs=1e-6)
        assert s["chosen"] == pytest.approx(evaluation.table[name]["pdms"], abs=1e-6)
        assert 0.0 <= s["oracle_pick"] <= 1.0
        assert sum(s["regret_by_failure"].values()) == pytest.approx(s["regret"], abs=1e-9)
        assert sum(s["scenes_by_failure"].values()) == 8
    o = diag["planners"]["oracle"]
    assert o["selection"]["oracle_pick"] == 1.0 and o["selection"]["regret"] == 0.0
    assert o["ranking"]["spearman_score"] == pytest.approx(1.0)
    for m, h in o["heads"].items():  # logits of the true labels rank them perfectly
        assert h["scenes_with_both"] == 0 or h["auc_within"] == 1.0, m
    assert set(diag["planners"]) == {"planner", "oracle"}  # the plain agents have no candidates
    assert set(diag["planners"]["planner"]["heads"]) == {"nc", "dac", "ep", "ttc", "comfort"}


def test_per_family_and_per_scene_figures_add_up(tiny, tmp_path):
    scenes, _, agents, _, _, _, evaluation = tiny
    fams = evaluation.diagnostics["families"]
    present = {Family(int(f)).name.lower() for f in scenes["meta", "family"]}
    for name, rows in fams.items():
        assert set(rows) == present
        assert sum(r["scenes"] for r in rows.values()) == 8
        for m in ("nc", "ep", "pdms"):
            weighted = sum(r["scenes"] * r[m] for r in rows.values()) / 8
            assert weighted == pytest.approx(evaluation.table[name][m], abs=1e-6), (name, m)
    assert "regret" in fams["planner"][next(iter(present))] and "regret" not in fams["cv"][next(iter(present))]

    paths = evaluation.write(tmp_path, "t")
    assert set(paths) == {"report.md", "report.json", "diagnostics.json", "per_scene.csv"}
    report = json.loads(paths["report.json"].read_text())
    assert report == evaluation.table  # what existing readers see: agent -> metric -> value
    assert set(report) == set(agents) and all(set(r) == {"nc", "dac", "ep", "ttc", "comfort", "pdms"} for r in report.values())
    json.loads(paths["diagnostics.json"].read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    md = paths["report.md"].read_text()
    assert md.index("| agent | nc |") < md.index("Planner selection") < md.index("Reward heads") < md.index("pdms per family")
    rows = list(csv.DictReader(paths["per_scene.csv"].open()))
    assert len(rows) == len(agents) * 8
    planner_rows = [r for r in rows if r["agent"] == "planner"]
    assert [int(r["scene_index"]) for r in planner_rows] == list(range(8))
    assert [int(r["scene_id"]) for r in planner_rows] == scenes["meta", "scene_id"].tolist()
    mean = sum(float(r["pdms"]) for r in planner_rows) / 8
    assert mean == pytest.approx(evaluation.table["planner"]["pdms"], abs=1e-5)
    for r in planner_rows:
        assert float(r["regret"]) == pytest.approx(float(r["oracle_pdms"]) - float(r["pdms"]), abs=2e-6)
        assert 0 <= int(r["chosen"]) < 16
    assert all(r["chosen"] == "" for r in rows if r["agent"] == "cv")


def test_errors_name_what_is_wrong(tiny):
    scenes, _, _, scorer, prior, scores, _ = tiny
    with pytest.raises(ValueError, match=r"scores\['planner'\] has batch size \[4\], the scenes \[8\]"):
        diagnose(scenes, {"planner": scores["planner"][:4]}, scorer)
    with pytest.raises(KeyError, match="the prior lacks the heads"):
        diagnose(scenes, {"planner": scores["planner"]}, scorer, {"nc": prior["nc"]})
    no_candidates = {"planner": scores["planner"].exclude("chosen", "candidates")}
    assert diagnose(scenes, no_candidates, scorer).diagnostics["planners"] == {}
