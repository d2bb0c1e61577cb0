"""The feature cache: camera, LiDAR and BEV targets of every scene of a dataset, rendered
once into a memory-mapped TensorDict so that training never renders.

Layout, next to the scenes of a dataset folder (idol_rl.data.dataset)::

    DIR/features/
      manifest.json   sensor configuration, source dataset (world, split, seed), render rates
      tensors/        TensorDict.memmap of the entries below, batch size [N], scene order of DIR

Entries: ("obs", "camera") [N, 3, H_cam, W_cam] uint8, ("obs", "lidar") [N, 1, H, W] float32,
("target", "bev_semantic") [N, H_bev, W_bev], ("target", "bev_semantic_future")
[N, U, H_bev, W_bev] (expert ego box) and ("target", "bev_scene_future") [N, U, H_bev, W_bev]
(the same scene layers without the ego, for :func:`idol_rl.sensors.bev.stamp_ego`), int64.
Camera and LiDAR are rendered from the scene tensors or read from the NAVSIM sensor files
the scenes name (``source`` block: :class:`idol_rl.sensors.config.SourceConfig`,
:mod:`idol_rl.sensors.files`); the manifest records which (``camera_lidar_source``) and the
scenes that fell back to synthetic ones (``synthetic_fallback``).
The folder is written under a temporary name and renamed into place; the manifest records
the size and SHA-256 of every file of ``tensors/`` (checked as for datasets:
:mod:`idol_rl.data.dataset`).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from idol_rl.data.dataset import (
    FILES,
    DatasetError,
    check_files,
    load_manifest,
    load_scenes,
    read_manifest,
    staged_folder,
    write_manifest,
)
from idol_rl.data.distributed import Backend, Shard, concat_shards, make_shards, run_shards
from idol_rl.data.keys import SENSOR_KEYS
from idol_rl.data.validate import validate
from idol_rl.sensors.bev import bev_targets
from idol_rl.sensors.camera import render_camera
from idol_rl.sensors.config import BEVConfig, CameraConfig, LidarConfig, SensorConfig, SensorConfigError, SourceConfig
from idol_rl.sensors.ego_status import ego_status
from idol_rl.sensors.files import SceneFiles, SensorFileError, load_sensor_files, read_scene_features
from idol_rl.sensors.grid import check_single_scene
from idol_rl.sensors.lidar import render_lidar

FEATURES = "features"
MANIFEST = "manifest.json"
TENSORS = "tensors"
FORMAT_VERSION = 2  # 2: the manifest records every file's size and SHA-256
SENSORS = ("camera", "lidar", "bev")
BLOCKS = ("lidar", "camera", "bev", "source")  #: the blocks of configs/features.yaml that make a SensorConfig
FALLBACK_REASONS = 20  #: reasons the manifest keeps of the scenes that fell back to synthetic features


def render_features(scene: TensorDictBase, cfg: SensorConfig | None = None, timings: dict[str, float] | None = None,
                    files: SceneFiles | None = None) -> TensorDict:
    """Render every sensor entry of one scene (batch size []); with ``files`` the camera and
    LiDAR are read from them (:func:`idol_rl.sensors.files.read_scene_features`), the BEV
    targets still drawn from the scene. ``timings`` (if given) accumulates the seconds spent
    per sensor ("camera", "lidar", "bev")."""
    cfg = (cfg or SensorConfig()).validate()
    check_single_scene(scene, "render_features")
    clock = {} if timings is None else timings
    if files is not None:
        camera, lidar = read_scene_features(files, cfg.camera, cfg.lidar, clock)
    else:
        t0 = time.perf_counter()
        camera = render_camera(scene, cfg.camera)
        t1 = time.perf_counter()
        lidar = render_lidar(scene, cfg.lidar)
        t2 = time.perf_counter()
        for name, dt in (("camera", t1 - t0), ("lidar", t2 - t1)):
            clock[name] = clock.get(name, 0.0) + dt
    t2 = time.perf_counter()
    bev = bev_targets(scene, cfg.bev)
    clock["bev"] = clock.get("bev", 0.0) + time.perf_counter() - t2
    return TensorDict({
        "obs": {"camera": camera, "lidar": lidar},
        "target": {"bev_semantic": bev["bev_semantic"], "bev_semantic_future": bev["bev_semantic_future"],
                   "bev_scene_future": bev["bev_scene_future"]},
    }, batch_size=[])


def render_observation(scene: TensorDictBase, cfg: SensorConfig | None = None) -> TensorDict:
    """What the planner sees of one scene (batch size []): ("obs", "camera"), ("obs", "lidar")
    and ("obs", "ego_status"), for environments that render on the fly (no BEV targets)."""
    cfg = (cfg or SensorConfig()).validate()
    check_single_scene(scene, "render_observation")
    return TensorDict({"obs": {"camera": render_camera(scene, cfg.camera), "lidar": render_lidar(scene, cfg.lidar),
                               "ego_status": ego_status(scene)}}, batch_size=[])


def features_path(dataset: str | os.PathLike) -> Path:
    return Path(dataset) / FEATURES


def camera_lidar_source(cfg: SensorConfig, dataset_manifest: dict[str, Any]) -> str:
    """``files`` or ``synthetic``: what ``cfg.source.camera_lidar`` means for a dataset
    (``auto``: files for world ``navsim``)."""
    chosen = cfg.source.camera_lidar
    if chosen == "auto":
        return "files" if dataset_manifest.get("world") == "navsim" else "synthetic"
    return chosen


def scene_files(dataset: Path, cfg: SensorConfig, dataset_manifest: dict[str, Any],
                n: int) -> tuple[str, list[SceneFiles | None], dict[int, str]]:
    """The source of a cache of ``dataset``, each scene's files (None: synthetic) and the
    scenes that fall back (index -> why). With files, scenes whose files are missing or empty
    are an error naming the first and the count, or (``source.missing=synthetic``) fall back."""
    source = camera_lidar_source(cfg, dataset_manifest)
    if source == "synthetic":
        return source, [None] * n, {}
    files = load_sensor_files(dataset, n, cfg.source.blobs_root)
    missing = {i: f.missing() for i, f in enumerate(files)}
    missing = {i: m for i, m in missing.items() if m}
    if missing and cfg.source.missing == "error":
        i, [(sensor, path), *_] = next(iter(missing.items()))
        count = sum(len(m) for m in missing.values())
        root = files[i].root
        moved = (f"; the blobs folder '{root}' does not exist (if the data moved: source.blobs_root=<its new place>)"
                 if root is not None and not root.is_dir() else "")
        raise SensorFileError(f"{count} sensor file(s) of {len(missing)} of the {n} scenes of '{dataset}' are missing or empty, "
                              f"first: scene {files[i].token} {sensor} '{path}' (source.missing=synthetic renders those scenes' "
                              f"camera and LiDAR from the scene tensors; source.camera_lidar=synthetic renders every scene's){moved}")
    why = {i: "missing or empty: " + ", ".join(f"{sensor} '{path}'" for sensor, path in m) for i, m in missing.items()}
    return source, [None if i in missing else f for i, f in enumerate(files)], why


def _features_of(scene: TensorDictBase, cfg: SensorConfig, files: SceneFiles | None, timings: dict[str, float]) -> tuple[TensorDict, str | None]:
    """One scene's features and, when its files could not be read and ``source.missing`` is
    ``synthetic``, why it fell back (else None)."""
    if files is not None:
        try:
            return render_features(scene, cfg, timings, files), None
        except SensorFileError as err:
            if cfg.source.missing == "error":
                raise
            return render_features(scene, cfg, timings), str(err)
    return render_features(scene, cfg, timings), None


#: a shard's render seconds per sensor, beside its tensors
TIMINGS = "timings.json"
#: a shard's scenes whose sensor files fell back to synthetic features (index -> why), beside its tensors
FALLBACKS = "fallbacks.json"
#: the shard store of a feature cache being built, inside the dataset folder
SHARD_STORE = ".features.shards"


@dataclass(frozen=True)
class RenderShard:
    """Render the features of one shard of scenes (a worker's task) into ``FOLDER/tensors`` (a
    memory-mapped TensorDict [b]), their render seconds into ``FOLDER/timings.json`` and the
    scenes whose files fell back into ``FOLDER/fallbacks.json``; the worker reads the scenes from
    the memory-mapped dataset ``dataset`` itself, and each scene's sensor files from ``files``
    (None: synthetic)."""

    dataset: str
    cfg: SensorConfig
    files: tuple[SceneFiles | None, ...]
    threads: int = 0  # torch threads of the worker; 0 keeps its default

    def __call__(self, shard: Shard, folder: Path) -> None:
        import torch

        if self.threads > 0:
            torch.set_num_threads(self.threads)
        scenes = load_scenes(self.dataset, check=False)
        timings: dict[str, float] = {}
        rows, fallback = [], {}
        for i in range(shard.start, shard.stop):
            row, why = _features_of(scenes[i], self.cfg, self.files[i], timings)
            rows.append(row)
            if why is not None:
                fallback[str(i)] = why
        torch.stack(rows).memmap(folder / TENSORS)
        (folder / TIMINGS).write_text(json.dumps(timings))
        (folder / FALLBACKS).write_text(json.dumps(fallback))


def build_feature_cache(dataset: str | os.PathLike, cfg: SensorConfig | None = None, *, overwrite: bool = False,
                        progress: bool = False, workers: int = 1, backend: Backend | None = None,
                        shard_size: int = 8) -> tuple[Path, dict[str, Any]]:
    """Render the features of every scene of the dataset folder ``dataset`` into
    ``dataset/features``, atomically (a temporary sibling folder, then a rename).

    The scenes are rendered in shards of ``shard_size`` on ``backend`` (default: local with
    ``workers`` processes) into ``dataset/.features.shards``, which an interrupted run
    continues and a finished cache removes, then copied in scene order into the cache; the
    result does not depend on the backend, the workers or the shard size. Returns the folder
    and its manifest, which holds the sensor configuration, the source dataset's world,
    split, seed and scene count, where camera and LiDAR came from (``camera_lidar_source``:
    files or synthetic, ``cfg.source``) and the scenes that fell back to synthetic ones
    (``synthetic_fallback``), and renders per second per sensor (summed over processes:
    per-process rates).

    Raises:
        SensorFileError: with files, naming the first missing or unreadable file, its scene's
            token and the count (unless ``source.missing=synthetic``); nothing is written.
    """
    backend = backend or Backend(workers=workers)
    cfg = (cfg or SensorConfig()).validate()
    dataset = Path(dataset)
    dataset_manifest = load_manifest(dataset)
    n = int(load_scenes(dataset).shape[0])
    out = features_path(dataset)
    source, files, fallback = scene_files(dataset, cfg, dataset_manifest, n)
    timings: dict[str, float] = {}
    inputs = {"dataset": dataset_manifest.get(FILES), "sensors": sensor_config_dict(cfg)}  # the scenes' checksums and the sensors
    store = dataset / SHARD_STORE
    in_process = backend.name == "local" and backend.workers == 1
    # in a worker process one thread: the workers share the cores
    work = RenderShard(str(dataset), cfg, tuple(files), threads=0 if in_process else 1)
    with staged_folder(out, overwrite=overwrite, what="feature cache", payload=(TENSORS,)) as tmp:  # holds the lock of out
        start = time.perf_counter()
        bar = tqdm(total=n, disable=not progress, desc="features")
        with bar:
            folders = run_shards(work, make_shards(n, shard_size), store, inputs, backend,
                                 on_done=lambda shard, finished, total: bar.update(shard.size))
        storage = concat_shards(folders, TENSORS, n, tmp / TENSORS)
        for folder in folders:
            for k, v in json.loads((folder / TIMINGS).read_text()).items():
                timings[k] = timings.get(k, 0.0) + v
            fallback.update({int(i): why for i, why in json.loads((folder / FALLBACKS).read_text()).items()})
        elapsed = time.perf_counter() - start
        keys = [".".join(k) for k in storage.keys(include_nested=True, leaves_only=True)]
        del storage
        manifest = write_manifest(tmp, {
            "format_version": FORMAT_VERSION,
            "num_scenes": n,
            "source": {k: dataset_manifest.get(k) for k in ("world", "world_version", "split", "seed", "num_scenes")},
            "sensors": sensor_config_dict(cfg),
            "camera_lidar_source": source,
            "synthetic_fallback": {"count": len(fallback), "scenes": sorted(fallback),
                                   "reasons": {str(i): fallback[i] for i in sorted(fallback)[:FALLBACK_REASONS]}},
            "keys": keys,
            "workers": backend.workers,
            "seconds": {**{k: round(v, 4) for k, v in timings.items()}, "total": round(elapsed, 4)},
            "renders_per_second": {k: round(n / max(v, 1e-9), 3) for k, v in timings.items()},
        }, [TENSORS])
        shutil.rmtree(store, ignore_errors=True)
    return out, manifest


def load_features(dataset: str | os.PathLike, cfg: SensorConfig | None = None, *, verify: bool = False) -> TensorDictBase:
    """The feature cache of a dataset folder as a memory-mapped TensorDict [N].

    Checks that the cache is complete, matches the dataset's scene count and (when ``cfg``
    is given) was rendered with that sensor configuration, and that its files have the sizes
    (with ``verify`` also the SHA-256) its manifest recorded. The files are mapped
    copy-on-write: an in-place edit never reaches the cache. Join it to the scenes with
    ``scenes.update(features)``.

    Raises:
        DatasetError: naming the file that is missing or does not match.
    """
    folder = features_path(dataset)
    file = folder / MANIFEST
    if not file.is_file():
        raise DatasetError(f"no feature cache for '{dataset}': '{file}' is missing (run `idol-rl features dataset={dataset}`)")
    manifest = read_manifest(file, FORMAT_VERSION, rebuild=f"rebuild it (`idol-rl features dataset={dataset} overwrite=true`)")
    expected = load_manifest(dataset)["num_scenes"]
    if manifest["num_scenes"] != expected:
        raise DatasetError(f"'{file}' holds {manifest['num_scenes']} scenes, the dataset '{dataset}' has {expected}")
    if cfg is not None:
        recorded, wanted = _recorded_sensors(manifest["sensors"]), sensor_config_dict(cfg)
        recorded.pop("source", None), wanted.pop("source")  # compared as the source it resolved to, below
        chosen, made = cfg.source.camera_lidar, manifest.get("camera_lidar_source", "synthetic")
        if chosen != "auto" and chosen != made:
            raise DatasetError(f"'{file}' holds {made} camera and LiDAR features, source.camera_lidar={chosen} was requested; "
                               "rebuild it with overwrite=true")
        if recorded != wanted:
            diff = sorted(f"{block}.{k}" for block in wanted for k in wanted[block]
                          if recorded.get(block, {}).get(k, object()) != wanted[block][k])
            raise DatasetError(f"'{file}' was rendered with other sensor settings than requested ({', '.join(diff) or 'blocks differ'});"
                               " rebuild it with overwrite=true")
    check_files(folder, manifest, file, checksums=verify)
    td = TensorDict.load_memmap(folder / TENSORS, mode="r")
    if tuple(td.batch_size) != (expected,):
        raise DatasetError(f"'{folder / TENSORS}' holds batch size {list(td.batch_size)}, expected [{expected}]")
    validate(td, SENSOR_KEYS, required=SENSOR_KEYS, check_finite=False)
    return td


# ----------------------------------------------------------------------------------------
# configuration and the `idol-rl features` command
# ----------------------------------------------------------------------------------------
def sensor_config_dict(cfg: SensorConfig) -> dict[str, Any]:
    """The configuration as plain JSON values (tuples as lists)."""
    return json.loads(json.dumps(asdict(cfg)))


def _recorded_sensors(recorded: dict[str, Any]) -> dict[str, Any]:
    """A manifest's sensor settings with the fields added since it was written at their
    defaults (a cache rendered before a field existed was rendered as that default:
    ``lidar.center_x_m`` 0, NAVSIM's centred square)."""
    defaults = sensor_config_dict(SensorConfig())
    return {block: {**defaults.get(block, {}), **values} if isinstance(values, dict) else values
            for block, values in recorded.items()}


def _block(cls, given: dict, name: str):
    names = {f.name for f in fields(cls)}
    if set(given) != names:
        raise SensorConfigError(f"{name}: keys {sorted(set(given) ^ names)} do not match {cls.__name__} fields")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()})


