"""``idol-rl cache``: the metric cache, every anchor of the vocabulary scored on every scene.

Layout next to the dataset (``DATASET/metric_cache_<anchors>_<version>/`` by default,
``..._<version>_reactive/`` for labels scored against reactive traffic)::

    meta.json      version, traffic, metric names, K, anchor-file digest, dataset scene count
    labels.npy     [N, K, M] float32, memory-mapped: the sub-metrics, the aggregate, progress
    done.npy       [N] uint8: 1 for every scene (kept for readers of the first layout)

The cache is built in a ``.partial`` sibling folder and renamed into place when every scene
is done, so a reader never sees half of one. The scenes are cut into shards of
``batch_size`` scenes (one scoring call each), scored on the chosen backend (this process, a
local process pool or Ray: :mod:`idol_rl.data.distributed`) into ``.partial/shards/``, each
shard written atomically with its size and SHA-256; the finished shards are then copied in
scene order into ``labels.npy``. An interrupted run leaves the partial folder behind; the
next run with the same dataset, anchors and version scores only the shards not finished yet
(a finished shard is never scored again), anything else is refused. The labels do not
depend on the backend or the number of workers: each shard is the same scoring call. The
finished cache's ``meta.json`` records the size and SHA-256 of both arrays: a load checks the
sizes (``verify=True`` the checksums too) and maps the labels copy-on-write. A lock on the
cache folder makes two builds of one cache run one after the other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from idol_rl.data.anchors import anchor_tensor
from idol_rl.data.dataset import (
    FILES,
    DatasetError,
    atomic_write_text,
    check_files,
    check_replaceable,
    folder_lock,
    load_manifest,
    load_scenes,
    read_manifest,
    write_manifest,
)
from idol_rl.data.distributed import Backend, Shard, make_shards, run_shards
from idol_rl.data.keys import PLAN_STEPS
from idol_rl.sim.scorer import SCORER_RULES, TRAFFIC, PDMScorer

CACHE_FORMAT_VERSION = 2  # 2: meta.json records the arrays' sizes and SHA-256
META, LABELS, DONE, SHARDS = "meta.json", "labels.npy", "done.npy", "shards"


class MetricCacheError(RuntimeError, ValueError):
    """A metric cache is missing, incomplete, corrupted or belongs to other inputs; the message
    says which. A ValueError too: bad input, which ``idol-rl`` reports in one line."""


def _digest(anchors: torch.Tensor) -> str:
    return hashlib.sha256(anchors.contiguous().numpy().tobytes()).hexdigest()


def default_cache_dir(dataset: str | os.PathLike, anchors: str | os.PathLike, version: str, traffic: str = "log") -> Path:
    """``DATASET/metric_cache_<anchors stem>_<version>`` (log traffic) or ``..._reactive``."""
    if traffic not in TRAFFIC:
        raise ValueError(f"traffic must be one of {TRAFFIC}, got {traffic!r}")
    suffix = "" if traffic == "log" else f"_{traffic}"
    return Path(dataset) / f"metric_cache_{Path(anchors).stem}_{version}{suffix}"


def build_metric_cache(
    dataset: str | os.PathLike,
    anchors: str | os.PathLike,
    *,
    version: str = "v2",
    human_filter: bool | None = None,
    traffic: str = "log",
    batch_size: int = 8,
    out: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = False,
    scorer: PDMScorer | None = None,
    backend: Backend | None = None,
    threads: int = 0,
) -> Path:
    """Score the anchors on every scene of ``dataset``; returns the cache folder.

    Args:
        dataset: dataset folder (``idol-rl generate``).
        anchors: anchor file ([K, 8, 3]).
        version, human_filter, traffic: scorer options (``PDMScorer``; human_filter None: its
            default, NAVSIM's: on for v2; traffic "log" or "reactive", v2 only).
        batch_size: scenes per scoring call, and per shard.
        out: cache folder (default :func:`default_cache_dir`).
        overwrite: replace a finished cache with the same name.
        scorer: a ready scorer (tests); overrides version, human_filter and traffic. It is
            pickled to the workers unless the shards run in this process (local, 1 worker).
        backend: where the shards are scored (default: in this process).
        threads: torch threads of each worker that is not this process; 0 keeps torch's default.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    scorer = scorer or PDMScorer(version, human_filter=human_filter, traffic=traffic)
    vocabulary = anchor_tensor(anchors)  # [K, 8, 3]
    manifest = load_manifest(dataset)
    scenes = load_scenes(dataset)
    n, k = int(scenes.shape[0]), int(vocabulary.shape[0])
    names = list(scorer.metric_keys) + [scorer.aggregate_key, "progress"]
    meta: dict[str, Any] = {
        "format_version": CACHE_FORMAT_VERSION,
        "version": scorer.version,
        "rules": SCORER_RULES,
        "human_filter": scorer.human_filter,
        "traffic": scorer.traffic,
        "traffic_config": None if scorer.traffic_config is None else dataclasses.asdict(scorer.traffic_config),
        "tracker": dataclasses.asdict(scorer.tracker),
        "idm": dataclasses.asdict(scorer.idm),
        "metrics": names,
        "num_scenes": n,
        "num_anchors": k,
        "anchors_sha256": _digest(vocabulary),
        "anchors_file": str(Path(anchors)),
        "dataset": str(Path(dataset)),
        "dataset_world": manifest.get("world"),
        "dataset_split": manifest.get("split"),
    }
    meta = json.loads(json.dumps(meta))  # as meta.json reads back (tuples become lists), so an interrupted build compares equal
    final = Path(out) if out is not None else default_cache_dir(dataset, anchors, scorer.version, scorer.traffic)
    work = ScoreShard(str(Path(dataset)), vocabulary, scorer, names, batch_size, threads)
    with folder_lock(final):
        _build(final, meta, work, n, backend=backend or Backend(), overwrite=overwrite, progress=progress)
    return final


@dataclasses.dataclass
class ScoreShard:
    """The labels of one shard of scenes (a worker's task): the scenes are read from the
    memory-mapped dataset ``dataset`` by the worker itself, scored in calls of ``batch_size``
    scenes against the ``anchors`` [K, 8, 3], written to ``FOLDER/labels.npy`` [b, K, M]."""

    dataset: str
    anchors: torch.Tensor
    scorer: PDMScorer
    names: list[str]
    batch_size: int
    threads: int = 0

    def __call__(self, shard: Shard, folder: Path) -> None:
        if self.threads > 0:
            torch.set_num_threads(self.threads)
        scenes = load_scenes(self.dataset)  # memory-mapped, read-only: only the shard's scenes are read
        k = int(self.anchors.shape[0])
        blocks = []
        for a in range(shard.start, shard.stop, self.batch_size):
            idx = torch.arange(a, min(a + self.batch_size, shard.stop))
            trajs = self.anchors[None].expand(len(idx), k, PLAN_STEPS, 3)
            result = self.scorer(scenes[idx], trajs)
            block = torch.stack([result[m].float() for m in self.names], -1).numpy()  # [b, K, M]
            if not np.isfinite(block).all():
                raise MetricCacheError(f"non-finite labels for scenes {idx.tolist()}: refusing to cache them")
            blocks.append(block)
        np.save(folder / LABELS, np.concatenate(blocks))


def _build(final: Path, meta: dict[str, Any], work: ScoreShard, n: int, *, backend: Backend, overwrite: bool,
           progress: bool) -> None:
    """Build (or continue) the partial cache of ``final`` and publish it; the caller holds the lock."""
    if final.exists():
        if not overwrite:
            raise FileExistsError(f"metric cache '{final}' exists; pass overwrite=true to rebuild it")
        check_replaceable(final, META, (LABELS, DONE), "metric cache")
    partial = final.with_name(f".{final.name}.partial")
    created = not partial.exists()
    if partial.exists():
        try:
            old = json.loads((partial / META).read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        table = old.pop(FILES, None) if isinstance(old, dict) else None
        if old != meta:
            raise MetricCacheError(
                f"'{partial}' is an interrupted cache of other inputs (dataset, anchors or scorer differ); "
                "delete it to start over"
            )
        if table is not None and _assembled(partial, {**meta, FILES: table}):  # killed between assembling and publishing
            _publish(partial, final)
            return
    else:
        partial.mkdir(parents=True)
        atomic_write_text(partial / META, json.dumps(meta, indent=2, sort_keys=True) + "\n")

    start, k, scored = time.perf_counter(), int(meta["num_anchors"]), 0

    def report(shard: Shard, finished: int, total: int) -> None:  # in completion order, across workers
        nonlocal scored
        scored += shard.size
        if progress:
            rate = scored * k / max(time.perf_counter() - start, 1e-9)
            print(f"metric cache: {finished}/{total} scenes, {shard} ({rate:.0f} proposals/s)", flush=True)

    shards = make_shards(n, work.batch_size)
    try:
        folders = run_shards(work, shards, partial / SHARDS, meta, backend, on_done=report)
    except BaseException:
        if created and not (partial / SHARDS).exists():  # no shard finished: nothing to continue from
            shutil.rmtree(partial, ignore_errors=True)
        raise
    labels = np.lib.format.open_memmap(partial / LABELS, mode="w+", dtype=np.float32, shape=(n, k, len(work.names)))
    for shard, folder in zip(shards, folders, strict=True):
        labels[shard.start : shard.stop] = np.load(folder / LABELS, mmap_mode="r")
    labels.flush()
    done = np.lib.format.open_memmap(partial / DONE, mode="w+", dtype=np.uint8, shape=(n,))
    done[:] = 1
    done.flush()
    del labels, done
    write_manifest(partial, meta, [LABELS, DONE], name=META)  # the finished arrays' sizes and checksums
    _publish(partial, final)


def _assembled(partial: Path, meta: dict[str, Any]) -> bool:
    try:
        check_files(partial, meta, partial / META, checksums=True)
    except DatasetError:
        return False
    return True


def _publish(partial: Path, final: Path) -> None:
    shutil.rmtree(partial / SHARDS, ignore_errors=True)
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)


def cache_rules(meta_or_path: dict | str | os.PathLike) -> int:
    """The scorer rules a metric cache was scored under (its meta.json, or the cache folder);
    caches written before the rules were recorded are rules 1."""
    meta = meta_or_path if isinstance(meta_or_path, dict) else json.loads((Path(meta_or_path) / META).read_text())
    return int(meta.get("rules", 1))


def cache_traffic(meta_or_path: dict | str | os.PathLike) -> str:
    """The traffic a metric cache was scored against, "log" or "reactive" (its meta.json, or
    the cache folder); caches written before the traffic was recorded replayed the log."""
    meta = meta_or_path if isinstance(meta_or_path, dict) else json.loads((Path(meta_or_path) / META).read_text())
    return str(meta.get("traffic", "log"))


def load_metric_cache(path: str | os.PathLike, *, verify: bool = False, traffic: str | None = None) -> TensorDict:
    """A finished metric cache as a TensorDict [N] of memory-mapped ("candidates", metric)
    entries [N, K], ("candidates", "score") (the aggregate) and ("candidates", "label_valid").
    The arrays' sizes (with ``verify`` their SHA-256 too) are checked against ``meta.json``.
    With ``traffic`` ("log" or "reactive"), a cache scored against the other traffic is refused."""
    path = Path(path)
    if not (path / META).is_file():
        partial = path.with_name(f".{path.name}.partial")
        hint = f" (an interrupted build is in '{partial}': run `idol-rl cache` again)" if partial.exists() else ""
        raise MetricCacheError(f"'{path}' is not a finished metric cache{hint}")
    meta = read_manifest(path / META, CACHE_FORMAT_VERSION, rebuild="rebuild it (`idol-rl cache ... overwrite=true`)",
                         error=MetricCacheError)
    rules = cache_rules(meta)
    if rules != SCORER_RULES:
        raise MetricCacheError(f"'{path}' holds labels scored under scorer rules {rules}, this idol-rl scores under rules "
                               f"{SCORER_RULES} (idol_rl.sim.scorer.SCORER_RULES): rebuild it (`idol-rl cache ... overwrite=true`)")
    if traffic is not None and cache_traffic(meta) != traffic:
        raise MetricCacheError(f"'{path}' holds labels scored against {cache_traffic(meta)} traffic, this run scores against "
                               f"{traffic} traffic: use a cache of {traffic} traffic (`idol-rl cache ... traffic={traffic}`)")
    check_files(path, meta, path / META, checksums=verify, error=MetricCacheError)
    # copy-on-write map: reads come from disk, a stray write never reaches the file
    labels = torch.from_numpy(np.load(path / LABELS, mmap_mode="c"))  # [N, K, M]
    n, k, _ = labels.shape
    names = meta["metrics"]
    agg = "pdms" if meta["version"] == "v1" else "epdms"
    cand = {m: labels[..., j] for j, m in enumerate(names) if m not in (agg,)}
    cand["score"] = labels[..., names.index(agg)]
    cand["label_valid"] = torch.ones(n, k, dtype=torch.bool)
    return TensorDict({"candidates": cand}, batch_size=[n])
