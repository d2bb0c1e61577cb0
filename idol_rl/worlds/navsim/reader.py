"""NAVSIM scenes (OpenScene log pickles + nuPlan GeoPackage maps) into the scene contract.

``read_scene`` turns one 14-frame window into the arrays of :mod:`idol_rl.data.keys` in the
current rear-axle frame; ``import_dataset`` reads a split into a dataset folder as
``idol-rl generate`` writes them (memory-mapped TensorDict + manifest, atomically). What is
derived and how NAVSIM's metric caching derives it: :mod:`tracks` (10 Hz ego and objects),
:mod:`map_reader` (map, lights, route on-route flags), :mod:`route` (the route centreline).

Entries with no NAVSIM source: ``meta.seed`` (a 63-bit hash of the scene's token),
``meta.family`` (-1: not a highway family), ``meta.scene_id`` (the scene's index in the
dataset, in log-name then frame order).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from idol_rl.data import dataset as D
from idol_rl.data import keys as K
from idol_rl.data.distributed import Backend, Shard, make_shards, run_shards
from idol_rl.data.keys import SCENE_KEYS, DrivingCommand, Split
from idol_rl.data.validate import validate
from idol_rl.sensors.files import SENSOR_FILES, sensor_files_record
from idol_rl.worlds.navsim import layout as L
from idol_rl.worlds.navsim.logs import LogError, SceneFilter, SceneRef, cut_scenes, load_log, log_files
from idol_rl.worlds.navsim.map_file import MapFileError
from idol_rl.worlds.navsim.map_reader import MapDataError, NavsimMap, Sizes, find_map
from idol_rl.worlds.navsim.sensors import SensorFileError, check_sensor_files, sensor_files
from idol_rl.worlds.navsim.tracks import CURRENT_FRAME, ego_log, object_tracks

WORLD_VERSION = "navsim-1"
#: the errors of bad input that ``on_error=skip`` skips (and reports)
#: scenes held in memory while reading; each full batch goes to a memory-mapped chunk, so the
#: memory of a read does not grow with the number of scenes
CHUNK_SCENES = 512
CHUNKS = ".chunks"
INPUT_ERRORS = (LogError, MapFileError, MapDataError, SensorFileError)


def scene_seed(token: str) -> int:
    """A non-negative int64 from a scene token (meta.seed of a NAVSIM scene)."""
    return int.from_bytes(hashlib.sha256(token.encode()).digest()[:8], "big") >> 1


def command_of(one_hot, where: str) -> DrivingCommand:
    v = np.asarray(one_hot, np.float64)
    if v.shape != (4,) or v.sum() != 1 or not set(np.unique(v)) <= {0.0, 1.0}:
        raise LogError(f"{where}: 'driving_command' {v.tolist()} is not a one-hot of 4 (left, straight, right, unknown)")
    return DrivingCommand(int(np.argmax(v)))


def read_scene(ref: SceneRef, world_map: NavsimMap, sizes: Sizes) -> dict[str, np.ndarray]:
    """The scene arrays (dotted keys, contract dtypes) of one 14-frame window."""
    frames = ref.frames
    where = f"log '{ref.log_file}', scene {ref.token}"
    current = frames[CURRENT_FRAME]
    origin = np.array([*np.asarray(current["ego2global_translation"], np.float64)[:2],
                       L.quaternion_yaw(current["ego2global_rotation"])])
    ego = ego_log(frames, origin)
    objects = object_tracks(frames, ego["frame_pose"], sizes.max_objects)
    lights: dict[str, list[bool]] = {}
    for i, frame in enumerate(frames[CURRENT_FRAME:]):  # t = 0 .. 5.0 s
        for entry in frame["traffic_lights"]:
            try:
                conn, red = entry
            except (TypeError, ValueError):
                raise LogError(f"{where}: frame {frame['token']}: 'traffic_lights' entry {entry!r} is not "
                               "(lane connector id, is_red)") from None
            lights.setdefault(str(conn), [False] * K.NUM_LIGHT_STEPS)[i] = bool(red)
    route_ids = {str(r) for r in current["roadblock_ids"]}
    mp = world_map.crop(origin, route_ids, list(lights.items()), sizes, where)
    command = command_of(current["driving_command"], where)
    c = K.CURRENT_INDEX
    status = np.zeros(K.EGO_STATUS_DIM)
    status[int(command)] = 1.0
    status[4:6] = ego["velocity"][c]
    status[6:8] = ego["acceleration"][c]
    pose = ego["pose"]
    plan_idx = c + K.PLAN_STRIDE * np.arange(1, K.PLAN_STEPS + 1)
    hist_idx = c - K.PLAN_STRIDE * np.arange(K.HISTORY_STEPS - 1, -1, -1)
    f32 = np.float32
    arrays = {
        "meta.seed": np.int64(scene_seed(ref.token)),
        "meta.family": np.int64(-1),
        "world.ego.pose": pose.astype(f32),
        "world.ego.velocity": ego["velocity"].astype(f32),
        "world.ego.acceleration": ego["acceleration"].astype(f32),
        "world.ego.yaw_rate": ego["yaw_rate"].astype(f32),
        "world.ego.steering_angle": ego["steering_angle"].astype(f32),
        **{f"world.objects.{k}": (v.astype(f32) if v.dtype == np.float64 else v) for k, v in objects.items() if k != "num_tracks"},
        **{k: (v.astype(f32) if v.dtype == np.float64 else v) for k, v in mp.items()},
        "world.route.command": np.int64(command),
        "expert.trajectory": pose[plan_idx].astype(f32),
        "obs.ego_status": status.astype(f32),
        "obs.history": pose[hist_idx].astype(f32),
    }
    return arrays


def to_tensordict(arrays: dict[str, np.ndarray]) -> TensorDict:
    td = TensorDict({}, batch_size=[])
    for name, value in arrays.items():
        td.set(tuple(name.split(".")), torch.as_tensor(np.asarray(value)))
    return td


@dataclass
class ReadReport:
    """What a read skipped: ``skipped`` [(file, token or None, reason)], and the scenes read;
    for each skip, ``skipped_at`` the scenes read before it and ``skipped_kind`` its error's
    index in :data:`INPUT_ERRORS` (what a sharded read needs to put it in place)."""

    scenes: int = 0
    logs: int = 0
    skipped: list[tuple[str, str | None, str]] = field(default_factory=list)
    skipped_at: list[int] = field(default_factory=list)
    skipped_kind: list[int] = field(default_factory=list)

    def skip(self, file: str, token: str | None, err: Exception) -> None:
        self.skipped.append((file, token, str(err)))
        self.skipped_at.append(self.scenes)
        self.skipped_kind.append(next(i for i, kind in enumerate(INPUT_ERRORS) if isinstance(err, kind)))


def iter_scenes(data_root: str | Path, maps_root: str | Path, log_folder: str, scene_filter: SceneFilter, sizes: Sizes,
                *, split: Split = Split.TEST, on_error: str = "raise", sensors: str = "ignore",
                report: ReadReport | None = None, logs: Sequence[Path] | None = None) -> Iterator[tuple[SceneRef, TensorDict]]:
    """Validated scenes (TensorDict []) of ``<data_root>/navsim_logs/<log_folder>`` in log-name
    and frame order (``meta.scene_id`` their index, ``meta.split`` ``split``). ``on_error="skip"`` skips a log or scene with bad input (recorded in
    ``report``); ``"raise"`` raises the error, which names the file and token.
    ``sensors="require"``: a scene whose history frames name a missing or empty sensor file
    under ``<data_root>/sensor_blobs/<log_folder>`` is such bad input (:mod:`sensors`).
    ``logs``: read these log files (a shard's) instead of the folder's (:func:`log_files`)."""
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if sensors not in ("ignore", "require"):
        raise ValueError(f"sensors must be 'ignore' or 'require', got {sensors!r}")
    report = report if report is not None else ReadReport()
    maps: dict[str, NavsimMap] = {}
    count = 0
    for path in log_files(L.logs_dir(data_root, log_folder), scene_filter) if logs is None else logs:
        try:
            frames = load_log(path)
        except LogError as err:
            if on_error == "raise":
                raise
            report.skip(str(path), None, err)
            continue
        report.logs += 1
        for ref in cut_scenes(path, frames, scene_filter):
            try:
                location = str(ref.frames[CURRENT_FRAME]["map_location"])
                if location not in maps:
                    maps[location] = NavsimMap(find_map(maps_root, location))
                if sensors == "require":
                    check_sensor_files(ref.frames, L.sensors_dir(data_root, log_folder), f"log '{path}', scene {ref.token}")
                arrays = read_scene(ref, maps[location], sizes)
                arrays["meta.scene_id"], arrays["meta.split"] = np.int64(count), np.int64(int(split))
                td = validate(to_tensordict(arrays))
            except INPUT_ERRORS as err:
                if on_error == "raise":
                    raise
                report.skip(str(path), ref.token, err)
                continue
            count += 1
            report.scenes = count
            yield ref, td
            if scene_filter.max_scenes is not None and count >= scene_filter.max_scenes:
                return


def import_dataset(out: str | Path, data_root: str | Path, maps_root: str | Path, *, split: Split, log_folder: str,
                   scene_filter: SceneFilter, sizes: Sizes | None = None, on_error: str = "raise", sensors: str = "ignore",
                   overwrite: bool = False, progress: bool = False, backend: Backend | None = None,
                   shard_size: int = 8) -> tuple[Path, dict]:
    """Read NAVSIM scenes into the dataset folder ``out`` (as ``idol-rl generate`` writes one:
    validated scenes, memory-mapped, a manifest with the file table, renamed into place once
    complete). The manifest lists the tokens read and every skipped log / scene with why.
    Scenes stream to disk in chunks of :data:`CHUNK_SCENES` (memory stays flat), then into
    the dataset's memory-mapped storage. ``sensor_files.json`` (in the file table) names each
    scene's current-frame LiDAR and front-camera files under the split's sensor_blobs folder,
    for the feature cache (:mod:`idol_rl.sensors.files`); the scene tensors hold no strings.

    ``backend`` None reads the logs one after the other in this process; a :class:`Backend`
    reads them in shards of ``shard_size`` logs there (:class:`ReadShard`, the shard store
    ``.OUT.shards`` beside ``out``, which a rerun continues and a finished dataset removes), with
    the same dataset as the result: the same scenes, tokens and skipped entries, in the same
    order, and the same first error with ``on_error="raise"``."""
    if data_root in (None, "") or maps_root in (None, ""):
        raise ValueError("world.data_root and world.maps_root must be set (or the environment variables "
                         "OPENSCENE_DATA_ROOT and NUPLAN_MAPS_ROOT)")
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    sizes = sizes or Sizes()
    start = time.perf_counter()
    out = Path(out)
    with D.folder_lock(out) if backend is not None else contextlib.nullcontext(), D.staged_dataset(out, overwrite=overwrite) as tmp:
        if backend is None:
            report = ReadReport()
            it = iter_scenes(data_root, maps_root, log_folder, scene_filter, sizes, on_error=on_error, sensors=sensors, split=split,
                             report=report)
            tokens, logs, files = _spool(tqdm(it, disable=not progress, desc=f"read {log_folder}", unit="scene"), tmp)
        else:
            work = ReadShard(tuple(str(p) for p in log_files(L.logs_dir(data_root, log_folder), scene_filter)), str(data_root),
                             str(maps_root), log_folder, scene_filter, sizes, int(split), sensors)
            store = out.with_name(f".{out.name}.shards")
            tokens, logs, files, report = _read_shards(work, store, tmp, backend, shard_size=shard_size, on_error=on_error,
                                                       progress=progress)
        if not tokens:
            raise LogError(f"no scene read from '{L.logs_dir(data_root, log_folder)}' ({report.logs} logs read, "
                           f"{len(report.skipped)} skipped{': ' + report.skipped[0][2] if report.skipped else ''})")
        D.atomic_write_text(tmp / SENSOR_FILES, json.dumps(sensor_files_record(L.sensors_dir(data_root, log_folder), files)) + "\n")
        manifest = D.write_dataset_manifest(tmp, {
            "world": "navsim", "world_version": WORLD_VERSION, "split": split.name.lower(), "num_scenes": len(tokens),
            "data_root": str(data_root), "maps_root": str(maps_root), "log_folder": log_folder, "tokens": tokens,
            "log_names": logs, "sensors": sensors, "skipped": [{"file": f, "token": t, "reason": r} for f, t, r in report.skipped],
            "scene_filter": {k: v for k, v in asdict(scene_filter).items() if k not in ("tokens", "log_names")},
            "config": asdict(sizes), "keys": [s.name for s in SCENE_KEYS], "generation_seconds": time.perf_counter() - start,
        }, extra=(SENSOR_FILES,))
        if backend is not None:
            shutil.rmtree(store, ignore_errors=True)
    return out, manifest


def _spool(scenes: Iterable[tuple[SceneRef, TensorDict]], folder: Path) -> tuple[list[str], list[str], list]:
    """``scenes`` into the memory-mapped TensorDict ``folder/scenes`` (none when there are none),
    through chunks of :data:`CHUNK_SCENES` on disk; returns their tokens, log names and sensor files."""
    chunks, pending, tokens, logs, files = [], [], [], [], []

    def spill() -> None:  # the pending scenes to a memory-mapped chunk on disk
        chunks.append(validate(torch.stack(pending)).memmap(folder / CHUNKS / f"{len(chunks):06d}"))
        pending.clear()

    for ref, td in scenes:
        pending.append(td)
        tokens.append(ref.token)
        logs.append(ref.log_file.stem)
        files.append((ref.token, [rel for _, _, rel in sensor_files(ref.frames)]))
        if len(pending) == CHUNK_SCENES:
            spill()
    if pending:
        spill()
    if chunks:
        D.concat_memmap(chunks, len(tokens), folder / D.SCENES)  # the storage is dropped at once: its files are complete
        chunks.clear()
        shutil.rmtree(folder / CHUNKS)
    return tokens, logs, files


#: a shard's record of its read, beside its scenes
READ = "read.json"


@dataclass(frozen=True)
class ReadShard:
    """Read the logs ``logs[shard.start:shard.stop]`` (a worker's task; a shard's range counts
    logs) into ``FOLDER/scenes`` and ``FOLDER/read.json``: their tokens, log names, sensor files,
    the logs read and every log or scene with bad input, with the scenes read before it and its
    error's kind. Bad input is always recorded, never raised: the process that joins the shards
    knows which of it a read of every log in order would have met (``on_error``, ``max_scenes``)."""

    logs: tuple[str, ...]
    data_root: str
    maps_root: str
    log_folder: str
    scene_filter: SceneFilter
    sizes: Sizes
    split: int
    sensors: str

    def __call__(self, shard: Shard, folder: Path) -> None:
        report = ReadReport()
        it = iter_scenes(self.data_root, self.maps_root, self.log_folder, self.scene_filter, self.sizes, split=Split(self.split),
                         on_error="skip", sensors=self.sensors, report=report,
                         logs=[Path(p) for p in self.logs[shard.start:shard.stop]])
        tokens, logs, files = _spool(it, folder)
        skipped = [[*row, at, kind] for row, at, kind in zip(report.skipped, report.skipped_at, report.skipped_kind, strict=True)]
        (folder / READ).write_text(json.dumps({"tokens": tokens, "log_names": logs, "sensor_files": files, "logs_read": report.logs,
                                               "skipped": skipped}))


def _read_shards(work: ReadShard, store: Path, tmp: Path, backend: Backend, *, shard_size: int, on_error: str,
                 progress: bool) -> tuple[list[str], list[str], list, ReadReport]:
    """The logs of ``work`` read in shards on ``backend``, joined in log order into ``tmp/scenes``
    as a read of every log in order writes it: cut at ``max_scenes``, the skipped entries of
    what that read reaches, its first bad input raised with ``on_error="raise"``, ``meta.scene_id``
    the index in the dataset. Returns the tokens, log names, sensor files and the report."""
    stats = [Path(p).stat() for p in work.logs]
    inputs = {"world": "navsim", "world_version": WORLD_VERSION, "data_root": work.data_root, "maps_root": work.maps_root,
              "log_folder": work.log_folder, "logs": [[Path(p).name, st.st_size, st.st_mtime_ns] for p, st in zip(work.logs, stats, strict=True)],
              "scene_filter": asdict(work.scene_filter), "sizes": asdict(work.sizes), "split": work.split, "sensors": work.sensors,
              "shard_size": shard_size}
    bar = tqdm(total=len(work.logs), disable=not progress, desc=f"read {work.log_folder}", unit="log")
    with bar:
        folders = run_shards(work, make_shards(len(work.logs), shard_size), store, inputs, backend,
                             on_done=lambda shard, finished, total: bar.update(shard.size))
    limit = work.scene_filter.max_scenes
    report, tokens, logs, files, parts = ReadReport(), [], [], [], []
    for folder in folders:
        record, offset = json.loads((folder / READ).read_text()), len(tokens)
        for file, token, reason, at, kind in record["skipped"]:
            if limit is None or offset + at < limit:  # a read in order stops once it has read max_scenes
                if on_error == "raise":
                    raise INPUT_ERRORS[kind](reason)
                report.skipped.append((file, token, reason))
        take = len(record["tokens"]) if limit is None else min(len(record["tokens"]), limit - offset)
        if take > 0:
            parts.append(TensorDict.load_memmap(folder / D.SCENES, mode="r")[:take])
        tokens += record["tokens"][:take]
        logs += record["log_names"][:take]
        files += [(t, rel) for t, rel in record["sensor_files"][:take]]
        report.logs += record["logs_read"]
        if limit is not None and len(tokens) >= limit:
            break
    if tokens:
        storage = D.concat_memmap(parts, len(tokens), tmp / D.SCENES)
        storage["meta", "scene_id"].copy_(torch.arange(len(tokens)))  # each shard counted its own scenes from 0
        del storage
    report.scenes = len(tokens)
    return tokens, logs, files, report
