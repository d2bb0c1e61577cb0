"""Shared fixtures: small generated datasets, made once per test session."""

from __future__ import annotations

import os

os.environ.setdefault("WANDB_MODE", "disabled")
# Each pytest-xdist worker gets its share of the cores (all of them without xdist, at most 2):
# two workers that each ran 2 OpenMP threads on a 2-core machine would oversubscribe it. In a
# worker the environment variable also reaches the numpy/BLAS pools and the processes the tests
# start (torchrun, spawned collectors); set before torch is imported, an explicit value wins.
# Only workers set it: the xdist controller loads this file too, and its value would be inherited.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
THREADS = max(1, min(2, (os.cpu_count() or 1) // _WORKERS))
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))

import pytest  # noqa: E402

import idol_rl  # noqa: E402, F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch  # noqa: E402

torch.set_num_threads(THREADS)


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


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of 2 CPUs for one test module (skipped without Ray), shut down after it. Its
    workers import this checkout (idol_rl and tests/) whatever the installed copy."""
    from pathlib import Path

    ray = pytest.importorskip("ray")
    root = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])
    with pytest.MonkeyPatch.context() as patch:
        # Ray's memory monitor kills workers when the node's memory is nearly full, which on a shared
        # CI machine is other jobs' doing: off for the tests' Ray (read by the raylet at start)
        patch.setenv("RAY_memory_monitor_refresh_ms", "0")
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=200 * 2**20,
                 runtime_env={"env_vars": {"PYTHONPATH": path}})
        try:
            yield ray
        finally:
            ray.shutdown()