def configured_sensors(overrides: list[str] | tuple[str, ...] = ()) -> SensorConfig:
    """The sensor settings of ``configs/features.yaml`` (the ``lidar``, ``camera``, ``bev`` and
    ``source`` blocks) with dotted ``key=value`` overrides, e.g. a model's sizes
    (:func:`idol_rl.trainers.common.sensor_overrides`); an unknown key is an error. What
    ``idol-rl features`` renders with the same overrides."""
    from idol_rl.paths import config_dir

    file = OmegaConf.load(config_dir() / "features.yaml")
    blocks = OmegaConf.create({k: file[k] for k in BLOCKS})
    OmegaConf.set_struct(blocks, True)
    blocks.merge_with_dotlist(list(overrides))
    return sensor_config(blocks)


def sensor_config(cfg: DictConfig | dict) -> SensorConfig:
    """A SensorConfig from a mapping with ``lidar``, ``camera``, ``bev`` and ``source`` blocks
    (every field must be given: configs/features.yaml)."""
    given = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    return SensorConfig(
        lidar=_block(LidarConfig, given["lidar"], "lidar"),
        camera=_block(CameraConfig, given["camera"], "camera"),
        bev=_block(BEVConfig, given["bev"], "bev"),
        source=_block(SourceConfig, given["source"], "source"),
    ).validate()
