"""Datasets of the embedded highway world: seeds per split, families, shards of scenes
simulated on a local pool or Ray (:mod:`idol_rl.data.distributed`), and an atomic write to a
memory-mapped TensorDict."""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from idol_rl.data import dataset as D
from idol_rl.data.distributed import Backend, Shard, concat_shards, make_shards, run_shards
from idol_rl.data.keys import SCENE_KEYS, Family, Split
from idol_rl.data.validate import validate
from idol_rl.data.workers import ordered_map
from idol_rl.worlds.highway.quality import expert_quality
from idol_rl.worlds.highway.scene import (
    DEFAULT_CONFIG,
    WORLD_VERSION,
    SceneConfig,
    SceneGenerationError,
    simulate_scene,
)

#: Family mix per split. The hard split (navhard-like) favours junctions and dense traffic
#: and doubles the rate of rare events (closures, crossings, parked cars).
FAMILY_WEIGHTS: dict[Split, dict[Family, float]] = {
    s: {Family.HIGHWAY_DENSE: 0.2, Family.HIGHWAY_SPARSE: 0.15, Family.MERGE: 0.15, Family.INTERSECTION: 0.2,
        Family.ROUNDABOUT: 0.15, Family.CURVED: 0.15}
    for s in (Split.TRAIN, Split.VAL, Split.TEST)
}
FAMILY_WEIGHTS[Split.HARD] = {Family.HIGHWAY_DENSE: 0.2, Family.HIGHWAY_SPARSE: 0.0, Family.MERGE: 0.2,
                              Family.INTERSECTION: 0.3, Family.ROUNDABOUT: 0.2, Family.CURVED: 0.1}

MAX_ATTEMPTS = 5


def scene_seed(seed: int, split: Split, index: int, attempt: int = 0) -> int:
    """Seed of scene ``index`` of ``split``: distinct entropy per (seed, split, index), so
    splits are disjoint by construction and a scene never depends on the dataset size."""
    state = np.random.SeedSequence([int(seed), int(split), int(index), int(attempt)]).generate_state(2, np.uint32)
    return int(state[0]) << 31 | int(state[1]) >> 1  # a non-negative int64


def scene_family(seed: int, split: Split, index: int, families: list[Family] | None = None) -> Family:
    weights = FAMILY_WEIGHTS[Split(split)]
    if families:
        weights = {f: (weights.get(f, 0.0) or 1.0) for f in families}
    fams = [f for f, w in weights.items() if w > 0]
    p = np.array([weights[f] for f in fams])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(split), int(index), 7919]))
    return fams[int(rng.choice(len(fams), p=p / p.sum()))]


def _scene_task(args) -> tuple[int, dict[str, np.ndarray], dict]:
    index, seed, split, families, cfg = args
    family = scene_family(seed, split, index, families)
    last = None
    for attempt in range(MAX_ATTEMPTS):
        s = scene_seed(seed, split, index, attempt)
        try:
            arrays = simulate_scene(s, family, split, cfg)
        except SceneGenerationError as err:
            last = err
            continue
        arrays["meta.scene_id"] = np.int64(index)
        info = {"family": int(family), "attempts": attempt + 1, **expert_quality(arrays),
                "crashed": bool(arrays.pop("diag.ego_crashed")), "entities": int(arrays.pop("diag.num_entities"))}
        return index, arrays, info
    raise SceneGenerationError(f"scene {index} of split {Split(split).name.lower()} failed {MAX_ATTEMPTS} times: {last}")


def to_tensordict(arrays: dict[str, np.ndarray]) -> TensorDict:
    """One scene's arrays (dotted keys) as a TensorDict with batch size []; the simulator's
    ``diag.*`` side figures are not part of the scene and are left out."""
    td = TensorDict({}, batch_size=[])
    for name, value in arrays.items():
        if name.startswith("diag."):
            continue
        td.set(tuple(name.split(".")), torch.as_tensor(np.asarray(value)))
    return td


def generate_scene(index: int, split: Split = Split.TRAIN, seed: int = 0, families: list[Family] | None = None,
                   config: SceneConfig = DEFAULT_CONFIG) -> TensorDict:
    """Scene ``index`` of a split, as a validated TensorDict with batch size []."""
    _, arrays, _ = _scene_task((index, seed, Split(split), families, config))
    return validate(to_tensordict(arrays))


def _iter_scenes(indices, seed, split, families, cfg, workers):
    tasks = [(i, seed, split, families, cfg) for i in indices]
    if workers <= 1:
        yield from map(_scene_task, tasks)
        return
    yield from ordered_map(_scene_task, tasks, workers, chunksize=4)


def generate_scenes(num_scenes: int, split: Split = Split.TRAIN, seed: int = 0, workers: int = 1,
                    families: list[Family] | None = None, config: SceneConfig = DEFAULT_CONFIG,
                    progress: bool = False) -> tuple[TensorDictBase, list[dict]]:
    """Generate scenes in memory: a TensorDict [N] and per-scene generation info."""
    scenes, infos = [], []
    it = _iter_scenes(range(num_scenes), seed, Split(split), families, config, workers)
    for _, arrays, info in tqdm(it, total=num_scenes, disable=not progress, desc="scenes"):
        scenes.append(to_tensordict(arrays))
        infos.append(info)
    return validate(torch.stack(scenes)), infos


