"""Reward fine-tuning: BatchNorm statistics frozen, parameter groups, every fine-tuning term end to end on a tiny world."""

from __future__ import annotations

import json

import pytest
import torch
from omegaconf import OmegaConf

from idol_rl.cli import main
from idol_rl.objectives import IDOLLoss
from idol_rl.objectives.idol import TERMS
from idol_rl.trainers.finetune import FrozenUpstream, freeze_batchnorm, parameter_groups
from tests.modules.helpers import build, make_obs
from tests.trainers.test_pretrain import FINETUNE, kill_in_step, revive

BN_STATS = ("running_mean", "running_var")


def _stats(planner) -> dict[str, torch.Tensor]:
    return {n: b.clone() for n, b in planner.named_buffers() if n.endswith(BN_STATS)}


@pytest.mark.parametrize("frozen", [True, False])
def test_batchnorm_running_statistics_stay_frozen_while_the_weights_train(frozen):
    torch.set_num_threads(1)
    planner = build()
    before, weights = _stats(planner), {n: p.detach().clone() for n, p in planner.named_parameters()}
    assert before, "the backbone has BatchNorm layers"
    opt = torch.optim.AdamW(planner.parameters(), lr=1e-3)
    for step in range(3):
        planner.train()
        if frozen:
            assert freeze_batchnorm(planner) == len(before) // 2
        out = planner(make_obs(planner.config, 2, seed=step))
        loss = out["plan", "offset"].square().mean() + out["plan", "score"].logsumexp(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = _stats(planner)
    changed = [n for n in before if not torch.equal(before[n], after[n])]
    assert (changed == []) if frozen else len(changed) == len(before)
    backbone_bn = [n for n, p in planner.named_parameters() if "bn" in n and n.startswith("backbone")]
    assert backbone_bn and any(not torch.equal(weights[n], dict(planner.named_parameters())[n]) for n in backbone_bn)


def test_parameter_groups_freeze_at_lr_zero():
    planner = build()
    groups = parameter_groups(planner, OmegaConf.create({"lr": 0.0, "offset_lr": 1e-3, "selection_lr": 1e-2}))
    assert [(g["name"], g["lr"]) for g in groups] == [("selection", 1e-2), ("offset", 1e-3)]
    trainable = [n for n, p in planner.named_parameters() if p.requires_grad]
    assert {n.split(".")[0] for n in trainable} == {"selection", "planning"}
    assert all(n.startswith(("selection.", "planning.offset_head.")) for n in trainable)
    with pytest.raises(ValueError, match="nothing would train"):
        parameter_groups(build(), OmegaConf.create({"lr": 0.0, "offset_lr": 0.0, "selection_lr": 0.0}))


def test_finetune_with_every_reward_term(pretrained, tmp_path):
    ft = tmp_path / "ft"
    terms = ["loss.weights.group_offset=1.0", "loss.weights.group_selection=1.0", "loss.weights.ref=0.5",
             "loss.group_offset.clip_epsilon=0.2", "collector.exploration.samples=2", "collector.exploration.top_m=4",
             "train.selection_lr=0.05", "train.offset_lr=1e-3"]
    assert main(["finetune", f"checkpoint={pretrained}", f"run_dir={ft}", "collector.workers=0", *FINETUNE, *terms]) == 0
    report = json.loads((ft / "report.json").read_text())
    assert {"idol (pretrained)", "idol (fine-tuned)"} <= set(report)
    moved = json.loads((ft / "weight_change.json").read_text())
    assert moved["batchnorm_running_stats_max"] == 0.0 and moved["selection_max"] > 0 and moved["max"] >= moved["mean"] > 0
    pre = torch.load(pretrained / "checkpoint.pt", weights_only=True)["model"]
    post = torch.load(ft / "checkpoint.pt", weights_only=True)["model"]
    for name in pre:
        if name.endswith(BN_STATS):
            assert torch.equal(pre[name], post[name]), name
    logged = {p.stem for p in (ft / "csv").rglob("*.csv")}
    assert {"loss_group_offset", "loss_group_selection", "loss_ref_kl", "loss_ref_bc", "max"} <= logged, logged
    # exploration off with the offset term on is refused with the key to change
    assert main(["finetune", f"checkpoint={pretrained}", f"run_dir={tmp_path / 'bad'}", *FINETUNE,
                 "loss.weights.group_offset=1.0", "collector.exploration.samples=0"]) == 1


def test_finetune_validation_checks_leave_training_unchanged_and_best_val_keeps_the_best_check(pretrained, tmp_path, capsys):
    """eval.val_scenes: val checks at step 0 and every eval.val_every steps leave the training
    bit-identical (keep=last); keep=best_val ends with the weights of the earliest best check,
    and those weights re-score to the recorded val value."""
    from idol_rl.data import load_scenes
    from idol_rl.data.keys import Split
    from idol_rl.evaluation import evaluate_agents, planner_agent
    from idol_rl.sensors import load_features
    from idol_rl.sim import PDMScorer
    from idol_rl.trainers.common import split_dir
    from idol_rl.trainers.finetune import planner_from_checkpoint

    base = ["finetune", f"checkpoint={pretrained}", "collector.workers=0", *FINETUNE, "train.selection_lr=0.5"]
    val = ["eval.val_scenes=2", "eval.val_every=2"]
    assert main([*base, f"run_dir={tmp_path / 'plain'}"]) == 0
    assert main([*base, f"run_dir={tmp_path / 'last'}", *val, "eval.keep=last"]) == 0
    assert main([*base, f"run_dir={tmp_path / 'best'}", *val, "eval.keep=best_val"]) == 0
    load = lambda run: torch.load(tmp_path / run / "checkpoint.pt", weights_only=True)  # noqa: E731
    plain, last, best = load("plain"), load("last"), load("best")
    assert plain["model"].keys() == last["model"].keys()
    assert all(torch.equal(plain["model"][k], last["model"][k]) for k in plain["model"])  # the checks changed nothing
    assert "last_model" not in last
    record = json.loads((tmp_path / "best" / "val.json").read_text())
    checks = record["checks"]
    assert [c["step"] for c in checks] == [0, 2, 4] and record["scenes"] == 2 and record["metric"] == "pdms"
    assert checks == json.loads((tmp_path / "last" / "val.json").read_text())["checks"]  # same training, same checks
    top = max(c["pdms"] for c in checks)
    assert record["kept_step"] == next(c["step"] for c in checks if c["pdms"] == top)  # the earliest best
    if record["kept_step"] != 4:  # the last weights stay beside the kept ones, for a resume
        assert all(torch.equal(best["last_model"][k], plain["model"][k]) for k in plain["model"])
    pre_cfg = OmegaConf.create(plain["config"])
    scenes_dir = split_dir(pre_cfg.data.root, pre_cfg.world.name, Split.VAL, 2, int(pre_cfg.data.seed))
    scores = evaluate_agents(load_scenes(scenes_dir), load_features(scenes_dir),
                             {"idol": planner_agent(planner_from_checkpoint(best, "anchor"))}, PDMScorer(str(pre_cfg.scorer_version)), batch_size=2)
    assert scores["idol"]["pdms"] == pytest.approx(top, abs=1e-12)
    # best_val without val scenes is refused before any work, naming the keys
    capsys.readouterr()
    assert main([*base, f"run_dir={tmp_path / 'bad'}", "eval.keep=best_val"]) == 1
    assert "eval.val_scenes" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_finetune_weight_average_is_what_the_checks_score_and_the_run_keeps_and_resumes_exactly(pretrained, tmp_path, monkeypatch):
    """train.ema_decay: the run ends with the averaged weights (the live ones in last_model), the
    val checks score the average, and a run killed after a checkpoint resumes to the same end."""
    from idol_rl.data import load_scenes
    from idol_rl.data.keys import Split
    from idol_rl.evaluation import evaluate_agents, planner_agent
    from idol_rl.sensors import load_features
    from idol_rl.sim import PDMScorer
    from idol_rl.trainers.common import split_dir
    from idol_rl.trainers.finetune import planner_from_checkpoint

    args = ["finetune", f"checkpoint={pretrained}", "collector.workers=0", *FINETUNE, "train.selection_lr=0.5",
            "eval.val_scenes=2", "eval.val_every=2", "train.checkpoint_every=2"]
    load = lambda run: torch.load(tmp_path / run / "checkpoint.pt", weights_only=True)  # noqa: E731
    assert main([*args, f"run_dir={tmp_path / 'live'}", "train.ema_decay=1e-9"]) == 0  # an average of one step: the live weights
    live = load("live")
    assert all(torch.allclose(live["model"][k].double(), live["last_model"][k].double(), atol=1e-6) for k in live["model"])
    assert main([*args, f"run_dir={tmp_path / 'ema'}", "train.ema_decay=0.5"]) == 0
    ema = load("ema")
    selection = [k for k in ema["model"] if k.startswith("selection.") and ema["model"][k].is_floating_point()]
    assert selection and any(not torch.equal(ema["model"][k], ema["last_model"][k]) for k in selection)
    assert all(torch.equal(ema["last_model"][k], live["last_model"][k]) for k in selection)  # averaging does not change training
    checks = json.loads((tmp_path / "ema" / "val.json").read_text())["checks"]
    pre_cfg = OmegaConf.create(ema["config"])
    scenes_dir = split_dir(pre_cfg.data.root, pre_cfg.world.name, Split.VAL, 2, int(pre_cfg.data.seed))
    scores = evaluate_agents(load_scenes(scenes_dir), load_features(scenes_dir),
                             {"idol": planner_agent(planner_from_checkpoint(ema, "anchor"))}, PDMScorer(str(pre_cfg.scorer_version)),
                             batch_size=2)
    assert checks[-1]["step"] == 4 and scores["idol"]["pdms"] == pytest.approx(checks[-1]["pdms"], abs=1e-12)

    real = kill_in_step(monkeypatch, 3)  # killed in step 3, after the step-2 checkpoint
    with pytest.raises(KeyboardInterrupt):
        main([*args, f"run_dir={tmp_path / 'cut'}", "train.ema_decay=0.5"])
    revive(monkeypatch, real)
    assert main([*args, f"run_dir={tmp_path / 'cut'}", "train.ema_decay=0.5", "resume=true"]) == 0
    cut = load("cut")
    for part in ("model", "last_model"):
        assert all(torch.equal(ema[part][k], cut[part][k]) for k in ema[part]), part
    assert json.loads((tmp_path / "cut" / "val.json").read_text())["checks"] == checks


def test_finetune_collector_keys_reach_the_ray_collector_and_bad_ones_are_named(monkeypatch, capsys, tmp_path):
    """collector.backend / collector.ray.{address,max_retries} reach RayCandidateCollector; Ray's
    errors name the collector.* keys; a bad backend, or ray with no workers, is refused up front."""
    import idol_rl.trainers.finetune as F
    from idol_rl.cli import compose
    from idol_rl.data.distributed import ShardError

    calls = []
    monkeypatch.setattr(F, "RayCandidateCollector", lambda create, **kw: calls.append((create, kw)) or "ray")
    monkeypatch.setattr(F, "MultiCandidateCollector", lambda create, **kw: calls.append((create, kw)) or "local")
    cfg = compose("finetune", ["checkpoint=x", "collector.workers=2", "collector.backend=ray", "collector.ray.address=auto",
                               "collector.ray.max_retries=0"])
    assert F.worker_collector("create", cfg.collector) == "ray"
    assert calls.pop() == ("create", {"num_workers": 2, "address": "auto", "max_retries": 0, "config_keys": "collector."})
    assert F.worker_collector("create", compose("finetune", ["checkpoint=x"]).collector) == "local"
    assert calls.pop() == ("create", {"num_workers": 1})

    # Ray's own errors name the collector.* keys (the collector's Backend carries the prefix into ray_session),
    # before any collector is built ("create" is not callable)
    ray = pytest.importorskip("ray")
    from idol_rl.collectors import RayCandidateCollector

    def no_cluster(**kw):
        raise ConnectionError("Could not find any running Ray instance.\nmore")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_cluster)
    monkeypatch.setattr(F, "RayCandidateCollector", RayCandidateCollector)
    with pytest.raises(ShardError, match=r"^collector\.ray\.address='auto': Could not find any running Ray instance\. "
                                         r"\(start the cluster with `ray start --head`, or collector\.ray\.address=null"):
        F.worker_collector("create", cfg.collector)
    for override, message in [("collector.backend=foo", "key 'collector.backend' must be one of ['local', 'ray'], got 'foo'"),
                              ("collector.ray.max_retries=-1", "key 'collector.ray.max_retries' must be >= 0, got -1"),
                              ("collector.workers=0", "collector.backend=ray runs the collector in Ray actors: set collector.workers >= 1")]:
        capsys.readouterr()
        assert main(["finetune", "checkpoint=x", f"run_dir={tmp_path / 'bad'}", "collector.backend=ray", override]) == 1
        assert message in capsys.readouterr().err, override
    assert not (tmp_path / "bad").exists()


