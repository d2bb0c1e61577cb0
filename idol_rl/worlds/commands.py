"""``idol-rl generate``: scenes of a world into an on-disk dataset, with a summary table;
``idol-rl validate``: check such a dataset and the caches next to it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from idol_rl.data.keys import CURRENT_INDEX, Family, ObjectClass, Split


def _split(name: str) -> Split:
    try:
        return Split[str(name).upper()]
    except KeyError:
        raise ValueError(f"split={name!r} is not one of {[s.name.lower() for s in Split]}") from None


def _families(names) -> list[Family] | None:
    if names is None:
        return None
    out = []
    for n in names:
        try:
            out.append(Family[str(n).upper()])
        except KeyError:
            raise ValueError(f"world.families: {n!r} is not one of {[f.name.lower() for f in Family]}") from None
    return out


def scene_config(world: DictConfig):
    """The world's SceneConfig from its ``scene`` block (every field must be given)."""
    from dataclasses import fields

    from idol_rl.worlds.highway import SceneConfig

    given = OmegaConf.to_container(world.scene, resolve=True)
    names = {f.name for f in fields(SceneConfig)}
    if set(given) != names:
        raise ValueError(f"world.scene: keys {sorted(set(given) ^ names)} do not match SceneConfig fields")
    return SceneConfig(**given)


def object_class_counts(scenes) -> dict[str, int]:
    cls = scenes["world", "objects", "class"].numpy()
    valid = scenes["world", "objects", "valid"][:, :, CURRENT_INDEX].numpy()
    counts = np.bincount(cls[valid].ravel(), minlength=len(ObjectClass))
    return {c.name.lower(): int(counts[c]) for c in ObjectClass}


def format_table(manifest: dict, class_counts: dict[str, int], elapsed: float) -> str:
    q = manifest["quality"]
    lines = [
        f"dataset {manifest['split']} of world {manifest['world']} ({manifest['world_version']}): "
        f"{manifest['num_scenes']} scenes in {elapsed:.1f} s "
        f"({manifest['num_scenes'] / max(elapsed, 1e-9):.2f} scenes/s with {manifest['workers']} workers)",
        "",
        "| family | scenes | share | entities/scene | expert off-road | expert contact |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    n = max(manifest["num_scenes"], 1)
    for fam, row in q.items():
        name = f"**{fam}**" if fam == "all" else fam
        lines.append(f"| {name} | {row['scenes']} | {row['scenes'] / n:.0%} | {row['mean_entities']:.1f} | "
                     f"{row['offroad_rate']:.1%} | {row['collision_rate']:.1%} |")
    lines += ["", "| object class (at t = 0) | count |", "|---|---:|"]
    lines += [f"| {k} | {v} |" for k, v in class_counts.items()]
    return "\n".join(lines)


def generate(cfg: DictConfig) -> int:
    from idol_rl.data import load_scenes
    from idol_rl.schema import Generate, check_config

    check_config(cfg, Generate, groups=("world",))

    world = cfg.world
    if world.name != "highway":
        raise ValueError(f"world={world.name!r}: only the embedded 'highway' world generates scenes; "
                         "the NAVSIM world reads existing OpenScene logs")
    from idol_rl.worlds.highway import generate_dataset

    start = time.perf_counter()
    out, manifest = generate_dataset(
        Path(cfg.out), int(cfg.num_scenes), split=_split(cfg.split), seed=int(cfg.seed), workers=int(cfg.workers),
        families=_families(world.families), config=scene_config(world), overwrite=bool(cfg.overwrite),
        progress=bool(cfg.progress))
    elapsed = time.perf_counter() - start
    scenes = load_scenes(out)
    print(format_table(manifest, object_class_counts(scenes), elapsed))
    print(f"\nwrote {out}")
    return 0


def validate_command(cfg: DictConfig) -> int:
    """``idol-rl validate dataset=DIR``: the dataset, its feature cache and its metric caches,
    each against its manifest's sizes and SHA-256, the key contract and finite values. Prints
    one row per folder; returns 1 if any check failed (each problem named on its own line)."""
    import json
    import sys

    import torch

    from idol_rl.data import load_scenes, validate
    from idol_rl.data.dataset import FILES, MANIFEST, DatasetError
    from idol_rl.data.keys import SENSOR_KEYS
    from idol_rl.data.validate import SceneValidationError
    from idol_rl.sensors.features import features_path, load_features
    from idol_rl.sim.cache import META, MetricCacheError, load_metric_cache

    dataset = Path(cfg.dataset)
    rows, problems = [], []

    def check(name: str, folder: Path, manifest_name: str, load) -> None:
        try:
            load()
            table = json.loads((folder / manifest_name).read_text()).get(FILES, {})
            rows.append((name, folder, len(table), sum(e["size"] for e in table.values()), "ok"))
        except (DatasetError, MetricCacheError, SceneValidationError, ValueError, OSError) as err:
            rows.append((name, folder, "-", "-", "FAILED"))
            problems.append(f"{folder}: {err}")

    def scenes() -> None:
        validate(load_scenes(dataset, verify=True))  # the contract with finite values

    def features() -> None:
        validate(load_features(dataset, verify=True), SENSOR_KEYS, required=SENSOR_KEYS)

    check("dataset", dataset, MANIFEST, scenes)
    if features_path(dataset).exists():
        check("feature cache", features_path(dataset), MANIFEST, features)
    for cache_dir in sorted(dataset.glob("metric_cache_*")):
        def labels(path=cache_dir) -> None:
            td = load_metric_cache(path, verify=True)
            bad = sum(int((~torch.isfinite(v)).sum()) for v in td["candidates"].values() if v.is_floating_point())
            if bad:
                raise MetricCacheError(f"'{path}' holds {bad} non-finite labels")
        check("metric cache", cache_dir, META, labels)
    print("| folder | path | files | bytes | result |\n|---|---|---:|---:|---|")
    for name, folder, files, size, result in rows:
        print(f"| {name} | {folder} | {files} | {size} | {result} |")
    for line in problems:
        print(f"idol-rl validate: {line}", file=sys.stderr)
    return 1 if problems else 0
