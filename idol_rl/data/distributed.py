"""A data stage's work cut into shards of scenes, run in this process, a local process pool or
on Ray, behind one interface (:func:`run_shards`), so a stage (``generate``, ``cache``) never
forks per backend.

A stage describes one shard's work as a picklable callable ``work(shard, folder)`` that
computes the scenes ``shard.start:shard.stop`` and writes its files into ``folder``. Workers
get that callable and a :class:`Shard` (scene indices and paths), never a dataset: they open
their memory-mapped inputs themselves, read-only, so a worker's memory is bounded by one
shard. The shards live in a *shard store*, a folder the stage names::

    STORE/
      inputs.json                    the stage's inputs; a store of other inputs is refused
      shard_00000/                   a finished shard: the stage's files + shard.json
      .shard_00001.XXXXXXXX.tmp/     a shard being written (or left by a killed worker)

Each shard is written into a temporary folder and renamed into place once complete, with
``shard.json`` recording its scene range and the size and SHA-256 of its files (the table of
:func:`idol_rl.data.dataset.file_table`). A rerun skips the shards whose record and files
check out and redoes the rest; a shard whose worker died (killed, out of memory) leaves only
a temporary folder behind and is redone: on Ray by the task's retries (``max_retries``), and
in any case by the next run. The stage then assembles its output from the shards in scene
order, so the result does not depend on the backend, the number of workers or the order in
which shards finished.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tensordict import TensorDict

from idol_rl.data.dataset import (
    FILES,
    DatasetError,
    atomic_write_text,
    check_files,
    concat_memmap,
    file_table,
    temporary_names,
)
from idol_rl.data.workers import process_map

#: the ``backend=`` choices
BACKENDS = ("local", "ray")
INPUTS, RECORD = "inputs.json", "shard.json"


class ShardError(RuntimeError, ValueError):
    """A shard store of other inputs, or a shard that could not be computed; the message names
    the folder or the shard. A ValueError too: ``idol-rl`` reports it in one line."""


@dataclass(frozen=True)
class Shard:
    """Scenes ``start:stop`` of a stage's dataset, the ``index``-th shard."""

    index: int
    start: int
    stop: int

    @property
    def name(self) -> str:
        return f"shard_{self.index:05d}"

    @property
    def size(self) -> int:
        return self.stop - self.start

    def __str__(self) -> str:
        return f"{self.name} (scenes {self.start}-{self.stop - 1})"


def make_shards(num_scenes: int, shard_size: int) -> list[Shard]:
    """Scenes ``0:num_scenes`` cut into consecutive shards of ``shard_size`` (the last one shorter)."""
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    return [Shard(i, a, min(a + shard_size, num_scenes)) for i, a in enumerate(range(0, num_scenes, shard_size))]


@dataclass(frozen=True)
class Backend:
    """Where a stage's shards run.

    Attributes:
        name: "local" (this process for one worker, else a pool of spawned processes) or
            "ray" (one Ray task per shard, 1 CPU each).
        workers: local processes; for Ray without ``address``, the CPUs of the local Ray it starts.
        address: Ray's ``ray.init(address=...)``: None starts a local Ray of ``workers`` CPUs,
            "auto" joins the cluster this machine belongs to (``ray start``), "ray://HOST:10001" a
            remote one. A Ray already initialised in this process is used as it is.
        max_retries: times Ray reruns a shard whose worker died (an exception in the stage's
            code is not retried: it is reported).
        keys: the prefix of the configuration keys these come from, which every error names
            ("" for a stage command's own ``backend`` / ``workers`` / ``ray.*``; "collector." for
            fine-tuning's ``collector.backend``, ...).
    """

    name: str = "local"
    workers: int = 1
    address: str | None = None
    max_retries: int = 3
    keys: str = ""

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise ValueError(f"{self.keys}backend must be one of {list(BACKENDS)}, got {self.name!r}")
        if self.workers < 1:
            raise ValueError(f"{self.keys}workers must be >= 1, got {self.workers}")
        if self.max_retries < 0:
            raise ValueError(f"{self.keys}ray.max_retries must be >= 0, got {self.max_retries}")

    @classmethod
    def from_config(cls, cfg: Any, keys: str = "") -> Backend:
        """From the ``backend``, ``workers`` and ``ray.{address,max_retries}`` keys of ``cfg``, the
        node at ``keys`` of a run's configuration (the command's root by default)."""
        address = cfg.ray.address
        return cls(str(cfg.backend), int(cfg.workers), None if address is None else str(address), int(cfg.ray.max_retries), keys)


