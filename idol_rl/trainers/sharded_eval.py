"""``idol-rl eval`` on shards of the test split (issue 16), on any :class:`Backend`.

Each shard scores, on its scenes, the planner of a checkpoint (every candidate: the
diagnostics need them) and the per-scene baselines, and writes their per-scene scores (the
TensorDicts [b] of :func:`idol_rl.evaluation.score_scenes`); this process joins them in scene
order and computes the report from them as :func:`idol_rl.trainers.pretrain.evaluate` does.

A worker is sent paths and options, never a model or data: it loads the checkpoint itself
(``torch.load(weights_only=True)``, once per process) and maps the test split and its feature
cache read-only, reading only its scenes. The ego-status MLP baseline is fitted on the train
split, which is not per scene: this process fits it once and ships its weights as a file in
the shard store. A shard is whole scoring batches (``shard_size`` a multiple of
``batch_size``), so every batch a worker scores is one that a single process scores, and the
report does not depend on the backend, the workers or the shard size.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tqdm import tqdm

from idol_rl.data import load_scenes
from idol_rl.data.dataset import MANIFEST, atomic_write, folder_lock, sha256_file
from idol_rl.data.distributed import Backend, Shard, make_shards, open_store, run_shards
from idol_rl.evaluation import EgoStatusMLP, score_scenes
from idol_rl.sensors.features import features_path
from idol_rl.sim import PDMScorer

#: a shard's per-scene scores: [(agent, {key: tensor [b, ...]})] in report order
SCORES = "scores.pt"
#: the fitted ego-status MLP's state_dict, in the shard store
EGO_MLP = "ego_mlp.pt"
#: the shard store, in the report folder
STORE = ".eval.shards"


@dataclass(frozen=True)
class EvalShard:
    """Score the test scenes of one shard (a worker's task) into ``FOLDER/scores.pt``.

    Attributes:
        checkpoint: the checkpoint file (``checkpoint.pt``) whose planner is scored.
        reward_candidates: the planner's reward candidates (``anchor`` | ``candidate``).
        test: the test split's dataset folder (its feature cache inside).
        sensors: the sensor configuration its feature cache was rendered with (checked).
        scorer_version, traffic: the run's scorer (:func:`idol_rl.trainers.common.run_scorer`).
        batch_size: scenes per scoring call.
        device: where the planner and the scorer run ("cpu", "cuda:0").
        ego_mlp: the ego-status MLP's weights file; None: no baselines.
        threads: torch threads of the worker; 0 keeps its default.
    """

    checkpoint: str
    reward_candidates: str
    test: str
    sensors: Any
    scorer_version: str
    traffic: str
    batch_size: int
    device: str
    ego_mlp: str | None = None
    threads: int = 0

    def __call__(self, shard: Shard, folder: Path) -> None:
        from idol_rl.sensors import load_features
        from idol_rl.trainers.pretrain import evaluation_agents

        if self.threads > 0:
            torch.set_num_threads(self.threads)
        planner = load_planner(self.checkpoint, self.reward_candidates, self.device)
        agents = evaluation_agents(planner, None if self.ego_mlp is None else load_ego_mlp(self.ego_mlp))
        rows = slice(shard.start, shard.stop)  # memory-mapped, read-only: only the shard's scenes are read
        scenes, features = load_scenes(self.test)[rows], load_features(self.test, self.sensors)[rows]
        scores = score_scenes(scenes, features, agents, PDMScorer(self.scorer_version, traffic=self.traffic),
                              batch_size=self.batch_size, candidates=True)
        torch.save([(name, td.to_dict()) for name, td in scores.items()], folder / SCORES)


@functools.lru_cache(maxsize=1)
def _cached_planner(checkpoint: str, reward_candidates: str, device: str, stamp: tuple[int, int]):
    from idol_rl.trainers.common import load_checkpoint
    from idol_rl.trainers.finetune import planner_from_checkpoint

    with torch.random.fork_rng(devices=[]):  # building the planner draws initial weights: this process's RNG is left as it was
        return planner_from_checkpoint(load_checkpoint(checkpoint), reward_candidates).to(device).eval()


def load_planner(checkpoint: str, reward_candidates: str, device: str):
    """The checkpoint's planner (strict load, weights only) on ``device``, loaded once per
    process (again when the file changed)."""
    stat = Path(checkpoint).stat()
    return _cached_planner(str(checkpoint), reward_candidates, device, (stat.st_mtime_ns, stat.st_size))


def load_ego_mlp(path: str | os.PathLike) -> EgoStatusMLP:
    """The ego-status MLP of a weights file written by :func:`save_ego_mlp`, in eval mode."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    mlp = EgoStatusMLP(int(state["net.0.weight"].shape[0]))
    mlp.load_state_dict(state, strict=True)
    return mlp.eval()


def ego_mlp_digest(mlp: EgoStatusMLP) -> str:
    """SHA-256 of the MLP's weights (names, shapes and bytes, in state_dict order)."""
    h = hashlib.sha256()
    for name, value in mlp.state_dict().items():
        h.update(f"{name}:{list(value.shape)}:{value.dtype};".encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def save_ego_mlp(mlp: EgoStatusMLP, path: Path) -> None:
    """The MLP's state_dict to ``path``, written to a temporary name and renamed."""
    atomic_write(path, lambda f: torch.save(mlp.state_dict(), f))


def eval_inputs(work: EvalShard, *, shard_size: int, ego_mlp: str | None) -> dict[str, Any]:
    """The inputs that identify an evaluation's shards (a store of other inputs is refused):
    the checkpoint's and the test split's checksums, the scorer, the batching, the device."""
    test = Path(work.test)
    return {"stage": "eval", "checkpoint": work.checkpoint, "checkpoint_sha256": sha256_file(Path(work.checkpoint)),
            "reward_candidates": work.reward_candidates, "test": str(test),
            "test_manifest_sha256": sha256_file(test / MANIFEST),
            "features_manifest_sha256": sha256_file(features_path(test) / MANIFEST),
            "sensors": asdict(work.sensors), "scorer_version": work.scorer_version, "traffic": work.traffic,
            "batch_size": work.batch_size, "shard_size": shard_size, "device": work.device, "threads": work.threads,
            "ego_mlp_sha256": ego_mlp}


def score_test_shards(work: EvalShard, num_scenes: int, out: Path, *, shard_size: int, backend: Backend | None = None,
                      ego_mlp: EgoStatusMLP | None = None, progress: bool = False) -> dict[str, TensorDict]:
    """The per-scene scores (agent -> TensorDict [num_scenes], as :func:`score_scenes` returns
    them with ``candidates=True``) of ``work``'s test split, scored in shards of ``shard_size``
    scenes on ``backend`` in the shard store ``out/.eval.shards`` (with ``ego_mlp``, the fitted
    baseline, there too: its weights file replaces ``work.ego_mlp``). A store of other inputs
    is refused; a rerun skips the shards a stopped one finished. The caller removes the store
    (:func:`remove_store`) once its report is written."""
    if shard_size % work.batch_size:
        raise ValueError(f"key 'shard_size' must be a multiple of batch_size={work.batch_size} (a shard is whole scoring "
                         f"batches), got {shard_size}")
    out = Path(out).resolve()  # the workers' working directory may not be this one (a cluster's nodes)
    store = out / STORE
    digest = None if ego_mlp is None else ego_mlp_digest(ego_mlp)
    if ego_mlp is not None:
        work = replace(work, ego_mlp=str(store / EGO_MLP))
    inputs = eval_inputs(work, shard_size=shard_size, ego_mlp=digest)
    shards = make_shards(num_scenes, shard_size)
    with folder_lock(out):  # the report folder's lock (a .NAME.lock file beside it)
        open_store(store, inputs)
        if ego_mlp is not None:
            save_ego_mlp(ego_mlp, store / EGO_MLP)
        bar = tqdm(total=num_scenes, disable=not progress, desc="eval", unit="scene")
        with bar:
            folders = run_shards(work, shards, store, inputs, backend, on_done=lambda shard, finished, total: bar.update(shard.size))
        parts = [torch.load(folder / SCORES, map_location="cpu", weights_only=True) for folder in folders]
    names = [name for name, _ in parts[0]]
    return {name: torch.cat([TensorDict(dict(part)[name], batch_size=[shard.size]) for shard, part in zip(shards, parts, strict=True)])
            for name in names}


def remove_store(out: Path) -> None:
    """Remove the shard store of an evaluation whose report is written."""
    shutil.rmtree(out / STORE, ignore_errors=True)
