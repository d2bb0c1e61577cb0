"""idol-rl pretrain / finetune on a tiny world: losses fall, reports, resume equality, config strictness."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from omegaconf import OmegaConf

import idol_rl.trainers.loop as loop
from idol_rl.cli import compose, main
from idol_rl.data import DatasetError
from idol_rl.sim.scorer import SCORER_RULES
from idol_rl.trainers.common import pdm_closed_path, prepare_pdm_closed

# device=cpu: the bit-for-bit checks (resume, determinism) hold on the CPU; on a GPU machine auto would pick CUDA
TINY = ["data.test_scenes=2", "data.seed=3", "data.workers=1", "progress=false", "logger=csv", "threads=1", "device=cpu",
        "buffer.batch_size=4", "eval.batch_size=2", "eval.ego_mlp_steps=5", "train.warmup_steps=1", "train.log_every=2",
        "reward_stage.steps=3", "report.html=false"]


def tiny(data_root, run_dir, *extra):
    return [f"data.root={data_root}", "data.train_scenes=24", f"run_dir={run_dir}", *TINY, *extra]


def fixed_batch_losses(run) -> tuple[dict, dict]:
    """Every loss term on all train scenes of a run, for its initial planner (rebuilt as the run
    built it: seed, then init_heads) and for its checkpoint."""
    from omegaconf import OmegaConf

    from idol_rl.data import load_scenes
    from idol_rl.objectives import IDOLLoss
    from idol_rl.trainers.common import gather, seed_everything
    from idol_rl.trainers.pretrain import FEATURE_KEYS, SCENE_KEYS, build_planner, init_heads, prepare_data

    cfg = OmegaConf.create(json.loads((run / "config.json").read_text()))
    data = prepare_data(cfg)
    seed_everything(int(cfg.seed))
    planner = build_planner(cfg, data["anchors"])
    scenes = load_scenes(data["train"])
    rows = data["cache"]  # the metric cache's rows: what the run's buffer held
    init_heads(planner, rows, cfg)
    batch = gather(scenes, data["train_features"], rows, FEATURE_KEYS, SCENE_KEYS)
    loss = IDOLLoss.from_config(cfg.loss)

    def terms():
        planner.train()
        with torch.no_grad():
            out = loss(planner(batch.clone()))
        return {k: float(v) for k, v in out.items() if k.startswith("loss_")}

    before = terms()
    planner.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["model"], strict=True)
    return before, terms()


def test_short_pretrain_lowers_every_loss_term_and_reports(data_root, tmp_path, capsys):
    run = tmp_path / "run"
    # from the plain initialisation: init.anchor_prior / init.zero_offsets start L_im and L_off at the
    # best scene-independent values, which 16 steps on 24 scenes do not beat (tests/trainers/test_init.py)
    code = main(["pretrain", *tiny(data_root, run, "train.steps=16", "train.lr=2e-3", "train.checkpoint_every=8",
                                   "init.anchor_prior=false", "init.zero_output=false", "init.zero_offsets=false",
                                   "report.html=true", "report.gallery=1", "report.dpi=20")])
    assert code == 0
    text = capsys.readouterr().out
    out = text.strip().splitlines()
    assert out[-1] == f"run folder: {run}"
    # report.html beside report.md: its tables, curves, bars and a gallery of 1 scene per row (tests/viz/test_report.py)
    html = (run / "report.html").read_text()
    assert html.count("<table>") == (run / "report.md").read_text().count("\n|---") and "<td>idol (ours)</td>" in html
    assert html.count('src="data:image/png;base64,') == 2 + 3 and "largest regret" in html
    assert f"wrote {run / 'report.html'} in " in text and "report.html " in out[-2]
    assert json.loads((run / "timing.json").read_text())["report_html_s"] > 0
    report = json.loads((run / "report.json").read_text())
    assert set(report) == {"idol (ours)", "constant velocity", "ego-status MLP", "PDM-Closed (privileged)", "human log"}
    for row in report.values():
        assert set(row) == {"nc", "dac", "ep", "ttc", "comfort", "pdms"} and all(0 <= v <= 1 for v in row.values())
    assert "| idol (ours) |" in (run / "report.md").read_text()
    hist = json.loads((run / "losses.json").read_text())
    assert len(hist) == 16
    assert {"loss_off", "loss_off_im", "loss_im", "loss_sim", "loss_map"} <= set(hist[0])
    # every term is lower after training on one fixed batch (all 24 train scenes): the running
    # losses of 4-scene batches differ more from batch to batch than 16 steps lower L_im
    before, after = fixed_batch_losses(run)
    for k in before:
        assert after[k] < before[k], (k, before[k], after[k])
    # every loss term, the lr and the throughput reach the csv logger
    logged = {p.stem for p in (run / "csv").rglob("*.csv")}
    assert {"loss_off", "loss_off_im", "loss_im", "loss_sim", "loss_map", "lr", "scenes_per_s", "pdms"} <= logged, logged
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 16


def test_pretrain_logs_scalars_and_the_report_pictures_to_tensorboard(pretrained):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list((pretrained / "tensorboard" / "pretrain").glob("events.out.tfevents.*"))
    assert len(events) == 1
    acc = EventAccumulator(str(events[0].parent), size_guidance={"images": 0})
    acc.Reload()
    assert {"train/loss_total", "train/lr", "eval/idol (ours)/pdms"} <= set(acc.Tags()["scalars"])
    assert [e.step for e in acc.Scalars("train/loss_total")] == [2]
    images = set(acc.Tags()["images"])
    assert {"report/curves", "report/submetrics"} <= images and any(t.startswith("report/scene_") for t in images)
    bars = acc.Images("report/submetrics")[0]
    assert bars.step == 2 and (bars.width, bars.height) == (round(8 * 20), round(4.5 * 20))


FINETUNE = ["train.steps=4", "collector.batch_size=2", "collector.collect_every=1", "buffer.batch_size=2", "collector.update_every=2", "logger=csv",
            "progress=false", "threads=1", "eval.batch_size=2", "data.train_scenes=null", "report.html=false", "device=cpu"]


def finetune_spying_pushes(monkeypatch, cls, target_planner, args, *, report: bool = False) -> list[bool]:
    """Run finetune with ``cls._maybe_fallback_update`` spied: one entry per weight push, True
    when the collector's planner (``target_planner(collector)``) then equals the learner's.
    ``report``: with report.html (2 scenes per gallery row at 20 dpi)."""
    pushes = []
    original = cls._maybe_fallback_update

    def spy(self, policy_or_weights=None, *, model_id=None):
        original(self, policy_or_weights, model_id=model_id)
        pairs = zip(target_planner(self).parameters(), policy_or_weights.parameters(), strict=True)
        pushes.append(all(torch.equal(a, b) for a, b in pairs))

    monkeypatch.setattr(cls, "_maybe_fallback_update", spy)
    html = ["report.html=true", "report.gallery=2", "report.dpi=20"] if report else []
    assert main(["finetune", *args, *(a for a in FINETUNE if not (report and a.startswith("report."))), *html]) == 0
    return pushes


def test_finetune_runs_and_updates_the_collector(data_root, pretrained, tmp_path, monkeypatch):
    from idol_rl.collectors import CandidateCollector

    ft = tmp_path / "ft"
    args = [f"checkpoint={pretrained}", f"run_dir={ft}", "collector.workers=0"]
    assert finetune_spying_pushes(monkeypatch, CandidateCollector, lambda c: c.policy.planner, args, report=True) == [True, True]
    report = json.loads((ft / "report.json").read_text())
    assert set(report) == {"idol (pretrained)", "idol (fine-tuned)"}
    html = (ft / "report.html").read_text()  # before vs after
    assert "most improved by fine-tuning" in html and "(pretrained " in html
    assert html.count('src="data:image/png;base64,') == 2 + 3 * 2 and len(json.loads((ft / "losses.json").read_text())) == 4
    pre_w = torch.load(pretrained / "checkpoint.pt", weights_only=True)["model"]
    ft_w = torch.load(ft / "checkpoint.pt", weights_only=True)["model"]
    assert any(not torch.equal(pre_w[k], ft_w[k]) for k in pre_w)
    # PDM-Closed of the train split was computed once and kept next to the dataset
    pdm_file = pdm_closed_path(data_root / "highway_train_n24_s3", "v1")
    assert pdm_file.name == f"pdm_closed_v1_rules{SCORER_RULES}.pt" and pdm_file.with_suffix(".json").is_file()
    assert torch.load(pdm_file, weights_only=True).shape == (24, 41, 3)


def test_finetune_with_collector_workers_pushes_weights_to_them(pretrained, tmp_path, monkeypatch):
    """collector.workers=1: a MultiCandidateCollector gets every push (sent to its worker too;
    tests/collectors/test_multi.py checks the worker's batches) and checkpoints its batch in flight."""
    from idol_rl.collectors import MultiCandidateCollector

    args = [f"checkpoint={pretrained}", f"run_dir={tmp_path / 'ft'}", "collector.workers=1"]
    assert finetune_spying_pushes(monkeypatch, MultiCandidateCollector, lambda c: c.reference.policy.planner, args) == [True, True]
    state = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=True)
    assert state["collector"]["batches"] >= 4 and len(state["collector"]["pending"]) == 1