def shard_finished(store: Path, shard: Shard, *, checksums: bool = True) -> bool:
    """Whether ``store`` holds ``shard`` complete: its record names the same scene range and
    every file it lists has the recorded size (and, with ``checksums``, SHA-256)."""
    folder = store / shard.name
    try:
        record = json.loads((folder / RECORD).read_text())
        if not isinstance(record, dict) or [record.get("start"), record.get("stop")] != [shard.start, shard.stop]:
            return False
        check_files(folder, record, folder / RECORD, checksums=checksums)
    except (OSError, ValueError, DatasetError):
        return False
    return True


def _attempt(work: Callable[[Shard, Path], Any], store: Path, shard: Shard) -> Shard:
    """One attempt at ``shard`` (in a worker): the work into a temporary folder, the record,
    then a rename. A shard another attempt finished meanwhile is left as it is."""
    if shard_finished(store, shard, checksums=False):
        return shard
    tmp = Path(tempfile.mkdtemp(prefix=f".{shard.name}.", suffix=".tmp", dir=store))
    try:
        work(shard, tmp)
        names = sorted(p.name for p in tmp.iterdir())
        record = {"index": shard.index, "start": shard.start, "stop": shard.stop, FILES: file_table(tmp, names)}
        atomic_write_text(tmp / RECORD, json.dumps(record, indent=2, sort_keys=True) + "\n")
        try:
            os.replace(tmp, store / shard.name)
        except OSError:  # a duplicate attempt (a retry of a task thought lost) got there first
            if not shard_finished(store, shard):
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return shard


def _open_store(store: Path, inputs: dict[str, Any]) -> None:
    """Create ``store`` for ``inputs`` or check that it holds shards of the same inputs; remove
    the temporary folders of killed attempts. The caller holds the stage's lock."""
    inputs = json.loads(json.dumps(inputs))  # as inputs.json reads back (tuples become lists)
    file = store / INPUTS
    if file.is_file():
        try:
            old = json.loads(file.read_text())
        except json.JSONDecodeError:
            old = None
        if old != inputs:
            differ = sorted(k for k in set(old or {}) | set(inputs) if (old or {}).get(k) != inputs.get(k))
            raise ShardError(f"'{store}' holds shards of other inputs (differing: {differ}); delete it to start over")
    else:
        store.mkdir(parents=True, exist_ok=True)
        atomic_write_text(file, json.dumps(inputs, indent=2, sort_keys=True) + "\n")
    _remove_attempts(store)


def open_store(store: str | os.PathLike, inputs: dict[str, Any]) -> Path:
    """Create the shard store ``store`` for ``inputs``, or check that it holds shards of the same
    inputs (else :class:`ShardError`, naming the keys that differ), before a stage puts a file
    of its own there for its workers (``eval``: the fitted ego-status MLP). The caller holds
    the stage's lock; :func:`run_shards` checks the store again."""
    _open_store(Path(store), inputs)
    return Path(store)


def _remove_attempts(store: Path) -> None:
    """Remove the temporary folders of attempts that died (none is running: the caller holds the
    stage's lock and runs no task)."""
    stale = temporary_names(r"shard_\d+")
    for path in store.iterdir():
        if path.is_dir() and stale.fullmatch(path.name):
            shutil.rmtree(path, ignore_errors=True)


