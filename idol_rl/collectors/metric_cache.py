"""``idol-rl cache``: the metric cache, the anchor vocabulary run by the candidate collector on every scene.

The metric cache is what :class:`~idol_rl.collectors.CandidateCollector` yields when its
policy is the frozen :class:`~idol_rl.collectors.AnchorVocabularyPolicy` (every scene's K
candidates are the K anchors), over the scenes of a dataset in order, written into a torchrl
storage on disk. Its rows are the rows of the pretraining replay buffer, which reads them in
as they are (``rb.extend(load_metric_cache(...))``), and :func:`metric_cache_storage` is the
same rows as a :class:`torchrl.data.TensorStorage` a replay buffer can sample from in place.
Every row's candidates are the same K anchors, so the storage keeps the vocabulary once
(``anchors.pt``) instead of in every row (it would be twice the labels' size: 96 bytes an
anchor beside ~45 of labels); a load puts it back as a view.

Layout next to the dataset (``DATASET/metric_cache_<anchors>_<version>/`` by default,
``..._<version>_reactive/`` for labels scored against reactive traffic)::

    meta.json   format 3: the inputs (scorer, anchors' SHA-256, dataset), the metric names, N, K,
                and the size and SHA-256 of anchors.pt and of every file under rows/
    anchors.pt  float32 [K, 8, 3] the anchor vocabulary (m, m, rad; rear-axle frame), a
                ``torch.save``d tensor (read with weights_only=True): every row's candidates
    rows/       a torchrl LazyMemmapStorage of N rows in torchrl's dump layout
                (storage_metadata.json, and the memory-mapped TensorDict [N]: tensordict's
                meta.json and one .memmap file per entry), the collector's rows but for
                candidates/trajectory (the anchors, anchors.pt):
        scene_index              int64 [N]            row of the scene in the dataset (its feature-cache row)
        expert/trajectory        float32 [N, 8, 3]    the logged future
        candidates/<metric>      float32 [N, K]       every sub-metric of the scorer
        candidates/score         float32 [N, K]       PDMS (v1) or EPDMS (v2)
        candidates/progress      float32 [N, K]       route progress (m) that EP is normalised from
        candidates/label_valid   bool [N, K]
        plan/future_index        int64 [N]            the anchor nearest the expert

Only numeric entries: a memory-mapped storage holds no strings. A cache of format 2 (one
``labels.npy`` [N, K, M]) is refused, naming its folder, with a message to rebuild it.

The cache is built in a ``.partial`` sibling folder and renamed into place when every scene
is done, so a reader never sees half of one. The scenes are cut into shards of
``batch_size`` scenes (one collector batch, one scoring call each), collected on the chosen
backend (this process, a local process pool or Ray: :mod:`idol_rl.data.distributed`) into
``.partial/shards/``, each shard's rows written atomically with their sizes and SHA-256; the
finished shards are then written in scene order into the storage. An interrupted run leaves
the partial folder behind; the next run with the same dataset, anchors and version collects
only the shards not finished yet (a finished shard is never scored again), anything else is
refused, naming the inputs that differ. The rows do not depend on the backend or the number
of workers: each shard is the same collector batch. A load checks the sizes (``verify=True``
the checksums too) and the vocabulary against ``anchors_sha256``, maps the rows copy-on-write
and adds ``candidates/trajectory`` [N, K, 8, 3] as the vocabulary expanded over the rows (a
view: no copy). A lock on the cache folder makes two builds of one cache run one after the other.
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

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorStorage

from idol_rl.collectors.candidate import CANDIDATES_KEY, INDEX_KEY, AnchorVocabularyPolicy, CandidateCollector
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

#: 2: meta.json records the arrays' sizes and SHA-256; 3: the rows of the collector in a torchrl storage (rows/),
#: their anchors once (anchors.pt)
CACHE_FORMAT_VERSION = 3
#: ANCHORS: the vocabulary, every row's CANDIDATES_KEY, stored once and not in rows/
META, ROWS, SHARDS, ANCHORS = "meta.json", "rows", "shards", "anchors.pt"
#: the files of a format-1/2 cache (labels.npy [N, K, M], done.npy): an overwrite may replace them
LEGACY_FILES = ("labels.npy", "done.npy")
#: scorer outputs the cache keeps beside the sub-metrics and the score
EXTRA_LABELS = ("progress",)
REBUILD = "rebuild it (`idol-rl cache ... overwrite=true`)"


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
    """Run the anchor vocabulary through the candidate collector on every scene of ``dataset``
    into a torchrl storage; returns the cache folder (layout: the module docstring).

    Args:
        dataset: dataset folder (``idol-rl generate``).
        anchors: anchor file ([K, 8, 3]).
        version, human_filter, traffic: scorer options (``PDMScorer``; human_filter None: its
            default, NAVSIM's: on for v2; traffic "log" or "reactive", v2 only).
        batch_size: scenes per collector batch (one scoring call), and per shard.
        out: cache folder (default :func:`default_cache_dir`).
        overwrite: replace a finished cache with the same name (of this format or an older one).
        scorer: a ready scorer (tests); overrides version, human_filter and traffic. It is
            pickled to the workers unless the shards run in this process (local, 1 worker).
        backend: where the shards are collected (default: in this process).
        threads: torch threads of each worker that is not this process; 0 keeps torch's default.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    scorer = scorer or PDMScorer(version, human_filter=human_filter, traffic=traffic)
    vocabulary = anchor_tensor(anchors)  # [K, 8, 3]
    manifest = load_manifest(dataset)
    scenes = load_scenes(dataset)
    n, k = int(scenes.shape[0]), int(vocabulary.shape[0])
    names = list(scorer.metric_keys) + [scorer.aggregate_key, *EXTRA_LABELS]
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
    work = CollectShard(str(Path(dataset)), vocabulary, scorer, batch_size, threads)
    with folder_lock(final):
        _build(final, meta, work, n, backend=backend or Backend(), overwrite=overwrite, progress=progress)
    return final


@dataclasses.dataclass
class CollectShard:
    """The rows of one shard of scenes (a worker's task): a :class:`CandidateCollector` running
    the :class:`AnchorVocabularyPolicy` of ``anchors`` [K, 8, 3] over the shard's scenes in
    order, in batches of ``batch_size`` scenes, the scenes read from the memory-mapped dataset
    ``dataset`` by the worker itself; the rows [b] written to ``FOLDER/rows`` (TensorDict.memmap)
    without their candidates' trajectories, which are the anchors (the cache stores them once)."""

    dataset: str
    anchors: torch.Tensor
    scorer: PDMScorer
    batch_size: int
    threads: int = 0

    def __call__(self, shard: Shard, folder: Path) -> None:
        if self.threads > 0:
            torch.set_num_threads(self.threads)
        scenes = load_scenes(self.dataset)  # memory-mapped, read-only: only the shard's scenes are read
        collector = CandidateCollector(scenes, AnchorVocabularyPolicy(self.anchors), self.scorer, batch_size=self.batch_size,
                                       total_scenes=shard.size, shuffle=False, indices=torch.arange(shard.start, shard.stop),
                                       extra_labels=EXTRA_LABELS)
        rows = torch.cat(list(collector))  # [b]
        collector.shutdown()
        for key, value in rows["candidates"].items():
            if value.is_floating_point() and not torch.isfinite(value).all():
                bad = rows[INDEX_KEY][~torch.isfinite(value).flatten(1).all(1)]
                raise MetricCacheError(f"non-finite ('candidates', '{key}') for scenes {bad.tolist()}: refusing to cache them")
        # the load puts the anchors back in place of this entry: it must be them, in every row
        if not torch.equal(rows.get(CANDIDATES_KEY), self.anchors.expand(rows.shape[0], *self.anchors.shape)):
            raise MetricCacheError(f"shard {shard}: the collector's candidates are not the anchor vocabulary: refusing to cache them")
        del rows[CANDIDATES_KEY]
        rows.memmap(folder / ROWS)


def _build(final: Path, meta: dict[str, Any], work: CollectShard, n: int, *, backend: Backend, overwrite: bool,
           progress: bool) -> None:
    """Build (or continue) the partial cache of ``final`` and publish it; the caller holds the lock."""
    if final.exists():
        if not overwrite:
            raise FileExistsError(f"metric cache '{final}' exists; pass overwrite=true to rebuild it")
        check_replaceable(final, META, (ANCHORS, ROWS, *LEGACY_FILES), "metric cache")
    partial = final.with_name(f".{final.name}.partial")
    created = not partial.exists()
    if partial.exists():
        try:
            old = json.loads((partial / META).read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        table = old.pop(FILES, None) if isinstance(old, dict) else None
        if old != meta:
            differ = sorted(k for k in set(old or {}) | set(meta) if (old or {}).get(k) != meta.get(k))
            raise MetricCacheError(f"'{partial}' is an interrupted cache of other inputs (differing: {differ}); "
                                   "delete it to start over")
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
    shutil.rmtree(partial / ROWS, ignore_errors=True)  # of an assembly that was killed
    storage = LazyMemmapStorage(n, scratch_dir=partial / ROWS, existsok=False)
    for shard, folder in zip(shards, folders, strict=True):  # in scene order: storage row i is scene i
        storage.set(torch.arange(shard.start, shard.stop), TensorDict.load_memmap(folder / ROWS, mode="r"))
    storage.dumps(partial / ROWS)  # torchrl's dump layout: the memory-mapped rows and storage_metadata.json
    del storage
    torch.save(work.anchors.contiguous().clone(), partial / ANCHORS)  # [K, 8, 3], its own storage only
    write_manifest(partial, meta, [ANCHORS, ROWS], name=META)  # the finished files' sizes and checksums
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


def _meta(meta_or_path: dict | str | os.PathLike) -> dict:
    return meta_or_path if isinstance(meta_or_path, dict) else json.loads((Path(meta_or_path) / META).read_text())


def cache_rules(meta_or_path: dict | str | os.PathLike) -> int:
    """The scorer rules a metric cache was scored under (its meta.json, or the cache folder);
    caches written before the rules were recorded are rules 1."""
    return int(_meta(meta_or_path).get("rules", 1))


def cache_traffic(meta_or_path: dict | str | os.PathLike) -> str:
    """The traffic a metric cache was scored against, "log" or "reactive" (its meta.json, or
    the cache folder); caches written before the traffic was recorded replayed the log."""
    return str(_meta(meta_or_path).get("traffic", "log"))


def cache_outdated(meta_or_path: dict | str | os.PathLike) -> str | None:
    """Why this idol-rl cannot read a finished metric cache it (or an older one) wrote, as a
    clause ("was scored under scorer rules 6", "is of format 2"), or None when it can: what
    ``idol-rl pretrain`` rebuilds instead of reusing."""
    meta = _meta(meta_or_path)
    if (version := meta.get("format_version", 1)) != CACHE_FORMAT_VERSION:
        return f"is of format {version}, this idol-rl reads format {CACHE_FORMAT_VERSION}"
    if (rules := cache_rules(meta)) != SCORER_RULES:
        return f"was scored under scorer rules {rules}, this idol-rl scores under rules {SCORER_RULES}"
    if ANCHORS not in (meta.get(FILES) or {}):
        return f"stores the anchors in every row (an early format 3), this idol-rl once ({ANCHORS})"
    return None


def load_metric_cache(path: str | os.PathLike, *, verify: bool = False, traffic: str | None = None) -> TensorDictBase:
    """The rows of a finished metric cache: a TensorDict [N] mapped copy-on-write from its
    torchrl storage (reads come from disk, a stray write never reaches the files), the rows the
    candidate collector yielded (module docstring): ``scene_index``, ``("expert", "trajectory")``,
    ``("candidates", m)`` [N, K] for every sub-metric, ``score`` (the aggregate), ``progress``,
    ``label_valid``, ``trajectory`` [N, K, 8, 3] and ``("plan", "future_index")``; what a
    pretraining replay buffer is extended with. ``("candidates", "trajectory")`` is the
    vocabulary of ``anchors.pt`` expanded over the N rows, a view of one [K, 8, 3] tensor in
    memory: indexing gathers a copy, but an in-place write through one row writes every row's
    (a write to the whole entry raises); the files are never written.

    The files' sizes (with ``verify`` their SHA-256 too) are checked against ``meta.json``, the
    vocabulary against its ``anchors_sha256``, and the rows' keys, shapes and dtypes against the
    cache's N, K and metrics. With ``traffic`` ("log" or "reactive"), a cache scored against the
    other traffic is refused."""
    path = Path(path)
    if not (path / META).is_file():
        partial = path.with_name(f".{path.name}.partial")
        hint = f" (an interrupted build is in '{partial}': run `idol-rl cache` again)" if partial.exists() else ""
        raise MetricCacheError(f"'{path}' is not a finished metric cache{hint}")
    # format 2 (labels.npy [N, K, M]) is not read: its rows would have to be rebuilt by hand from the labels
    meta = read_manifest(path / META, CACHE_FORMAT_VERSION, error=MetricCacheError,
                         rebuild=f"'{path}' is a metric cache of an older idol-rl (format 3 holds the collector's rows as a "
                                 f"torchrl storage, format 2 one labels.npy): {REBUILD}")
    if (rules := cache_rules(meta)) != SCORER_RULES:
        raise MetricCacheError(f"'{path}' holds labels scored under scorer rules {rules}, this idol-rl scores under rules "
                               f"{SCORER_RULES} (idol_rl.sim.scorer.SCORER_RULES): {REBUILD}")
    if traffic is not None and cache_traffic(meta) != traffic:
        raise MetricCacheError(f"'{path}' holds labels scored against {cache_traffic(meta)} traffic, this run scores against "
                               f"{traffic} traffic: use a cache of {traffic} traffic (`idol-rl cache ... traffic={traffic}`)")
    check_files(path, meta, path / META, checksums=verify, error=MetricCacheError)
    if ANCHORS not in meta[FILES]:  # built between format 3 and anchors.pt: the same labels, rows 3x the size
        raise MetricCacheError(f"'{path}' {cache_outdated(meta)}: {REBUILD}")
    rows = TensorDict.load_memmap(path / ROWS, mode="r")
    _check_rows(rows, meta, path / ROWS)
    anchors = _load_anchors(path / ANCHORS, meta)  # [K, 8, 3]
    rows.set(CANDIDATES_KEY, anchors.expand(rows.shape[0], *anchors.shape))  # [N, K, 8, 3], a view: no copy
    return rows


def _load_anchors(file: Path, meta: dict[str, Any]) -> torch.Tensor:
    """The vocabulary [K, 8, 3] of a cache's ``anchors.pt``, refused (naming the file) unless it
    is a float32 [K, 8, 3] tensor with the SHA-256 meta.json's ``anchors_sha256`` records."""
    try:
        anchors = torch.load(file, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - any unreadable file is the same refusal
        raise MetricCacheError(f"'{file}' is not a readable tensor file ({type(err).__name__}: {err}): {REBUILD}") from err
    shape = (int(meta["num_anchors"]), PLAN_STEPS, 3)
    if not isinstance(anchors, torch.Tensor) or anchors.dtype != torch.float32 or tuple(anchors.shape) != shape:
        got = f"{anchors.dtype} {list(anchors.shape)}" if isinstance(anchors, torch.Tensor) else type(anchors).__name__
        raise MetricCacheError(f"'{file}' holds {got}, expected torch.float32 {list(shape)}: {REBUILD}")
    if (digest := _digest(anchors)) != meta.get("anchors_sha256"):
        raise MetricCacheError(f"'{file}': the anchors' SHA-256 {digest[:16]}... differs from the anchors_sha256 "
                               f"{str(meta.get('anchors_sha256'))[:16]}... recorded in meta.json: the file changed after it "
                               f"was written; {REBUILD}")
    return anchors


def metric_cache_storage(path: str | os.PathLike, *, verify: bool = False, traffic: str | None = None) -> TensorStorage:
    """The metric cache as a :class:`torchrl.data.TensorStorage` over its copy-on-write rows
    (:func:`load_metric_cache`, same checks): a replay buffer built on it samples the cache in
    place, without a copy."""
    return TensorStorage(load_metric_cache(path, verify=verify, traffic=traffic))


def row_spec(meta: dict[str, Any]) -> dict[tuple[str, ...], tuple[tuple[int, ...], torch.dtype]]:
    """``{key: (shape, dtype)}`` of the rows stored in ``rows/`` of a cache with this
    ``meta.json``: every entry of the loaded rows but ``("candidates", "trajectory")``, which
    is ``anchors.pt`` [K, 8, 3] expanded to [N, K, 8, 3]."""
    n, k = int(meta["num_scenes"]), int(meta["num_anchors"])
    aggregate = "pdms" if meta["version"] == "v1" else "epdms"
    spec = {(INDEX_KEY,): ((n,), torch.int64), ("expert", "trajectory"): ((n, PLAN_STEPS, 3), torch.float32),
            ("candidates", "label_valid"): ((n, k), torch.bool), ("plan", "future_index"): ((n,), torch.int64)}
    spec.update({("candidates", "score" if m == aggregate else m): ((n, k), torch.float32) for m in meta["metrics"]})
    return spec


def _check_rows(rows: TensorDictBase, meta: dict[str, Any], folder: Path) -> None:
    n = int(meta["num_scenes"])
    if tuple(rows.batch_size) != (n,):
        raise MetricCacheError(f"'{folder}' holds rows of batch size {list(rows.batch_size)}, meta.json says {n} scenes: {REBUILD}")
    for key, (shape, dtype) in row_spec(meta).items():
        value = rows.get(key, None)
        if value is None:
            raise MetricCacheError(f"'{folder}' has no entry {key}: {REBUILD}")
        if tuple(value.shape) != shape or value.dtype != dtype:
            raise MetricCacheError(f"'{folder}': {key} is {value.dtype} {list(value.shape)}, expected {dtype} {list(shape)}: {REBUILD}")
