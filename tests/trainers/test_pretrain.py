"""idol-rl pretrain / finetune on a tiny world: losses fall, reports, resume equality, config strictness."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from idol_rl.cli import compose, main

TINY = ["data.test_scenes=2", "data.seed=3", "data.workers=1", "progress=false", "logger=csv", "threads=1",
        "buffer.batch_size=4", "eval.batch_size=2", "eval.ego_mlp_steps=5", "train.warmup_steps=1", "train.log_every=2"]


@pytest.fixture(scope="module")
def data_root(small_dataset, tmp_path_factory):
    """A data root holding the shared 24-scene train split under the name pretrain reuses."""
    root = tmp_path_factory.mktemp("pretrain_data")
    shutil.copytree(small_dataset[0], root / "highway_train_n24_s3")
    return root


def tiny(data_root, run_dir, *extra):
    return [f"data.root={data_root}", "data.train_scenes=24", f"run_dir={run_dir}", *TINY, *extra]


def test_short_pretrain_lowers_every_loss_term_and_reports(data_root, tmp_path, capsys):
    run = tmp_path / "run"
    code = main(["pretrain", *tiny(data_root, run, "train.steps=16", "train.lr=2e-3", "train.checkpoint_every=8")])
    assert code == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == f"run folder: {run}"
    report = json.loads((run / "report.json").read_text())
    assert set(report) == {"idol (ours)", "constant velocity", "ego-status MLP", "PDM-Closed (privileged)", "human log"}
    for row in report.values():
        assert set(row) == {"nc", "dac", "ep", "ttc", "comfort", "pdms"} and all(0 <= v <= 1 for v in row.values())
    assert "| idol (ours) |" in (run / "report.md").read_text()
    hist = json.loads((run / "losses.json").read_text())
    assert len(hist) == 16
    terms = [k for k in hist[0] if k != "loss_total"]
    assert {"loss_off", "loss_off_im", "loss_im", "loss_sim", "loss_map"} <= set(terms)
    for k in terms:
        first = sum(h[k] for h in hist[:4]) / 4
        last = sum(h[k] for h in hist[-4:]) / 4
        assert last < first, (k, first, last)
    # every loss term, the lr and the throughput reach the csv logger
    logged = {p.stem for p in (run / "csv").rglob("*.csv")}
    assert {"loss_off", "loss_off_im", "loss_im", "loss_sim", "loss_map", "lr", "scenes_per_s", "pdms"} <= logged, logged
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 16


def test_finetune_runs_and_updates_the_collector(data_root, tmp_path, capsys):
    pre = tmp_path / "pre"
    assert main(["pretrain", *tiny(data_root, pre, "train.steps=2", "eval.baselines=false")]) == 0
    ft = tmp_path / "ft"
    from idol_rl.collectors import CandidateCollector

    pushes = []
    original = CandidateCollector._maybe_fallback_update

    def spy(self, policy_or_weights=None, *, model_id=None):
        original(self, policy_or_weights, model_id=model_id)
        pushes.append(all(torch.equal(a, b) for a, b in zip(self.policy.planner.parameters(), policy_or_weights.parameters(), strict=True)))

    CandidateCollector._maybe_fallback_update = spy
    try:
        code = main(["finetune", f"checkpoint={pre}", f"run_dir={ft}", "train.steps=4", "collector.batch_size=2", "buffer.batch_size=2",
                     "collector.update_every=2", "logger=csv", "progress=false", "threads=1", "eval.batch_size=2"])
    finally:
        CandidateCollector._maybe_fallback_update = original
    assert code == 0 and pushes == [True, True]
    report = json.loads((ft / "report.json").read_text())
    assert set(report) == {"idol (pretrained)", "idol (fine-tuned)"}
    pre_w = torch.load(pre / "checkpoint.pt", weights_only=False)["model"]
    ft_w = torch.load(ft / "checkpoint.pt", weights_only=False)["model"]
    assert any(not torch.equal(pre_w[k], ft_w[k]) for k in pre_w)


def test_kill_and_resume_equals_uninterrupted(data_root, tmp_path, monkeypatch):
    args = ["train.steps=6", "train.checkpoint_every=3", "eval.baselines=false"]
    assert main(["pretrain", *tiny(data_root, tmp_path / "full", *args)]) == 0
    import idol_rl.trainers.pretrain as P

    calls = {"n": 0}
    real = P.total_loss

    def dying(losses):
        calls["n"] += 1
        if calls["n"] == 5:  # killed in step 5, after the step-3 checkpoint
            raise KeyboardInterrupt
        return real(losses)

    monkeypatch.setattr(P, "total_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        main(["pretrain", *tiny(data_root, tmp_path / "cut", *args)])
    assert torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)["step"] == 3
    monkeypatch.setattr(P, "total_loss", real)
    assert main(["pretrain", *tiny(data_root, tmp_path / "cut", *args, "resume=true")]) == 0
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert json.loads((tmp_path / "full" / "report.json").read_text()) == json.loads((tmp_path / "cut" / "report.json").read_text())


def test_config_is_strict_and_complete():
    cfg = compose("pretrain")
    assert cfg.train.lr == 2e-3 and cfg.train.weight_decay == 1e-4 and cfg.train.steps == 300 and cfg.model.num_anchors == 16
    assert main(["pretrain", "train.nonsense=1"]) == 2
    assert main(["pretrain", "+extra=1"]) == 2
    assert main(["finetune", "checkpoint=x", "collector.nonsense=1"]) == 2


def test_existing_run_folder_is_refused(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("")
    assert main(["pretrain", f"run_dir={tmp_path / 'x'}"]) == 1
    assert "resume=true" in capsys.readouterr().err
