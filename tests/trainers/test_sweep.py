"""idol-rl sweep: the statistics on known values, a 2-seed sweep on a tiny world (per-seed values
equal each run's report, determinism, a rerun reuses finished seeds), strict overrides."""

from __future__ import annotations

import json
import math

import pytest
from scipy import stats

from idol_rl.cli import compose, main
from idol_rl.commands.sweep import (
    agent_rows,
    other_values,
    paired_differences,
    run_sweep,
    summarize_stage,
    t_interval,
)

TINY = ["data.train_scenes=8", "data.seed=5", "data.test_scenes=2", "model.num_anchors=8", "data.workers=1", "progress=false", "logger=none",
        "threads=1", "buffer.batch_size=4", "eval.batch_size=2", "eval.ego_mlp_steps=5", "train.warmup_steps=1",
        "train.steps=3", "train.log_every=3", "train.checkpoint_every=3", "reward_stage.steps=2",
        "report.html=false"]
FINETUNE = ["train.steps=2", "collector.workers=0", "collector.batch_size=2", "buffer.batch_size=2", "collector.update_every=2",
            "logger=none", "progress=false", "threads=1", "eval.batch_size=2", "data.train_scenes=null", "report.html=false"]


def shared_data_root(tmp_path_factory):
    """One data root for the sweep and ablate tests of a session: the first run generates the
    8 train / 2 test scenes, anchors and caches there (smaller than the 24-scene session
    dataset, which would cost more to render and cache than these take to generate)."""
    root = tmp_path_factory.getbasetemp() / "sweep_data"
    root.mkdir(exist_ok=True)
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return [f"data.root={shared_data_root(tmp_path_factory)}", *TINY]


@pytest.fixture(scope="module")
def swept(tiny, tmp_path_factory):
    """A 2-seed pretrain sweep: (run_dir, report.json content)."""
    run_dir = tmp_path_factory.mktemp("sweep") / "sw"
    return run_dir, run_sweep(run_dir, [0, 1], tiny)


# statistics -----------------------------------------------------------------------------
def test_t_interval_on_known_values():
    iv = t_interval([1.0, 2.0, 3.0, 4.0])
    sem = math.sqrt(5 / 3) / 2  # sample sd sqrt(5/3) over sqrt(4)
    assert iv.mean == 2.5 and iv.values == (1.0, 2.0, 3.0, 4.0)
    assert iv.half_width == pytest.approx(3.182446305284263 * sem, rel=1e-12)  # t_{0.975, 3}
    lo, hi = stats.t.interval(0.95, 3, loc=2.5, scale=sem)
    assert (iv.mean - iv.half_width, iv.mean + iv.half_width) == pytest.approx((lo, hi), rel=1e-12)
    assert t_interval([0.0, 1.0]).half_width == pytest.approx(12.706204736174707 * 0.5)  # t_{0.975, 1} x sd / sqrt(2)
    assert t_interval([0.0, 1.0], confidence=0.9).half_width == pytest.approx(6.313751514675041 * 0.5)
    assert t_interval([0.7, 0.7, 0.7]).half_width == 0.0
    one = t_interval([0.42])
    assert one.mean == 0.42 and one.half_width is None
    assert one.to_json() == {"mean": 0.42, "ci95": None, "values": [0.42]}
    with pytest.raises(ValueError, match="no values"):
        t_interval([])
    with pytest.raises(ValueError, match="confidence"):
        t_interval([1.0, 2.0], confidence=95)


def test_paired_differences_and_their_interval():
    a, b = [0.70, 0.80, 0.90], [0.60, 0.71, 0.79]
    d = paired_differences(a, b)
    assert d == pytest.approx([0.10, 0.09, 0.11])
    iv = t_interval(d)
    assert iv.mean == pytest.approx(0.10) and iv.half_width == pytest.approx(4.302652729911275 * 0.01 / math.sqrt(3))
    # pairing removes the seed-to-seed spread both runs share: far narrower than either run's own interval
    assert iv.half_width < t_interval(a).half_width / 5
    with pytest.raises(ValueError, match="equal lengths"):
        paired_differences([1.0], [1.0, 2.0])


