"""Shared fixtures: small generated datasets, made once per test session."""

from __future__ import annotations

import os

os.environ.setdefault("WANDB_MODE", "disabled")

import pytest  # noqa: E402

import idol_rl  # noqa: E402, F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch  # noqa: E402

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture(scope="session")
def family_scenes():
    """Two scenes of every family of the highway world (in memory, TensorDict [12])."""
    from idol_rl.data.keys import Family, Split
    from idol_rl.worlds.highway import generate_scene

    scenes = [generate_scene(i, Split.TRAIN, seed=11, families=[f]) for f in Family for i in range(2)]
    return torch.stack(scenes)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A 24-scene train dataset on disk (all families), written by generate_dataset."""
    from idol_rl.worlds.highway import generate_dataset

    out = tmp_path_factory.mktemp("datasets") / "train"
    path, manifest = generate_dataset(out, 24, seed=3, workers=1, progress=False)
    return path, manifest
