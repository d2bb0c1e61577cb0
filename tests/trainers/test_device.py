"""The ``device`` key of pretrain / finetune / eval: recorded resolved, refused before any work
when bad; on a GPU (``cuda`` marker, skipped without one) a few steps of each run there and
their checkpoints load on the CPU."""

from __future__ import annotations

import json

import pytest
import torch

from idol_rl.cli import main
from tests.cuda import CUDA
from tests.trainers.test_pretrain import FINETUNE
from tests.trainers.test_pretrain import tiny as tiny_on_cpu

EVAL = ["baselines=false", "batch_size=2", "ego_mlp_steps=5", "threads=1", "report.html=false"]


def tiny(*args) -> list[str]:
    """test_pretrain's tiny run without its ``device=cpu`` (each test here names the device)."""
    return [a for a in tiny_on_cpu(*args) if not a.startswith("device=")]


def test_the_resolved_device_is_recorded(pretrained):
    """The shared 2-step run (``device=cpu``, as every bit-for-bit test) records the device it
    ran on in config.json, the checkpoint's config and timing.json."""
    want = "cpu"
    assert json.loads((pretrained / "config.json").read_text())["device"] == want
    assert json.loads((pretrained / "timing.json").read_text())["device"] == want
    assert torch.load(pretrained / "checkpoint.pt", weights_only=True)["config"]["device"] == want


@pytest.mark.parametrize("command", ["pretrain", "finetune", "eval"])
def test_cuda_without_a_gpu_is_refused_before_any_work_naming_the_key(command, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    args = {"pretrain": [f"run_dir={tmp_path / 'run'}", f"data.root={tmp_path / 'data'}"],
            "finetune": ["checkpoint=nowhere", f"run_dir={tmp_path / 'run'}"], "eval": ["checkpoint=nowhere", f"out={tmp_path / 'ev'}"]}[command]
    assert main([command, "device=cuda", *args]) == 1
    assert "key 'device'='cuda' but torch sees no CUDA device" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=CUDA)])
def test_pretrain_finetune_and_eval_on_a_device_and_their_checkpoints_load_on_the_cpu(data_root, tmp_path, device):
    """On a GPU: trained there, saved device-free, evaluated on either device with the same
    figures; the CPU case runs the same steps here."""
    pre, ft = tmp_path / "pre", tmp_path / "ft"
    want = "cuda:0" if device == "cuda" else "cpu"
    assert main(["pretrain", *tiny(data_root, pre, "train.steps=3", "eval.baselines=false", f"device={device}")]) == 0
    assert json.loads((pre / "config.json").read_text())["device"] == want
    state = torch.load(pre / "checkpoint.pt", map_location="cpu", weights_only=True)
    tensors = [*state["model"].values(), *(t for s in state["optimizer"]["state"].values() for t in s.values() if torch.is_tensor(t))]
    assert tensors and all(t.device.type == "cpu" for t in tensors)  # saved device-free
    losses = json.loads((pre / "losses.json").read_text())
    assert len(losses) == 3 and all(v == v and abs(v) < 1e6 for row in losses for v in row.values())
    # resumed on the same device for one more step (train.steps 3 -> 4, an accepted change)
    assert main(["pretrain", *tiny(data_root, pre, "train.steps=4", "eval.baselines=false", f"device={device}", "resume=true",
                                   "resume_changes=true")]) == 0
    assert len(json.loads((pre / "losses.json").read_text())) == 4
    # fine-tuned there (EMA weights, prioritized buffer: the learner's outputs meet CPU-side state), evaluated on both
    assert main(["finetune", f"checkpoint={pre}", f"run_dir={ft}", "collector.workers=0", f"device={device}",
                 *(a for a in FINETUNE if not a.startswith("device=")),
                 "train.ema_decay=0.5", "buffer.sampler=prioritized"]) == 0
    assert json.loads((ft / "timing.json").read_text())["device"] == want
    for where in ("cpu", device):
        assert main(["eval", f"checkpoint={ft}", f"out={tmp_path / ('ev_' + where)}", f"device={where}", *EVAL]) == 0
    cpu, dev = (json.loads((tmp_path / f"ev_{w}" / "report.json").read_text()) for w in ("cpu", device))
    assert json.loads((tmp_path / f"ev_{device}" / "eval_config.json").read_text())["device"] == want
    for agent in cpu:  # the same planner scored on either device: the same PDMS up to float rounding (2 scenes)
        for m in cpu[agent]:
            assert abs(cpu[agent][m] - dev[agent][m]) <= 0.05, (agent, m, cpu[agent][m], dev[agent][m])