def test_reports_split_into_agents_and_other_numbers():
    report = {"idol (ours)": {"nc": 1.0, "pdms": 0.7}, "constant velocity": {"nc": 1, "pdms": 0.6},
              "diagnostics": {"oracle": {"pdms": 0.9}, "regret": 0.2, "note": "text", "ok": True}, "version": "x"}
    assert agent_rows(report) == {"idol (ours)": {"nc": 1.0, "pdms": 0.7}, "constant velocity": {"nc": 1.0, "pdms": 0.6}}
    assert other_values(report) == {"diagnostics/oracle/pdms": 0.9, "diagnostics/regret": 0.2}
    second = json.loads(json.dumps(report))
    second["idol (ours)"]["pdms"], second["diagnostics"]["regret"] = 0.8, 0.4
    del second["diagnostics"]["oracle"]  # only what every seed has is aggregated
    s = summarize_stage("pretrain", [report, second])
    assert s["agents"]["idol (ours)"]["pdms"]["values"] == [0.7, 0.8]
    assert list(s["agents"]) == ["idol (ours)", "constant velocity"] and list(s["agents"]["idol (ours)"]) == ["nc", "pdms"]
    assert s["other"] == {"diagnostics/regret": t_interval([0.2, 0.4]).to_json()}
    assert s["comparisons"]["idol (ours) - constant velocity"]["pdms"]["values"] == pytest.approx([0.1, 0.2])
    assert "idol (ours) - ego-status MLP" not in s["comparisons"]  # no such agent: no comparison


# the sweep --------------------------------------------------------------------------------
def test_per_seed_values_are_each_runs_report(swept):
    run_dir, out = swept
    assert out["seeds"] == [0, 1] and "finetune" not in out
    stage = out["pretrain"]
    reports = [json.loads((run_dir / f"seed_{s}" / "pretrain" / "report.json").read_text()) for s in (0, 1)]
    assert set(stage["agents"]) == set(agent_rows(reports[0]))
    for agent, metrics in stage["agents"].items():
        for m, entry in metrics.items():
            assert entry["values"] == [r[agent][m] for r in reports], (agent, m)
            iv = t_interval(entry["values"])
            assert entry["mean"] == iv.mean and entry["ci95"] == iv.half_width
            assert min(entry["values"]) <= entry["mean"] <= max(entry["values"])
    for baseline in ("constant velocity", "ego-status MLP"):
        diff = stage["comparisons"][f"idol (ours) - {baseline}"]["pdms"]
        assert diff["values"] == pytest.approx([r["idol (ours)"]["pdms"] - r[baseline]["pdms"] for r in reports])
    # the other numbers (the evaluation's diagnostics.json, where the runs write one) are aggregated too
    diagnostics = [run_dir / f"seed_{s}" / "pretrain" / "diagnostics.json" for s in (0, 1)]
    if all(p.is_file() for p in diagnostics):
        flat = [other_values({"diagnostics.json": json.loads(p.read_text())}) for p in diagnostics]
        shared = set(flat[0]) & set(flat[1])
        assert shared and shared <= set(stage["other"])
        assert all(stage["other"][k]["values"] == [f[k] for f in flat] for k in shared)
    assert json.loads((run_dir / "report.json").read_text())["pretrain"]["agents"] == json.loads(json.dumps(stage["agents"]))
    md = (run_dir / "report.md").read_text()
    assert "Student-t interval over n = 2 seeds [0, 1]" in md and "| idol (ours) - constant velocity |" in md
    assert len(stage["timing"]["total_s"]) == 2 and stage["reused_seeds"] == []


def test_rerun_reuses_finished_seeds_and_continues_a_killed_one(swept, tiny, monkeypatch):
    run_dir, first = swept
    files = [run_dir / f"seed_{s}" / "pretrain" / n for s in (0, 1) for n in ("checkpoint.pt", "report.json")]
    mtimes = [f.stat().st_mtime_ns for f in files]
    import idol_rl.trainers.pretrain as P

    real = P.pretrain
    monkeypatch.setattr(P, "pretrain", lambda cfg: pytest.fail(f"finished run {cfg.run_dir} ran again"))
    again = run_sweep(run_dir, [0, 1], tiny)
    assert again["pretrain"]["reused_seeds"] == [0, 1]
    assert [f.stat().st_mtime_ns for f in files] == mtimes
    assert again["pretrain"]["agents"] == first["pretrain"]["agents"]
    # a sweep killed while seed 1 evaluated: its checkpoint is there, its report is not
    for name in ("report.json", "timing.json"):
        (run_dir / "seed_1" / "pretrain" / name).unlink()
    calls = []
    monkeypatch.setattr(P, "pretrain", lambda cfg: calls.append(str(cfg.run_dir)) or real(cfg))
    resumed = run_sweep(run_dir, [0, 1], tiny)
    assert calls == [str(run_dir / "seed_1" / "pretrain")] and resumed["pretrain"]["reused_seeds"] == [0]
    assert resumed["pretrain"]["agents"] == first["pretrain"]["agents"]


