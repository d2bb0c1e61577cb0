"""The data commands: ``idol-rl generate``, ``validate``, ``anchors``, ``cache`` and ``features``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from idol_rl.data.keys import CURRENT_INDEX, ObjectClass, Split
from idol_rl.worlds.config import families, scene_config


def _split(name: str) -> Split:
    try:
        return Split[str(name).upper()]
    except KeyError:
        raise ValueError(f"split={name!r} is not one of {[s.name.lower() for s in Split]}") from None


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
    from idol_rl.commands.schema import Generate, check_config
    from idol_rl.data import load_scenes
    from idol_rl.data.distributed import Backend

    check_config(cfg, Generate, groups=("world",))

    world = cfg.world
    if world.name == "navsim":
        from idol_rl.commands.navsim import generate_navsim

        return generate_navsim(cfg)
    if world.name != "highway":
        raise ValueError(f"world={world.name!r}: the worlds are 'highway' (embedded) and 'navsim' (OpenScene logs)")
    if cfg.num_scenes is None:
        raise ValueError("num_scenes=null (every scene) is for world=navsim; the highway world needs a number")
    from idol_rl.worlds.highway import generate_dataset

    start = time.perf_counter()
    out, manifest = generate_dataset(
        Path(cfg.out), int(cfg.num_scenes), split=_split(cfg.split), seed=int(cfg.seed), workers=int(cfg.workers),
        families=families(world.families), config=scene_config(world), overwrite=bool(cfg.overwrite),
        progress=bool(cfg.progress), backend=Backend.from_config(cfg), shard_size=int(cfg.shard_size))
    elapsed = time.perf_counter() - start
    scenes = load_scenes(out)
    print(format_table(manifest, object_class_counts(scenes), elapsed))
    print(f"\nwrote {out}")
    return 0


def validate_command(cfg: DictConfig) -> int:
    """``idol-rl validate dataset=DIR``: the dataset, its feature cache and its metric caches,
    each against its manifest's sizes and SHA-256, the key contract and finite values. Prints
    one row per folder; returns 1 if any check failed (each problem named on its own line)."""
    import sys

    from idol_rl.collectors.metric_cache import META, MetricCacheError, load_metric_cache
    from idol_rl.commands.schema import Validate, check_config
    from idol_rl.data import load_scenes, validate
    from idol_rl.data.dataset import FILES, MANIFEST, DatasetError
    from idol_rl.data.keys import SENSOR_KEYS
    from idol_rl.data.validate import SceneValidationError
    from idol_rl.sensors.features import features_path, load_features

    check_config(cfg, Validate)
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


def anchors(cfg: DictConfig) -> int:
    """``idol-rl anchors dataset=DIR k=256 out=FILE [eval_dataset=DIR2]``: build, report the
    coverage of the training trajectories (and of a held-out dataset's), write."""
    from idol_rl.commands.schema import Anchors, check_config
    from idol_rl.data import load_manifest
    from idol_rl.data.anchors import anchor_coverage, build_anchors, expert_trajectories, format_coverage, save_anchors

    check_config(cfg, Anchors)
    out = Path(cfg.out)
    if out.exists() and not bool(cfg.overwrite):
        raise FileExistsError(f"anchor file '{out}' exists; pass overwrite=true to replace it")
    anchors, manifest = build_anchors(Path(cfg.dataset), int(cfg.k), seed=int(cfg.seed), n_init=int(cfg.n_init),
                                      max_iterations=int(cfg.max_iterations), tolerance=float(cfg.tolerance))
    if cfg.eval_dataset is not None:
        held_out = anchor_coverage(anchors, expert_trajectories(cfg.eval_dataset))
        split = load_manifest(cfg.eval_dataset).get("split")
        manifest["coverage_eval"] = {"path": str(cfg.eval_dataset), "split": split, **held_out}
    save_anchors(out, anchors, manifest, overwrite=bool(cfg.overwrite))
    print("training trajectories (in-sample):\n" + format_coverage(manifest["coverage"]))
    if "coverage_eval" in manifest:
        print(f"\nheld-out trajectories of '{cfg.eval_dataset}' (split {manifest['coverage_eval']['split']}):\n"
              + format_coverage(manifest["coverage_eval"]))
    print(f"\nk-means: k={manifest['k']} seed={manifest['seed']} inertia={manifest['inertia']:.3f} "
          f"({manifest['iterations']} iterations)")
    print(f"wrote {out}")
    return 0


def cache(cfg: DictConfig) -> int:
    """Entry point of ``idol-rl cache`` (configs/cache.yaml)."""
    from idol_rl.collectors.metric_cache import META, build_metric_cache, load_metric_cache
    from idol_rl.commands.schema import Cache, check_config
    from idol_rl.data.distributed import Backend

    check_config(cfg, Cache)
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    start = time.perf_counter()
    out = build_metric_cache(
        cfg.dataset,
        cfg.anchors,
        version=str(cfg.version),
        human_filter=None if cfg.human_filter is None else bool(cfg.human_filter),
        traffic=str(cfg.traffic),
        batch_size=int(cfg.batch_size),
        out=cfg.out,
        overwrite=bool(cfg.overwrite),
        progress=bool(cfg.progress),
        backend=Backend.from_config(cfg),
        threads=int(cfg.threads),
    )
    meta = json.loads((out / META).read_text())
    td = load_metric_cache(out, traffic=str(cfg.traffic))
    elapsed = time.perf_counter() - start
    total = meta["num_scenes"] * meta["num_anchors"]
    print(f"metric cache '{out}': {meta['num_scenes']} scenes x {meta['num_anchors']} anchors, version {meta['version']}, {meta['traffic']} traffic, {elapsed:.1f} s ({total / max(elapsed, 1e-9):.0f} proposals/s; backend={cfg.backend} workers={cfg.workers})")
    print("| metric | mean |\n|---|---:|")
    for m in meta["metrics"]:
        key = "score" if m in ("pdms", "epdms") else m
        print(f"| {m} | {float(td['candidates', key].float().mean()):.4f} |")
    return 0


def features(cfg: DictConfig) -> int:
    """``idol-rl features dataset=DIR``: build DIR/features and print the render rates."""
    from idol_rl.commands.schema import Features, check_config
    from idol_rl.data.distributed import Backend
    from idol_rl.sensors.features import build_feature_cache, sensor_config

    check_config(cfg, Features, groups=("lidar", "camera", "bev", "source"))
    sensors = sensor_config(cfg)
    out, manifest = build_feature_cache(Path(cfg.dataset), sensors, overwrite=bool(cfg.overwrite), progress=bool(cfg.progress),
                                        backend=Backend.from_config(cfg), shard_size=int(cfg.shard_size))
    n, total = manifest["num_scenes"], manifest["seconds"]["total"]
    rates = ", ".join(f"{k} {v:.2f}/s" for k, v in manifest["renders_per_second"].items())
    print(f"rendered {n} scenes in {total:.1f} s ({n / max(total, 1e-9):.2f} scenes/s with {manifest['workers']} workers; "
          f"renders per second per process: {rates})")
    fell = manifest["synthetic_fallback"]["count"]
    print(f"camera and LiDAR: {manifest['camera_lidar_source']}"
          + (f" ({fell} scenes synthetic, source.missing=synthetic: listed in the manifest)" if fell else ""))
    print(f"wrote {out}")
    return 0