def test_finetune_drives_a_larger_train_split_that_contains_the_pretraining_one(data_root, pretrained, tmp_path, capsys):
    """data.train_scenes=N: the collector drives the first N scenes of the world's train split
    (generated once, no metric cache); the pretraining scenes are its first ones."""
    from idol_rl.data import load_scenes

    ft = tmp_path / "ft"
    assert main(["finetune", f"checkpoint={pretrained}", f"run_dir={ft}", "collector.workers=0", *FINETUNE, "data.train_scenes=26"]) == 0
    big = data_root / "highway_train_n26_s3"
    assert torch.load(pdm_closed_path(big, "v1"), weights_only=True).shape == (26, 41, 3)
    small, large = load_scenes(data_root / "highway_train_n24_s3"), load_scenes(big)
    for key in (("expert", "trajectory"), ("obs", "ego_status")):
        assert torch.equal(large[key][:24], small[key]), key
    assert set(json.loads((ft / "report.json").read_text())) == {"idol (pretrained)", "idol (fine-tuned)"}
    capsys.readouterr()
    assert main(["finetune", f"checkpoint={pretrained}", f"run_dir={tmp_path / 'bad'}", *FINETUNE, "data.train_scenes=0"]) == 1
    assert "key 'data.train_scenes' must be >= 1, got 0" in capsys.readouterr().err


