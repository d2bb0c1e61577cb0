"""idol-rl ablate: the default rows are valid model switches, row selection, one table row per
variant from a tiny run (rows with equal overrides share one run; Δ paired against the default)."""

from __future__ import annotations

import json

import pytest

from idol_rl.cli import compose, main
from idol_rl.commands.ablate import select_rows, variant_folder
from idol_rl.commands.sweep import paired_differences, t_interval
from idol_rl.modules.config import load_model_config
from tests.trainers.test_sweep import TINY, shared_data_root


def test_default_rows_are_the_papers_ablations_as_valid_switches():
    cfg = compose("ablate")
    assert list(cfg) == ["run_dir", "seeds", "variants", "pretrain", "rows"]
    assert cfg.seeds == [0, 1, 2] and cfg.variants is None and cfg.pretrain == []
    rows = select_rows(cfg.rows, None)
    labels = [r["label"] for r in rows.values()]
    assert len(set(labels)) == len(labels) and all(isinstance(r["paper_pdms"], float) for r in rows.values())
    assert [n for n, r in rows.items() if not r["overrides"]] == ["iterations_2", "dual_branch", "mln_fusion"]
    assert all(o.startswith("model.") for r in rows.values() for o in r["overrides"])
    # each row is a valid model config (its cross-field checks pass) with the switch the label says
    switched = {name: load_model_config("idol_small", [o.removeprefix("model.") for o in r["overrides"]]) for name, r in rows.items()}
    assert not switched["no_idm"].idm.enabled and switched["no_idm"].refinement.iterations == 0
    assert switched["no_closed_loop"].refinement.iterations == 1 and switched["iterations_3"].refinement.iterations == 3
    assert switched["iterations_2"].refinement.iterations == 2 and switched["frames_4"].idm.frames == 4
    assert not switched["spatial_only"].refinement.global_branch and not switched["global_only"].refinement.spatial_branch
    assert {switched[n].idm.transition for n in ("future_state_only", "latent_difference")} == {"future_state_only", "latent_difference"}
    assert [switched[n].refinement.global_fusion for n in ("additive_fusion", "concat_fusion", "mln_fusion")] == ["additive", "concat_mlp", "mln"]
    assert switched["dual_branch"] == switched["iterations_2"] == load_model_config(compose("pretrain").model)


def test_row_selection_and_folders():
    rows = {"a": {"label": "A", "paper_pdms": 1.0, "overrides": []}, "b": {"label": "B", "paper_pdms": None, "overrides": ["x=1"]}}
    assert list(select_rows(rows, ["b", "a"])) == ["b", "a"]
    with pytest.raises(ValueError, match=r"variants: unknown row\(s\) \['c'\]; known: \['a', 'b'\]"):
        select_rows(rows, ["c"])
    with pytest.raises(ValueError, match="lists a row twice"):
        select_rows(rows, ["a", "a"])
    with pytest.raises(ValueError, match=r"rows.bad must hold exactly \['label', 'paper_pdms', 'overrides'\]"):
        select_rows({"bad": {"label": "x", "overides": []}}, None)
    assert variant_folder([]) == "default"
    assert variant_folder(["model.refinement.iterations=1", "model.idm.enabled=false"]) == "idm.enabled=false+refinement.iterations=1"


def test_ablate_writes_one_row_per_variant(tmp_path_factory, tmp_path, capsys):
    root = shared_data_root(tmp_path_factory)
    common = json.dumps([f"data.root={root}", *TINY, "eval.baselines=false"]).replace(" ", "")
    run = tmp_path / "abl"
    assert main(["ablate", f"run_dir={run}", "seeds=[0]", "variants=[no_idm,iterations_2,dual_branch]", f"pretrain={common}"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"ablation folder: {run}"
    report = json.loads((run / "report.json").read_text())
    rows = {r["name"]: r for r in report["rows"]}  # a list: the table's order
    assert list(rows) == ["no_idm", "iterations_2", "dual_branch"] and report["reference"] == "IDM + 2 iterations"
    # dual branch is the default planner too: two runs for three rows
    assert sorted(p.name for p in (run / "variants").iterdir()) == ["default", "idm.enabled=false+refinement.iterations=0"]
    seed_report = {f: json.loads((run / "variants" / f / "seed_0" / "pretrain" / "report.json").read_text())["idol (ours)"]
                   for f in ("default", "idm.enabled=false+refinement.iterations=0")}
    for name, folder in (("no_idm", "idm.enabled=false+refinement.iterations=0"), ("iterations_2", "default"), ("dual_branch", "default")):
        assert {m: e["values"] for m, e in rows[name]["metrics"].items()} == {m: [v] for m, v in seed_report[folder].items()}
        assert rows[name]["wall_s"] > 0 and rows[name]["train_s_per_seed"] > 0
    delta = t_interval(paired_differences([seed_report["idm.enabled=false+refinement.iterations=0"]["pdms"]], [seed_report["default"]["pdms"]]))
    assert rows["no_idm"]["delta"] == delta.to_json() and rows["iterations_2"]["delta"] is None
    # the selection diagnostics of each seed's diagnostics.json
    selection = json.loads((run / "variants" / "default" / "seed_0" / "pretrain" / "diagnostics.json").read_text())
    selection = selection["planners"]["idol (ours)"]["selection"]
    assert {c: e["values"] for c, e in rows["iterations_2"]["selection"].items()} == {
        "oracle": [selection["oracle"]], "top-1 regret": [selection["regret"]], "oracle picked %": [selection["oracle_pick"]]}
    assert selection["regret"] == pytest.approx(selection["oracle"] - seed_report["default"]["pdms"])
    md = (run / "report.md").read_text()
    table = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| variant")]
    assert [ln.split(" | ")[0] for ln in table] == ["| no IDM", "| IDM + 2 iterations", "| dual branch"]
    assert "Student-t" not in md and "one seed ([0])" in md  # one seed: means only
    assert "| 87.3 |" in table[0] and "(reference)" in table[1]
    header = next(ln for ln in md.splitlines() if ln.startswith("| variant"))
    assert header.split(" | ")[-6:-3] == ["oracle", "top-1 regret", "oracle picked %"]
    assert f"| {100 * selection['regret']:.1f} | {100 * selection['oracle_pick']:.1f} |" in table[1]
