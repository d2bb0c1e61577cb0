"""Checkpoints hold tensors and plain data only: they load with torch.load(weights_only=True)."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from idol_rl.trainers.common import load_checkpoint, rng_state, save_checkpoint, set_rng_state


def draws():
    return torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)]


def test_rng_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.standard_normal()  # a cached gaussian in numpy's state
    save_checkpoint(tmp_path, {"rng": rng_state(), "step": 7})
    want = draws()
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    state = load_checkpoint(tmp_path)  # weights_only=True inside
    set_rng_state(state["rng"])
    assert draws() == want and state["step"] == 7


def test_a_checkpoint_with_arbitrary_objects_is_refused_with_a_clear_error(tmp_path):
    torch.save({"rng": {"numpy": np.random.get_state()}}, tmp_path / "checkpoint.pt")  # pickled numpy objects (old format)
    with pytest.raises(ValueError, match="weights_only=True"):
        load_checkpoint(tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing")


@pytest.mark.parametrize("damage", ["truncated", "random bytes", "empty"])
def test_a_damaged_checkpoint_is_one_clear_error_naming_the_file(tmp_path, damage):
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": {"w": torch.randn(64, 64)}, "step": 3}, path)
    data = path.read_bytes()
    damaged = {"truncated": data[: len(data) // 3], "random bytes": np.random.default_rng(0).bytes(len(data)), "empty": b""}[damage]
    path.write_bytes(damaged)
    with pytest.raises(ValueError, match=rf"checkpoint '{path}' is not a readable torch checkpoint: truncated or corrupted"):
        load_checkpoint(tmp_path)


def test_a_resume_may_switch_the_collector_backend_but_not_its_workers(tmp_path):
    """The collector's transport (local processes or Ray actors) gives the same batches, so a
    resume may change it unasked; the worker count shards the batches and may not."""
    from omegaconf import OmegaConf

    from idol_rl.trainers.common import check_resume

    saved = {"resume": False, "resume_changes": False, "train": {"lr": 0.0},
             "collector": {"workers": 1, "backend": "local", "ray": {"address": None, "max_retries": 3}}}
    wanted = OmegaConf.create(saved)
    wanted.resume = True
    wanted.collector.backend = "ray"
    wanted.collector.ray.address = "auto"
    assert check_resume(saved, wanted, tmp_path, 5) == []
    wanted.collector.workers = 2
    with pytest.raises(ValueError, match=r"collector.workers: 1 -> 2"):
        check_resume(saved, wanted, tmp_path, 5)
    assert not (tmp_path / "resumes.json").exists()