def kill_in_step(monkeypatch, step: int):
    """Make the training loops' ``total_loss`` (idol_rl/trainers/loop.py, which every step's update
    calls) raise KeyboardInterrupt in the given training step (a killed run); returns the real
    function, to be set back (:func:`revive`) before the resume."""
    real, calls = loop.total_loss, {"n": 0}

    def dying(losses):
        calls["n"] += 1
        if calls["n"] == step:
            raise KeyboardInterrupt
        return real(losses)

    monkeypatch.setattr(loop, "total_loss", dying)
    return real


def revive(monkeypatch, real) -> None:
    monkeypatch.setattr(loop, "total_loss", real)


def test_kill_and_resume_equals_uninterrupted(data_root, tmp_path, monkeypatch):
    args = ["train.steps=6", "train.checkpoint_every=3", "eval.baselines=false"]
    assert main(["pretrain", *tiny(data_root, tmp_path / "full", *args)]) == 0
    import idol_rl.trainers.pretrain as P

    real = kill_in_step(monkeypatch, 5)  # killed in step 5, after the step-3 checkpoint
    with pytest.raises(KeyboardInterrupt):
        main(["pretrain", *tiny(data_root, tmp_path / "cut", *args)])
    assert torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)["step"] == 3
    revive(monkeypatch, real)
    assert main(["pretrain", *tiny(data_root, tmp_path / "cut", *args, "resume=true")]) == 0
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert json.loads((tmp_path / "full" / "report.json").read_text()) == json.loads((tmp_path / "cut" / "report.json").read_text())
    assert a["reward_stage_done"] and b["reward_stage_done"]

    # killed in the reward stage, after the last end-to-end step: resume runs the stage again, the same
    real_stage = P.train_reward_stage

    def dying_stage(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(P, "train_reward_stage", dying_stage)
    with pytest.raises(KeyboardInterrupt):
        main(["pretrain", *tiny(data_root, tmp_path / "cut2", *args)])
    state = torch.load(tmp_path / "cut2" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 6 and not state["reward_stage_done"]
    monkeypatch.setattr(P, "train_reward_stage", real_stage)
    assert main(["pretrain", *tiny(data_root, tmp_path / "cut2", *args, "resume=true")]) == 0
    c = torch.load(tmp_path / "cut2" / "checkpoint.pt", weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], c["model"][k]), k


def test_config_is_strict_and_complete():
    cfg = compose("pretrain")
    assert cfg.train.lr == 2e-4 and cfg.train.weight_decay == 1e-4 and cfg.train.steps == 300 and cfg.model.num_anchors == 16
    assert main(["pretrain", "train.nonsense=1"]) == 2
    assert main(["pretrain", "+extra=1"]) == 2
    assert main(["finetune", "checkpoint=x", "collector.nonsense=1"]) == 2


def test_existing_run_folder_is_refused(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("")
    assert main(["pretrain", f"run_dir={tmp_path / 'x'}"]) == 1
    assert "resume=true" in capsys.readouterr().err


def test_data_root_is_stored_absolute_and_eval_never_builds_data(data_root, tmp_path, monkeypatch, capsys):
    """Issue 13 defect 5: a relative data.root was resolved against the current directory by
    eval, which then silently generated all data there."""
    monkeypatch.chdir(data_root.parent)
    run = tmp_path / "rel"
    assert main(["pretrain", *tiny(data_root.name, run, "train.steps=1", "eval.baselines=false")]) == 0
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["config"]["data"]["root"] == str(data_root.resolve())
    assert json.loads((run / "config.json").read_text())["data"]["root"] == str(data_root.resolve())
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["eval", f"checkpoint={run}", "baselines=false", "batch_size=2", "report.gallery=1", "report.dpi=20"]) == 0
    assert "<td>idol (ours)</td>" in (run / "eval" / "report.html").read_text()
    assert main(["eval", f"checkpoint={run}", "baselines=false", "batch_size=2", f"out={tmp_path / 'quiet'}", "report.html=false"]) == 0
    assert not (tmp_path / "quiet" / "report.html").exists() and (tmp_path / "quiet" / "report.md").is_file()
    state["config"]["data"]["root"] = data_root.name  # a checkpoint of before: relative root
    torch.save(state, tmp_path / "old.pt")
    capsys.readouterr()
    assert main(["eval", f"checkpoint={tmp_path / 'old.pt'}", "baselines=false"]) == 1
    err = capsys.readouterr().err
    assert "builds none" in err and f"'{data_root.name}' (relative, so resolved against the current directory" in err
    assert list(elsewhere.iterdir()) == []  # nothing generated here


def test_resume_with_another_configuration_is_refused_unless_accepted_and_then_recorded(data_root, pretrained, tmp_path, capsys):
    """Issue 13 defect 6: a resume with a new lr ignored it, restarted the schedule, rewrote
    config.json and dropped the loss history of the steps before it."""
    run = tmp_path / "run"
    shutil.copytree(pretrained, run)
    before = (run / "config.json").read_text()
    args = tiny(data_root, run, "train.steps=3", "train.lr=1e-3", "eval.baselines=false", "resume=true")
    assert main(["pretrain", *args]) == 1
    err = capsys.readouterr().err
    assert "train.lr: 0.0002 -> 0.001" in err and "train.steps: 2 -> 3" in err and "resume_changes=true" in err
    assert (run / "config.json").read_text() == before and not (run / "resumes.json").exists()
    assert main(["pretrain", *args, "resume_changes=true"]) == 0
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3 and len(json.loads((run / "losses.json").read_text())) == 3  # the whole history
    assert state["scheduler"]["base_lrs"][0] == 1e-3 and state["config"]["train"]["lr"] == 1e-3
    record = json.loads((run / "resumes.json").read_text())
    assert [r["step"] for r in record] == [2] and any(c.startswith("train.lr") for c in record[0]["changes"])
    assert json.loads((run / "config.json").read_text())["train"]["lr"] == 1e-3


def test_runs_started_together_build_the_anchors_once(tmp_path, monkeypatch):
    """Two runs that reach the anchors at the same time: one builds them, the other waits on the
    lock and reads the file (before the lock, the second found the first's file half-way and
    refused to overwrite it; measured with three seeds started together)."""
    import threading
    import time

    from idol_rl.trainers import pretrain as module

    built = []

    def slow_build(train, k, seed):
        built.append(threading.get_ident())
        time.sleep(0.5)  # the window in which the second run used to look
        return torch.zeros(k, 8, 3), {"k": k, "seed": seed}

    monkeypatch.setattr(module, "build_anchors", slow_build)
    monkeypatch.setattr(module, "save_anchors", lambda path, anchors, manifest: torch.save(anchors, path))
    anchor_file = tmp_path / "anchors_k4_seed0.pt"
    errors = []

    def run():
        try:
            module.prepare_anchors(tmp_path, anchor_file, 4, 0)
        except Exception as err:  # noqa: BLE001 - the test reports any
            errors.append(err)

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert not errors and len(built) == 1 and anchor_file.is_file()


@pytest.mark.parametrize(("change", "said"), [
    ({"rules": SCORER_RULES - 1}, f"was scored under scorer rules {SCORER_RULES - 1}, this idol-rl scores under rules {SCORER_RULES}"),
    ({"format_version": 2}, "is of format 2, this idol-rl reads format 3"),
])
def test_a_metric_cache_of_older_scorer_rules_or_format_is_rebuilt(data_root, pretrained, capsys, change, said):
    """pretrain on a data root whose metric cache an older idol-rl scored or laid out: rebuilt, said so."""
    from omegaconf import OmegaConf

    from idol_rl.collectors.metric_cache import CACHE_FORMAT_VERSION, META, cache_outdated, load_metric_cache
    from idol_rl.trainers.pretrain import prepare_data

    (cache,) = data_root.glob("*/metric_cache_*")
    want = load_metric_cache(cache)["candidates", "score"].clone()
    meta = json.loads((cache / META).read_text())
    (cache / META).write_text(json.dumps({**meta, **change}))
    data = prepare_data(OmegaConf.create(json.loads((pretrained / "config.json").read_text())))
    assert f"metric cache '{cache}' {said}: rebuilding it" in capsys.readouterr().out
    assert cache_outdated(cache) is None and json.loads((cache / META).read_text())["format_version"] == CACHE_FORMAT_VERSION
    assert torch.equal(data["cache"]["candidates", "score"], want)


def test_pdm_closed_cache_is_checked_and_named_by_the_scorer_rules(small_dataset, tmp_path):
    """The kept PDM-Closed is read back only when its size and SHA-256 match its manifest;
    its name carries SCORER_RULES, so a file of older rules is never read."""
    ds = tmp_path / "train"
    shutil.copytree(small_dataset[0], ds)
    first = prepare_pdm_closed(ds, "v1")
    path = pdm_closed_path(ds, "v1")
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["rules"] == SCORER_RULES and meta["num_scenes"] == 24 and path.name in meta["files"]
    assert torch.equal(prepare_pdm_closed(ds, "v1"), first)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 1
    path.write_bytes(bytes(data))  # same size, other content
    with pytest.raises(DatasetError, match=r"pdm_closed_v1_rules\d+\.pt': SHA-256"):
        prepare_pdm_closed(ds, "v1")
    path.write_bytes(bytes(data[:-8]))
    with pytest.raises(DatasetError, match="truncated or changed"):
        prepare_pdm_closed(ds, "v1")


def test_scorer_traffic_selects_the_runs_scorer_and_v1_reactive_is_refused(capsys):
    """scorer_traffic: the scorer every command of a run builds (run_scorer), how reports name
    it, log replay for a run configured before the key; reactive traffic with v1 is refused
    before any work, naming both keys."""
    from idol_rl.trainers.common import run_scorer, scorer_label

    assert compose("pretrain").scorer_traffic == "log"
    old = OmegaConf.create({"scorer_version": "v1"})  # a run of before the key
    assert run_scorer(old).traffic == "log" and scorer_label(old) == "v1 scorer"
    reactive = OmegaConf.create({"scorer_version": "v2", "scorer_traffic": "reactive"})
    assert run_scorer(reactive).traffic == "reactive" and scorer_label(reactive) == "v2 scorer, reactive traffic"
    capsys.readouterr()
    assert main(["pretrain", "scorer_traffic=reactive", "run_dir=/nonexistent/never"]) == 1
    err = capsys.readouterr().err
    assert "scorer_traffic=reactive needs scorer_version=v2" in err, err
    assert main(["pretrain", "scorer_traffic=bogus"]) in (1, 2)


#: idol_small with v2 heads and Hydra-MDP-like fusion, as overrides (the score maps are open: idol_rl.cli.OPEN_MAPPINGS)
V2_SMALL = ["scorer_version=v2", "model.reward.metric_set=v2", "loss.sim.metrics=v2", "~model.reward.score.sum.comfort", "+model.reward.score.sum.lk=3.0",
            "+model.reward.score.log.tlc=0.1", "+model.reward.score.log.ddc=0.2"]


def test_v2_pretraining_against_reactive_traffic_end_to_end(data_root, tmp_path):
    """scorer_version=v2 scorer_traffic=reactive through the whole pretraining job: the metric
    cache it trains on is the reactive one (refused as log traffic), the report names the
    traffic, and the test split's per-scene EPDMS of the chosen plans is what PDMScorer('v2',
    traffic='reactive') gives them."""
    from idol_rl.collectors.metric_cache import (
        MetricCacheError,
        build_metric_cache,
        default_cache_dir,
        load_metric_cache,
    )
    from idol_rl.data import load_scenes
    from idol_rl.evaluation.agents import score_scenes
    from idol_rl.sim import PDMScorer
    from idol_rl.trainers.finetune import planner_from_checkpoint
    from idol_rl.trainers.pretrain import PLANNER_AGENT, prepare_data

    run = tmp_path / "run"
    v1_loss = [o for o in V2_SMALL if o != "loss.sim.metrics=v2"]
    with pytest.raises(ValueError, match=r"loss.sim.metrics=v1 trains heads \['comfort'\] that model.reward.metric_set=v2 has none of"):
        _pretrain_raises(tiny(data_root, run, *v1_loss))
    assert not run.exists()
    assert main(["pretrain", *tiny(data_root, run, "train.steps=2", "eval.baselines=false", "scorer_traffic=reactive", *V2_SMALL)]) == 0
    cfg = OmegaConf.create(json.loads((run / "config.json").read_text()))
    assert cfg.scorer_traffic == "reactive" and cfg.model.reward.metric_set == "v2"
    assert "v2 scorer, reactive traffic" in (run / "report.md").read_text()
    data = prepare_data(cfg, build=False)
    cache = default_cache_dir(data["train"], data["anchor_file"], "v2", "reactive")
    assert len(load_metric_cache(cache, traffic="reactive")) == 24
    with pytest.raises(MetricCacheError):
        load_metric_cache(cache, traffic="log")
    # and its labels are not those of log replay (else the checks below could not tell them apart)
    log = load_metric_cache(build_metric_cache(data["train"], data["anchor_file"], version="v2", out=tmp_path / "log_cache"))
    reactive = load_metric_cache(cache)
    assert any(not torch.equal(reactive["candidates", m], log["candidates", m]) for m in ("nc", "ttc", "epdms"))
    planner = planner_from_checkpoint(torch.load(run / "checkpoint.pt", weights_only=True), "anchor")
    scenes = load_scenes(data["test"])
    rows = [r for r in (run / "per_scene.csv").read_text().splitlines()[1:] if r.startswith(PLANNER_AGENT)]
    header = (run / "per_scene.csv").read_text().splitlines()[0].split(",")
    reported = torch.tensor([float(r.split(",")[header.index("epdms")]) for r in rows])
    fresh = score_scenes(scenes, data["test_features"], {PLANNER_AGENT: planner_agent_of(planner)}, PDMScorer("v2", traffic="reactive"))
    torch.testing.assert_close(fresh[PLANNER_AGENT]["epdms"], reported, atol=1e-6, rtol=0)


def planner_agent_of(planner):
    from idol_rl.evaluation.agents import planner_agent

    return planner_agent(planner)


def test_sim_metrics_must_be_heads_of_the_model():
    from idol_rl.trainers.common import check_sim_metrics

    def loss(metrics, sim=1.0):
        return OmegaConf.create({"weights": {"sim": sim}, "sim": {"metrics": metrics}})

    check_sim_metrics(loss("v2"), "v2")
    check_sim_metrics(loss(["nc", "dac", "lk"]), "v2")
    check_sim_metrics(loss("v1", sim=0.0), "v2")  # an L_sim of weight 0 reads no head
    with pytest.raises(ValueError, match=r"loss.sim.metrics=\['nc', 'comfort'\] trains heads \['comfort'\]"):
        check_sim_metrics(loss(["nc", "comfort"]), "v2")
    with pytest.raises(ValueError, match=r"loss.sim.metrics=v2 trains heads \['ddc', 'tlc', 'lk', 'hc', 'ec'\] that model.reward.metric_set=v1"):
        check_sim_metrics(loss("v2"), "v1")


def _pretrain_raises(overrides):
    from idol_rl.trainers.pretrain import pretrain

    pretrain(compose("pretrain", overrides))