def run_shards(work: Callable[[Shard, Path], Any], shards: Sequence[Shard], store: str | os.PathLike, inputs: dict[str, Any],
               backend: Backend | None = None, *, on_done: Callable[[Shard, int, int], None] | None = None) -> list[Path]:
    """Compute every shard of ``shards`` that ``store`` does not hold finished, on ``backend``.

    ``work(shard, folder)`` writes the shard's files into ``folder`` (it runs in a worker: it
    must be picklable for more than one local worker or for Ray). ``inputs`` (JSON) identify
    the stage's inputs: a store of other inputs is refused (:class:`ShardError`). ``on_done(shard,
    finished_scenes, total_scenes)`` is called in this process as each shard finishes, in
    completion order (the progress across workers). Returns the finished shard folders in
    shard order. An exception in ``work`` is raised here as it is; the unfinished shards are
    cancelled and the finished ones kept for the next run (a store with none is removed).
    """
    store, backend = Path(store), backend or Backend()
    _open_store(store, inputs)
    todo = []
    for shard in shards:
        if shard_finished(store, shard):
            continue
        shutil.rmtree(store / shard.name, ignore_errors=True)  # a shard whose files do not check out is redone
        todo.append(shard)
    total = sum(s.size for s in shards)
    finished = total - sum(s.size for s in todo)
    if todo and len(todo) < len(shards):
        print(f"'{store}': {len(shards) - len(todo)} of {len(shards)} shards already finished, {len(todo)} to do",
              file=sys.stderr, flush=True)
    results = (_ray_map if backend.name == "ray" else _local_map)(functools.partial(_attempt, work, store), todo, backend)
    try:
        for shard in results:
            finished += shard.size
            if on_done is not None:
                on_done(shard, finished, total)
    except BaseException:
        getattr(results, "close", lambda: None)()  # the workers stopped (the pool terminated, Ray's tasks cancelled) first
        if any((store / s.name).is_dir() for s in shards):
            _remove_attempts(store)  # the finished shards are kept for the next run, the half ones not
        else:  # nothing to continue from: leave nothing behind
            shutil.rmtree(store, ignore_errors=True)
        raise
    _remove_attempts(store)  # of the workers that died on the way
    missing = [s for s in shards if not shard_finished(store, s, checksums=False)]
    if missing:
        raise ShardError(f"'{store}': {len(missing)} shards did not finish, the first {missing[0]}")
    return [store / s.name for s in shards]


def concat_shards(folders: Sequence[Path], name: str, num_scenes: int, out: Path) -> TensorDict:
    """The memory-mapped TensorDicts ``FOLDER/name`` [b] of the shard ``folders`` (as
    :func:`run_shards` returns them, in shard order) copied in that order into one new
    memory-mapped TensorDict [num_scenes] at ``out``, laid out from the first shard's first row."""
    return concat_memmap((TensorDict.load_memmap(folder / name, mode="r") for folder in folders), num_scenes, out)


def _local_map(run: Callable[[Shard], Shard], shards: Sequence[Shard], backend: Backend) -> Iterator[Shard]:
    if backend.workers == 1 or len(shards) <= 1:
        return map(run, shards)
    return process_map(run, shards, min(backend.workers, len(shards)), ordered=False)


@contextlib.contextmanager
def ray_session(backend: Backend) -> Iterator[Any]:
    """The ``ray`` module, initialised for ``backend`` unless this process already is (then
    left as it is); a Ray started here is shut down on exit."""
    try:
        import ray
    except ImportError:
        raise ShardError(f"{backend.keys}backend=ray needs Ray: pip install 'idol-rl[ray]'") from None
    started = not ray.is_initialized()
    if started:
        # "local": a new Ray of our own, even where RAY_ADDRESS or a `ray start` of this machine
        # would make ray.init() join that cluster instead
        if backend.address is None:
            ray.init(address="local", num_cpus=backend.workers, include_dashboard=False, log_to_driver=False)
        else:
            try:
                ray.init(address=backend.address, include_dashboard=False, log_to_driver=False)
            except (ConnectionError, ValueError) as err:
                raise ShardError(f"{backend.keys}ray.address={backend.address!r}: {str(err).splitlines()[0]} (start the cluster "
                                 f"with `ray start --head`, or {backend.keys}ray.address=null for a local Ray)") from None
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _call(run: Callable[[Shard], Shard], shard: Shard) -> Shard:
    return run(shard)


def _ray_map(run: Callable[[Shard], Shard], shards: Sequence[Shard], backend: Backend) -> Iterator[Shard]:
    if not shards:
        return
    with ray_session(backend) as ray:
        from ray.exceptions import RayTaskError, WorkerCrashedError

        task = ray.remote(num_cpus=1, max_retries=backend.max_retries)(_call)
        run_ref = ray.put(run)  # once in the object store, not once per task
        pending = {task.remote(run_ref, s): s for s in shards}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                shard = pending.pop(ready[0])
                try:
                    done = ray.get(ready[0])
                except RayTaskError as err:
                    cause = getattr(err, "cause", None)
                    if isinstance(cause, BaseException):
                        raise cause from None
                    raise
                except WorkerCrashedError as err:
                    raise ShardError(f"{shard}: its worker died {backend.max_retries + 1} times ({backend.keys}ray.max_retries="
                                     f"{backend.max_retries}): {str(err).splitlines()[0]}") from None
                yield done
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
