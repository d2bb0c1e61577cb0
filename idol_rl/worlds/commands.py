"""``idol-rl generate``: scenes of a world into an on-disk dataset, with a summary table."""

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
