"""``idol-rl cache``: the metric cache, every anchor of the vocabulary scored on every scene.

Layout next to the dataset (``DATASET/metric_cache_<anchors>_<version>/`` by default,
``..._<version>_reactive/`` for labels scored against reactive traffic)::

    meta.json      version, traffic, metric names, K, anchor-file digest, dataset scene count
    labels.npy     [N, K, M] float32, memory-mapped: the sub-metrics, the aggregate, progress
    done.npy       [N] uint8: 1 once a scene's row is on disk

The cache is built in a ``.partial`` sibling folder and renamed into place when every scene
is done, so a reader never sees half of one. Rows are written batch by batch: labels first,
flushed, then the batch's ``done`` flags, flushed. An interrupted run leaves the partial
folder behind; the next run with the same dataset, anchors and version continues with the
scenes not done yet (a done row is never written again), anything else is refused. The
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

from idol_rl.data.dataset import (
    FILES,
    atomic_write_text,
    check_files,
    check_replaceable,
    folder_lock,
    load_manifest,
    load_scenes,
    read_manifest,
    write_manifest,
)
from idol_rl.data.keys import PLAN_STEPS
from idol_rl.sim.scorer import SCORER_RULES, TRAFFIC, PDMScorer

CACHE_FORMAT_VERSION = 2  # 2: meta.json records the arrays' sizes and SHA-256
META, LABELS, DONE = "meta.json", "labels.npy", "done.npy"


class MetricCacheError(RuntimeError, ValueError):
    """A metric cache is missing, incomplete, corrupted or belongs to other inputs; the message
    says which. A ValueError too: bad input, which ``idol-rl`` reports in one line."""


def read_anchor_tensor(path: str | os.PathLike) -> torch.Tensor:
    """[K, 8, 3] float32 anchors from an ``idol-rl anchors`` file or a bare ``torch.save``d
    tensor."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"anchor file '{path}' does not exist")
    data = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(data, dict) and "anchors" in data:
        data = data["anchors"]
    if not isinstance(data, torch.Tensor) or data.ndim != 3 or tuple(data.shape[1:]) != (PLAN_STEPS, 3) or data.shape[0] == 0:
        shape = list(data.shape) if isinstance(data, torch.Tensor) else type(data).__name__
        raise ValueError(f"'{path}': expected anchors of shape [K, {PLAN_STEPS}, 3] with K >= 1, got {shape}")
    if not torch.isfinite(data).all():
        raise ValueError(f"'{path}': anchors hold non-finite values")
    return data.float()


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
) -> Path:
    """Score the anchors on every scene of ``dataset``; returns the cache folder.

    Args:
        dataset: dataset folder (``idol-rl generate``).
        anchors: anchor file ([K, 8, 3]).
        version, human_filter, traffic: scorer options (``PDMScorer``; human_filter None: its
            default, NAVSIM's: on for v2; traffic "log" or "reactive", v2 only).
        batch_size: scenes per scoring call.
        out: cache folder (default :func:`default_cache_dir`).
        overwrite: replace a finished cache with the same name.
        scorer: a ready scorer (tests); overrides version, human_filter and traffic.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    scorer = scorer or PDMScorer(version, human_filter=human_filter, traffic=traffic)
    anchor_tensor = read_anchor_tensor(anchors)
    manifest = load_manifest(dataset)
    scenes = load_scenes(dataset)
    n, k = int(scenes.shape[0]), int(anchor_tensor.shape[0])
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
        "anchors_sha256": _digest(anchor_tensor),
        "anchors_file": str(Path(anchors)),
        "dataset": str(Path(dataset)),
        "dataset_world": manifest.get("world"),
        "dataset_split": manifest.get("split"),
    }
    meta = json.loads(json.dumps(meta))  # as meta.json reads back (tuples become lists), so an interrupted build compares equal
    final = Path(out) if out is not None else default_cache_dir(dataset, anchors, scorer.version, scorer.traffic)
    with folder_lock(final):
        _build(final, meta, scenes, anchor_tensor, scorer, names, batch_size=batch_size, overwrite=overwrite, progress=progress)
    return final


def _build(final: Path, meta: dict[str, Any], scenes, anchor_tensor: torch.Tensor, scorer: PDMScorer, names: list[str], *,
           batch_size: int, overwrite: bool, progress: bool) -> None:
    """Build (or continue) the partial cache of ``final`` and publish it; the caller holds the lock."""
    n, k = int(scenes.shape[0]), int(anchor_tensor.shape[0])
    if final.exists():
        if not overwrite:
            raise FileExistsError(f"metric cache '{final}' exists; pass overwrite=true to rebuild it")
        check_replaceable(final, META, (LABELS, DONE), "metric cache")
    partial = final.with_name(f".{final.name}.partial")
    if partial.exists():
        try:
            old = json.loads((partial / META).read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        if isinstance(old, dict):  # killed between writing the file table and publishing: the same inputs
            old.pop(FILES, None)
        if old != meta:
            raise MetricCacheError(
                f"'{partial}' is an interrupted cache of other inputs (dataset, anchors or scorer differ); "
                "delete it to start over"
            )
        labels = np.load(partial / LABELS, mmap_mode="r+")
        done = np.load(partial / DONE, mmap_mode="r+")
    else:
        partial.mkdir(parents=True)
        labels = np.lib.format.open_memmap(partial / LABELS, mode="w+", dtype=np.float32, shape=(n, k, len(names)))
        done = np.lib.format.open_memmap(partial / DONE, mode="w+", dtype=np.uint8, shape=(n,))
        labels.flush()
        done.flush()
        atomic_write_text(partial / META, json.dumps(meta, indent=2, sort_keys=True) + "\n")

    todo = np.flatnonzero(done == 0)
    start = time.perf_counter()
    for i in range(0, len(todo), batch_size):
        idx = torch.as_tensor(todo[i : i + batch_size])
        batch = scenes[idx]
        trajs = anchor_tensor[None].expand(len(idx), k, PLAN_STEPS, 3)
        result = scorer(batch, trajs)
        block = torch.stack([result[m].float() for m in names], -1).numpy()  # [b, K, M]
        if not np.isfinite(block).all():
            raise MetricCacheError(f"non-finite labels for scenes {idx.tolist()}: refusing to cache them")
        labels[idx.numpy()] = block
        labels.flush()
        done[idx.numpy()] = 1
        done.flush()
        if progress:
            count = i + len(idx)
            rate = count * k / max(time.perf_counter() - start, 1e-9)
            print(f"metric cache: {n - len(todo) + count}/{n} scenes ({rate:.0f} proposals/s)", flush=True)
    del labels, done
    write_manifest(partial, meta, [LABELS, DONE], name=META)  # the finished arrays' sizes and checksums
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