def summarize(infos: list[dict]) -> dict:
    """Counts and expert off-road / contact rates per family."""
    rows = {}
    for fam in Family:
        sel = [i for i in infos if i["family"] == int(fam)]
        if not sel:
            continue
        rows[fam.name.lower()] = {
            "scenes": len(sel),
            "offroad_rate": float(np.mean([i["offroad"] for i in sel])),
            "collision_rate": float(np.mean([i["collision"] for i in sel])),
            "mean_entities": float(np.mean([i["entities"] for i in sel])),
        }
    rows["all"] = {
        "scenes": len(infos),
        "offroad_rate": float(np.mean([i["offroad"] for i in infos])) if infos else 0.0,
        "collision_rate": float(np.mean([i["collision"] for i in infos])) if infos else 0.0,
        "mean_entities": float(np.mean([i["entities"] for i in infos])) if infos else 0.0,
    }
    return rows


#: a shard's per-scene generation info, beside its scenes
INFOS = "infos.json"


@dataclass(frozen=True)
class SimulateShard:
    """Simulate the scenes of one shard (a worker's task) into ``FOLDER/scenes`` (a memory-mapped
    TensorDict [b]) and their generation info into ``FOLDER/infos.json``."""

    seed: int
    split: Split
    families: list[Family] | None
    config: SceneConfig

    def __call__(self, shard: Shard, folder: Path) -> None:
        scenes, infos = [], []
        for index in range(shard.start, shard.stop):
            _, arrays, info = _scene_task((index, self.seed, self.split, self.families, self.config))
            scenes.append(validate(to_tensordict(arrays)))
            infos.append(info)
        torch.stack(scenes).memmap(folder / D.SCENES)
        (folder / INFOS).write_text(json.dumps(infos))


def generate_dataset(out: str | os.PathLike, num_scenes: int, split: Split = Split.TRAIN, seed: int = 0,
                     workers: int = 1, families: list[Family] | None = None, config: SceneConfig = DEFAULT_CONFIG,
                     overwrite: bool = False, progress: bool = True, backend: Backend | None = None,
                     shard_size: int = 8) -> tuple[Path, dict]:
    """Generate ``num_scenes`` scenes of ``split`` into the dataset folder ``out``.

    The scenes are simulated in shards of ``shard_size`` on ``backend`` (default: local with
    ``workers`` processes) into the shard store ``.OUT.shards`` beside ``out``, which a rerun
    continues (finished shards are not simulated again) and a finished dataset removes. They
    are then copied in scene order into a memory-mapped TensorDict in a temporary sibling
    folder, which is renamed to ``out`` once complete (never half a dataset under the final
    name). The scenes do not depend on the backend, the workers or the shard size. Returns the
    folder and the manifest written with it.
    """
    if num_scenes <= 0:
        raise ValueError(f"num_scenes must be positive, got {num_scenes}")
    split = Split(split)
    out = Path(out)
    backend = backend or Backend(workers=max(int(workers), 1))
    start = time.perf_counter()
    work = SimulateShard(int(seed), split, None if families is None else list(families), config)
    inputs = {"world": "highway", "world_version": WORLD_VERSION, "seed": int(seed), "split": int(split),
              "families": None if families is None else [int(f) for f in families], "config": asdict(config)}
    store = out.with_name(f".{out.name}.shards")
    with D.folder_lock(out):  # the shard store too is written under the dataset's lock
        with D.staged_dataset(out, overwrite=overwrite) as tmp:
            bar = tqdm(total=num_scenes, disable=not progress, desc=f"generate {split.name.lower()}")
            with bar:
                folders = run_shards(work, make_shards(num_scenes, shard_size), store, inputs, backend,
                                     on_done=lambda shard, finished, total: bar.update(shard.size))
            storage = concat_shards(folders, D.SCENES, num_scenes, tmp / D.SCENES)
            infos: list[dict] = [info for folder in folders for info in json.loads((folder / INFOS).read_text())]
            elapsed = time.perf_counter() - start
            summary = summarize(infos)
            del storage
            manifest = D.write_dataset_manifest(tmp, {
                "world": "highway",
                "world_version": WORLD_VERSION,
                "split": split.name.lower(),
                "seed": int(seed),
                "num_scenes": num_scenes,
                "scene_seeds": [scene_seed(seed, split, i, infos[i]["attempts"] - 1) for i in range(num_scenes)],
                "families": {k: v["scenes"] for k, v in summary.items() if k != "all"},
                "quality": summary,
                "config": asdict(config),
                "keys": [s.name for s in SCENE_KEYS],
                "generation_seconds": elapsed,
                "workers": backend.workers,
            })
        shutil.rmtree(store, ignore_errors=True)
    return out, manifest
