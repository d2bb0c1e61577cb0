"""idol_rl/device.py on the CPU: the ``device`` key's resolution and errors, CPU objects left
alone, checkpoints with CPU tensors only; and the sweep that finds tensors created off their
inputs' device (torch's default device set to "meta": a tensor created without ``device=``
lands there, and the first op mixing it with a CPU input raises, as a CPU tensor beside CUDA
inputs would)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from idol_rl.device import cpu_state, module_device, on_cpu, resolve_device, to_device
from tests.cuda import CUDA
from tests.modules.helpers import build, make_obs


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def two_gpus(monkeypatch):
    """torch told it sees two GPUs (only the resolution is exercised: nothing is allocated)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    monkeypatch.delenv("LOCAL_RANK", raising=False)


def test_auto_is_the_cpu_without_cuda_and_cuda_is_refused_naming_the_key(no_cuda):
    assert resolve_device("auto") == resolve_device("cpu") == resolve_device(" CPU ") == torch.device("cpu")
    for value in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=rf"key 'device'='{value}' but torch sees no CUDA device.*use device=cpu or device=auto"):
            resolve_device(value)


@pytest.mark.parametrize("value", ["foo", "gpu", "cuda:", "cuda:x", "cuda:-1", "mps", ""])
def test_a_bad_value_is_refused_naming_the_key_and_the_choices(value):
    with pytest.raises(ValueError, match=r"key 'eval.device' must be one of auto \| cpu \| cuda \| cuda:N, got"):
        resolve_device(value, key="eval.device")


def test_cuda_indices_and_torchrun_ranks(two_gpus, monkeypatch):
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"key 'device'='cuda:2': cuda:2 does not exist \(torch sees 2 CUDA device"):
        resolve_device("cuda:2")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda", 1)  # each rank its own GPU
    with pytest.raises(ValueError, match=r"names one GPU for every rank of a torchrun launch \(WORLD_SIZE=2\): use device=cuda"):
        resolve_device("cuda:0")
    assert resolve_device("cpu") == torch.device("cpu")


def test_cpu_objects_are_neither_moved_nor_copied():
    td = TensorDict({"a": torch.zeros(2, 3), "b": {"c": torch.ones(2)}}, batch_size=[2])
    assert to_device(td, torch.device("cpu")) is td
    planner = build()
    assert module_device(planner) == torch.device("cpu") and on_cpu(planner) is planner
    state = {"model": planner.state_dict(), "step": 3, "history": [{"loss": 1.0}], "pair": (torch.ones(1), 2)}
    same = cpu_state(state)
    assert same is state and same["model"] is state["model"] and hasattr(same["model"], "_metadata")


def test_checkpoint_holds_cpu_tensors_and_loads_weights_only_with_map_location(tmp_path):
    from idol_rl.trainers.common import CHECKPOINT, load_checkpoint, save_checkpoint

    planner = build()
    save_checkpoint(tmp_path, {"model": planner.state_dict(), "step": 1})
    for state in (load_checkpoint(tmp_path), torch.load(tmp_path / CHECKPOINT, map_location="cpu", weights_only=True)):
        assert all(t.device.type == "cpu" for t in state["model"].values())
        other = build(seed=1)
        other.load_state_dict(state["model"], strict=True)
        assert all(torch.equal(a, b) for a, b in zip(planner.state_dict().values(), other.state_dict().values(), strict=True))


def _under_meta(fn, *args, **kwargs):
    """Run ``fn`` with torch's default device "meta" (its CPU inputs made before)."""
    with torch.device("meta"):
        return fn(*args, **kwargs)


@pytest.mark.parametrize(("version", "traffic"), [("v1", "log"), ("v2", "reactive")])
def test_the_scorer_creates_no_tensor_off_its_inputs_device(small_dataset, version, traffic):
    from idol_rl.data import load_scenes
    from idol_rl.sim import PDMScorer

    scenes = load_scenes(small_dataset[0])[:2].to_tensordict()
    traj = scenes["expert", "trajectory"][:, None].expand(2, 3, 8, 3).clone().float()
    traj[:, 1, :, 1] += 1.0  # a candidate 1 m to the left
    scorer = PDMScorer(version, traffic=traffic)
    _under_meta(scorer.pdm_closed_states, scenes)  # first: the scorer's cached operators are built under meta too
    pdm = scorer.pdm_closed_states(scenes)
    _under_meta(scorer, scenes, traj, pdm_closed=pdm)


def test_the_planner_and_its_losses_create_no_tensor_off_their_inputs_device():
    from idol_rl.objectives import IDOLLoss, total_loss
    from idol_rl.paths import config_dir

    planner = build().train()
    obs = make_obs(planner.config, 2)
    _under_meta(lambda: planner(obs.clone()))
    from omegaconf import OmegaConf

    loss = IDOLLoss.from_config(OmegaConf.load(config_dir() / "loss" / "idol.yaml"))
    out = planner(obs.clone())
    k = planner.anchors.shape[0]
    gen = torch.Generator().manual_seed(0)
    out.set(("expert", "trajectory"), planner.anchors[:2].clone() + 0.1 * torch.randn(2, 8, 3, generator=gen))
    out.set("candidates", {"trajectory": planner.anchors.expand(2, k, 8, 3).clone(), "label_valid": torch.ones(2, k, dtype=torch.bool),
                           "score": torch.rand(2, k, generator=gen), **{m: torch.rand(2, k, generator=gen) for m in planner.metrics}})
    out.set(("plan", "future_index"), torch.zeros(2, dtype=torch.long))
    hb, wb = planner.config.geometry.bev_size
    steps = out.get(("plan", "bev_future_logits")).shape[1]
    out.set("target", {"bev_semantic": torch.zeros(2, hb, wb, dtype=torch.long),
                       "bev_semantic_future": torch.zeros(2, steps, hb, wb, dtype=torch.long)})
    _under_meta(lambda: total_loss(loss(out)).backward())


def test_the_cuda_marker_is_registered(pytestconfig):
    """tests/cuda.py's ``cuda`` marker is in the pytest config (``pytest -m cuda`` runs the GPU tests)."""
    assert any(line.startswith("cuda:") for line in pytestconfig.getini("markers"))
    assert CUDA[0].name == "cuda" and CUDA[1].name == "skipif"