def test_same_seed_same_numbers_and_finetune_before_after(swept, tiny, tmp_path):
    _, first = swept
    out = run_sweep(tmp_path / "again", [0], tiny, FINETUNE)  # seed 0 again, after seed 1 ran in this process
    for agent, metrics in out["pretrain"]["agents"].items():
        for m, entry in metrics.items():
            assert entry["values"] == first["pretrain"]["agents"][agent][m]["values"][:1], (agent, m)
            assert entry["ci95"] is None  # one seed: no interval
    ft = out["finetune"]
    report = json.loads((tmp_path / "again" / "seed_0" / "finetune" / "report.json").read_text())
    diff = ft["comparisons"]["idol (fine-tuned) - idol (pretrained)"]
    assert set(diff) == set(report["idol (fine-tuned)"])
    for m, entry in diff.items():
        assert entry["values"] == pytest.approx([report["idol (fine-tuned)"][m] - report["idol (pretrained)"][m]])
    md = (tmp_path / "again" / "report.md").read_text()
    assert "one seed ([0]): means only, no interval" in md and "| idol (fine-tuned) - idol (pretrained) |" in md


def test_another_configuration_in_run_dir_is_refused(swept, tiny):
    run_dir, _ = swept
    with pytest.raises(ValueError, match=r"seed_0/pretrain' holds a pretrain run of another configuration \(train.steps: 3 -> 4\)"):
        run_sweep(run_dir, [0, 1], [*tiny, "train.steps=4"])


def test_bad_overrides_name_the_key(tmp_path, capsys):
    run = f"run_dir={tmp_path / 'sw'}"
    cases = [('pretrain=["train.steps=2","train.stepz=3"]', "pretrain: bad override 'train.stepz=3' for `idol-rl pretrain`"),
             ('finetune=["collector.nope=1"]', "finetune: bad override 'collector.nope=1' for `idol-rl finetune`"),
             ('pretrain=["seed=3"]', "override 'seed=3' sets 'seed', which the sweep sets"),
             ('finetune=["checkpoint=x"]', "override 'checkpoint=x' sets 'checkpoint'"),
             ('pretrain=["train.steps"]', "pretrain: override 'train.steps' is not key=value"),
             ("seeds=[0,0]", "seeds lists a seed twice"),
             ("seeds=[]", "seeds must be a non-empty list")]
    for arg, message in cases:
        assert main(["sweep", run, arg]) == 1, arg
        assert message in capsys.readouterr().err, arg
    assert main(["sweep", "seedz=[0]"]) == 2
    assert not (tmp_path / "sw").exists()  # nothing ran, nothing was written


def test_config_keys_are_read(tmp_path, monkeypatch):
    import idol_rl.commands.sweep as S

    cfg = compose("sweep")
    assert list(cfg) == ["run_dir", "seeds", "pretrain", "finetune"]
    assert cfg.seeds == [0, 1, 2] and cfg.pretrain == [] and cfg.finetune is None
    seen = []

    def fake(run_dir, seeds, pretrain, finetune):
        seen.append((run_dir, seeds, list(pretrain), None if finetune is None else list(finetune)))
        run_dir.mkdir()
        (run_dir / "report.md").write_text("table\n")

    monkeypatch.setattr(S, "run_sweep", fake)
    assert main(["sweep", f"run_dir={tmp_path / 'a'}", "seeds=[4,5]", 'pretrain=["train.steps=1"]', 'finetune=["train.steps=2"]']) == 0
    assert main(["sweep", f"run_dir={tmp_path / 'b'}"]) == 0
    assert seen == [(tmp_path / "a", [4, 5], ["train.steps=1"], ["train.steps=2"]), (tmp_path / "b", [0, 1, 2], [], None)]
