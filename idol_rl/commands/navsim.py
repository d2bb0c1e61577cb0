"""The NAVSIM world's commands: ``idol-rl export`` and ``idol-rl generate world=navsim``."""

from __future__ import annotations

import time
from pathlib import Path

from omegaconf import DictConfig


def export(cfg: DictConfig) -> int:
    """``idol-rl export dataset=DIR out=ROOT``: the dataset's scenes in NAVSIM's layout."""
    from idol_rl.commands.schema import Export, check_config
    from idol_rl.data import load_scenes
    from idol_rl.worlds.navsim import export_scenes

    check_config(cfg, Export)
    renderer = None
    if bool(cfg.sensor_blobs):
        from idol_rl.sensors.blobs import SyntheticBlobs

        renderer = SyntheticBlobs()
    start = time.perf_counter()
    scenes = load_scenes(cfg.dataset)
    manifest = export_scenes(scenes, Path(cfg.out), split=cfg.split, location=str(cfg.location),
                             map_version=str(cfg.map_version), renderer=renderer, overwrite=bool(cfg.overwrite),
                             source=str(cfg.dataset))
    elapsed = time.perf_counter() - start
    print(f"exported {manifest['num_scenes']} scenes of '{cfg.dataset}' in {elapsed:.1f} s: "
          f"{len(manifest['logs'])} logs in {Path(cfg.out) / 'navsim_logs' / manifest['split']}, map "
          f"{Path(cfg.out) / 'maps' / manifest['location'] / manifest['map_version'] / 'map.gpkg'}"
          + (f", sensor blobs in {Path(cfg.out) / 'sensor_blobs' / manifest['split']}" if manifest["sensor_blobs"] else " (no sensor blobs)"))
    print(f"read back: idol-rl generate world=navsim world.data_root={cfg.out} world.maps_root={Path(cfg.out) / 'maps'} "
          f"split={manifest['split'] if manifest['split'] in ('train', 'val', 'test', 'hard') else 'test'} "
          f"world.log_folder={manifest['split']} num_scenes=null out=DIR")
    return 0


def generate_navsim(cfg: DictConfig) -> int:
    """``idol-rl generate world=navsim ...``: read NAVSIM logs and maps into a dataset folder,
    in this process (``backend=local``) or in shards of ``shard_size`` logs on Ray (``backend=ray``)."""
    from idol_rl.commands.schema import NavsimWorld, check_config
    from idol_rl.data.distributed import Backend
    from idol_rl.data.keys import Split
    from idol_rl.worlds.config import navsim_scene_filter, navsim_sizes
    from idol_rl.worlds.navsim import import_dataset

    world = cfg.world
    check_config(world, NavsimWorld, groups=("scene",))
    sizes = navsim_sizes(world)
    scene_filter = navsim_scene_filter(world, None if cfg.num_scenes is None else int(cfg.num_scenes))
    split = Split[str(cfg.split).upper()]
    start = time.perf_counter()
    out, manifest = import_dataset(Path(cfg.out), world.data_root, world.maps_root, split=split,
                                   log_folder=str(world.log_folder or cfg.split), scene_filter=scene_filter, sizes=sizes,
                                   on_error=str(world.on_error), sensors=str(world.sensors), overwrite=bool(cfg.overwrite),
                                   progress=bool(cfg.progress),
                                   # backend=local reads the logs one after the other here (and stops at num_scenes);
                                   # ray reads them in shards of shard_size logs, one Ray task each
                                   backend=Backend.from_config(cfg) if str(cfg.backend) == "ray" else None,
                                   shard_size=int(cfg.shard_size))
    elapsed = time.perf_counter() - start
    print(f"read {manifest['num_scenes']} NAVSIM scenes from {len(set(manifest['log_names']))} logs of "
          f"'{manifest['data_root']}' in {elapsed:.1f} s ({manifest['num_scenes'] / max(elapsed, 1e-9):.2f} scenes/s)")
    if manifest["skipped"]:
        print(f"skipped {len(manifest['skipped'])} (world.on_error=skip; all listed in {out / 'manifest.json'}):")
        for row in manifest["skipped"][:10]:
            print(f"  {row['file']} {row['token'] or '(whole log)'}: {row['reason']}")
    print(f"\nwrote {out}")
    return 0