def test_finetune_with_the_collector_on_ray_gives_the_local_workers_losses(pretrained, tmp_path, local_ray, monkeypatch):
    """collector.backend=ray (1 Ray actor) trains exactly as collector.workers=1 local: the same
    batches in the buffer, so the same losses at every step (weights pushed at steps 2 and 4)
    and the same fine-tuned weights. Last in the module: Ray stays up until its end."""
    from idol_rl.collectors import RayCandidateCollector

    started, real = [], RayCandidateCollector._start_workers
    monkeypatch.setattr(RayCandidateCollector, "_start_workers", lambda self: started.append(self.num_workers) or real(self))
    args = ["finetune", f"checkpoint={pretrained}", "collector.workers=1", *FINETUNE]
    assert main([*args, f"run_dir={tmp_path / 'local'}"]) == 0
    assert started == []
    assert main([*args, f"run_dir={tmp_path / 'ray'}", "collector.backend=ray"]) == 0
    assert started == [1]  # the ray run's collector was a Ray actor
    local, ray = (json.loads((tmp_path / run / "losses.json").read_text()) for run in ("local", "ray"))
    assert len(local) == 4 and len({json.dumps(r, sort_keys=True) for r in local}) == 4 and local == ray
    a, b = (torch.load(tmp_path / run / "checkpoint.pt", weights_only=True)["model"] for run in ("local", "ray"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_reuse_frozen_gives_the_whole_planners_losses_and_weights(pretrained, tmp_path, capsys):
    """train.reuse_frozen: with only the selection head training, the stored outputs of the frozen
    planner give the losses and the selection weights of running the whole planner every step (up
    to float rounding: the stored rows were computed in other batches); with the trunk training it
    is not used, and the run says why."""
    base = ["finetune", f"checkpoint={pretrained}", "collector.workers=0", *FINETUNE, "train.selection_lr=0.05"]
    assert main([*base, f"run_dir={tmp_path / 'whole'}", "train.reuse_frozen=false"]) == 0
    capsys.readouterr()
    assert main([*base, f"run_dir={tmp_path / 'reuse'}", "train.reuse_frozen=true"]) == 0
    assert "each step runs the selection head alone" in capsys.readouterr().out
    whole, reuse = (json.loads((tmp_path / r / "losses.json").read_text()) for r in ("whole", "reuse"))
    assert len(whole) == len(reuse) > 0 and whole[0].keys() == reuse[0].keys()
    for a, b in zip(whole, reuse, strict=True):
        assert {k: pytest.approx(v, rel=1e-4, abs=1e-6) for k, v in a.items()} == b
    load = lambda run: torch.load(run / "checkpoint.pt", weights_only=True)["model"]  # noqa: E731
    pre, w, r = load(pretrained), load(tmp_path / "whole"), load(tmp_path / "reuse")
    assert any(not torch.equal(w[k], pre[k]) for k in w if k.startswith("selection.")), "the selection head trained"
    for k in w:
        torch.testing.assert_close(r[k], w[k], rtol=1e-4, atol=1e-6, msg=k)
    # where the stored outputs would go stale or differ from a step's, they are not used, and the run says why
    planner = build()
    loss = lambda **w: IDOLLoss.from_config({"weights": {**dict.fromkeys(TERMS, 0.0), "group_selection": 1.0, **w}})  # noqa: E731
    train = {"lr": 0.0, "offset_lr": 0.0, "freeze_batchnorm": True}

    def refusal(objective=None, **changes):
        return FrozenUpstream.refusal(planner, OmegaConf.create({"train": {**train, **changes}}), objective or loss())

    assert refusal() is None and refusal(loss(ref=1.0)) is None
    assert refusal(loss(map=1.0)).startswith("the loss reads [('plan', 'bev_future_logits')]")
    assert refusal(lr=1e-4).startswith("train.lr or train.offset_lr > 0")
    assert refusal(freeze_batchnorm=False).startswith("train.freeze_batchnorm=false")
