"""On-disk scene datasets: a memory-mapped TensorDict [N] plus a JSON manifest.

Layout of a dataset folder::

    DIR/
      manifest.json     world, version, split, seeds, counts per family, key table
      scenes/           TensorDict.memmap_ of the stacked scenes, batch size [N]

A dataset is written into a temporary sibling folder and renamed into place, so a reader
never sees half of one. The manifest records the size and SHA-256 of every file of
``scenes/`` (``"files"``): every load checks the sizes before mapping anything (a truncated
or extended file is refused, never padded), ``verify=True`` (and ``idol-rl validate``) the
checksums; the scenes are mapped copy-on-write, so an in-place edit of a loaded tensor never
reaches the file. The feature cache and the metric cache next to a dataset keep the same
record (:func:`file_table`, :func:`check_files`). Writers hold a lock on the target folder
(:func:`staged_folder`): two runs that build the same folder at once do it one after the
other, and ``overwrite`` replaces only a folder whose every entry idol-rl wrote.
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from filelock import FileLock, Timeout
from tensordict import TensorDict, TensorDictBase

from idol_rl.data.validate import validate

MANIFEST = "manifest.json"
SCENES = "scenes"
FORMAT_VERSION = 2  # 2: the manifest records every file's size and SHA-256
FILES = "files"  # manifest key of the file table
#: entries of a dataset folder that idol-rl writes next to the scenes (derived from them):
#: feature cache (finished or its shards), metric caches (finished or interrupted), anchors, PDM-Closed references,
#: the temporary files and locks of their writers
DERIVED = ("features", ".features.shards", "metric_cache_*", ".metric_cache_*.partial", "anchors_*.pt", "pdm_closed_*.pt", ".*.tmp",
           ".*.lock", ".*.old")


class DatasetError(FileNotFoundError):
    """A dataset folder is missing, incomplete, corrupted or of another format; the message names the file."""


def sha256_file(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def file_table(folder: str | os.PathLike, names: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``{path relative to folder: {"size": bytes, "sha256": hex}}`` of the files ``names``
    of ``folder`` (a name that is a folder stands for every file under it)."""
    folder = Path(folder)
    table = {}
    for name in names:
        path = folder / name
        for file in sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]:
            table[file.relative_to(folder).as_posix()] = {"size": file.stat().st_size, "sha256": sha256_file(file)}
    return dict(sorted(table.items()))


def check_files(folder: str | os.PathLike, manifest: dict[str, Any], manifest_file: str | os.PathLike, *,
                checksums: bool = False, error: type[Exception] = DatasetError) -> None:
    """Check the files a manifest's table lists: present, of the recorded size and (with
    ``checksums``) of the recorded SHA-256. Raises ``error`` naming the file, the recorded
    and the actual value. Reads nothing but the files' sizes unless ``checksums``."""
    folder = Path(folder)
    table = manifest.get(FILES)
    if not isinstance(table, dict) or not table:
        raise error(f"'{manifest_file}' records no file sizes and checksums; rebuild the folder with this idol-rl")
    for name, entry in table.items():
        file = folder / name
        if not file.is_file():
            raise error(f"'{file}' is missing (listed in '{manifest_file}')")
        size = file.stat().st_size
        if size != entry["size"]:
            raise error(f"'{file}' is {size} bytes, '{manifest_file}' recorded {entry['size']}: the file was truncated or "
                        "changed after it was written; rebuild it")
        if checksums and (digest := sha256_file(file)) != entry["sha256"]:
            raise error(f"'{file}': SHA-256 {digest[:16]}... differs from the {entry['sha256'][:16]}... recorded in "
                        f"'{manifest_file}': the file's content changed after it was written; rebuild it")


def write_manifest(folder: Path, manifest: dict[str, Any], payload: Iterable[str], name: str = MANIFEST) -> dict[str, Any]:
    """Write ``manifest`` plus the file table of ``payload`` (names in ``folder``) to
    ``folder / name``, atomically; returns the written manifest."""
    full = {**manifest, FILES: file_table(folder, payload)}
    atomic_write_text(folder / name, json.dumps(full, indent=2, sort_keys=True) + "\n")
    return full


@contextlib.contextmanager
def folder_lock(out: Path) -> Iterator[None]:
    """Hold the lock of the folder ``out`` (a ``.NAME.lock`` file beside it), waiting, with a
    message, while another process (or thread) holds it. Re-entrant in one thread: a caller
    may hold it around a check and a build that takes it again."""
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(out.with_name(f".{out.name}.lock")), is_singleton=True)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        print(f"waiting for another process writing '{out}' (lock '{lock.lock_file}')", file=sys.stderr, flush=True)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def foreign_entries(folder: Path, own: Iterable[str]) -> list[str]:
    """Entries of ``folder`` (relative paths) that match none of the patterns ``own``: what
    idol-rl did not write there. Folders matched by a pattern are not looked into."""
    patterns = tuple(own)
    foreign = []

    def walk(path: Path) -> None:
        for entry in sorted(path.iterdir()):
            rel = entry.relative_to(folder).as_posix()
            if any(fnmatch.fnmatchcase(rel, p) for p in patterns):
                continue
            if entry.is_dir() and any(p.startswith(rel + "/") for p in patterns):
                walk(entry)
            else:
                foreign.append(rel)

    walk(folder)
    return foreign


def check_replaceable(out: Path, manifest_name: str, payload: Iterable[str], what: str, derived: Iterable[str] = ()) -> None:
    """Refuse (FileExistsError) to replace ``out`` unless idol-rl wrote every entry of it: a
    manifest ``manifest_name`` that is JSON with a ``format_version``, the files its table
    lists (for a manifest written before the table: the patterns ``payload``)
    and the ``derived`` entries."""
    file = out / manifest_name
    try:
        manifest = json.loads(file.read_text())
    except (OSError, ValueError):
        manifest = None
    if not isinstance(manifest, dict) or "format_version" not in manifest:
        raise FileExistsError(f"'{out}' exists and is not an idol-rl {what} ('{file}' is missing or unreadable): "
                              "refusing to replace it; remove it yourself or choose another folder")
    table = manifest.get(FILES)
    # the files the table lists, or (a manifest of before the table) the payload's patterns
    own = [manifest_name, *derived, *(table if isinstance(table, dict) and table else payload)]
    if foreign := foreign_entries(out, own):
        shown = ", ".join(f"'{f}'" for f in foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise FileExistsError(f"'{out}' holds entries idol-rl did not write ({shown}): refusing to replace the {what}; "
                              "move them out or choose another folder")


def temporary_names(name_regex: str) -> re.Pattern:
    """The names ``tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp")`` gives (as
    :func:`staged_folder` and the shard writers of :mod:`idol_rl.data.distributed` call it)
    for a ``name`` that matches ``name_regex``; to match with ``fullmatch``."""
    return re.compile(rf"\.{name_regex}\.[a-z0-9_]{{8}}\.tmp")


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Remove the temporary folders an earlier writer of ``out`` left when it was killed
    (``.NAME.XXXXXXXX.tmp`` beside it, as :func:`staged_folder` names them). Only called with
    the lock of ``out`` held: no live writer of ``out`` then has one."""
    pattern = temporary_names(re.escape(out.name))
    stale = [p for p in out.parent.iterdir() if p.is_dir() and pattern.fullmatch(p.name)] if out.parent.is_dir() else []
    for path in stale:
        print(f"removing '{path}', left by a killed writer of '{out}'", file=sys.stderr, flush=True)
        shutil.rmtree(path, ignore_errors=True)
    return stale


@contextlib.contextmanager
def staged_folder(out: str | os.PathLike, *, overwrite: bool, what: str, manifest_name: str = MANIFEST,
                  payload: Iterable[str] = (), derived: Iterable[str] = ()) -> Iterator[Path]:
    """Build the folder ``out`` in a temporary sibling (yielded), then rename it into place.

    The lock of ``out`` is held throughout, so a second writer of the same folder waits and
    then finds it (and is refused without ``overwrite``). An existing ``out`` is an error
    without ``overwrite`` and, with it, is replaced only if idol-rl wrote all of it
    (:func:`check_replaceable`). On any error the temporary folder is removed."""
    out = Path(out)
    with folder_lock(out):
        if out.exists():
            if not overwrite:
                raise FileExistsError(f"{what} '{out}' exists; pass overwrite=true to replace it")
            check_replaceable(out, manifest_name, payload, what, derived)
        remove_stale_temporaries(out)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
        try:
            yield tmp
            publish_folder(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


@functools.cache
def _umask() -> int:
    """The process umask (read once: os.umask can only be read by setting it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then rename it to ``path``:
    a reader sees the old file or the complete new one, never half of it. The file gets the
    permissions ``open()`` would give it (0666 less the umask), not the temporary file's
    private 0600: reports, manifests and checkpoints are for others on the machine to read."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    atomic_write(path, lambda f: f.write(text.encode()))


def concat_memmap(parts: Iterable[TensorDictBase], num_scenes: int, out: Path) -> TensorDictBase:
    """The TensorDicts ``parts`` ([b_i] each, in order) copied into one new memory-mapped
    TensorDict [num_scenes] at ``out``, laid out from the first part's first row: how the
    builders that write scenes in pieces (shards, chunks) assemble them."""
    storage, row = None, 0
    for part in parts:
        if storage is None:
            storage = part[0].unsqueeze(0).expand(num_scenes).memmap_like(out)
        storage[row : row + part.shape[0]] = part
        row += part.shape[0]
    return storage


def publish_folder(tmp: Path, out: Path) -> None:
    """Move a completed temporary folder to ``out``, replacing what is there, by renames only."""
    if out.exists():
        trash = out.with_name(f".{out.name}.old")
        shutil.rmtree(trash, ignore_errors=True)
        os.replace(out, trash)
        os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out)


def save_scenes(scenes: TensorDictBase, out: str | os.PathLike, manifest: dict[str, Any], *, overwrite: bool = False) -> Path:
    """Validate ``scenes`` ([N]) and write them with ``manifest`` to ``out``, atomically.

    The folder appears under its final name only once everything is on disk. With
    ``overwrite=False`` an existing ``out`` is an error; with it, only a dataset folder is
    replaced (:func:`staged_folder`).
    """
    out = Path(out)
    if scenes.batch_dims != 1:
        raise ValueError(f"save_scenes expects a TensorDict of batch size [N], got {list(scenes.batch_size)}")
    validate(scenes)
    with staged_dataset(out, overwrite=overwrite) as tmp:
        scenes.memmap(tmp / SCENES, copy_existing=True)  # not memmap_: the caller keeps its tensors
        write_dataset_manifest(tmp, {"num_scenes": int(scenes.shape[0]), **manifest})
    return out


def staged_dataset(out: Path, *, overwrite: bool):
    """:func:`staged_folder` for a dataset folder (scenes, manifest and the derived entries)."""
    return staged_folder(out, overwrite=overwrite, what="dataset folder", payload=(SCENES,),
                         derived=DERIVED)


def write_dataset_manifest(folder: Path, manifest: dict[str, Any], extra: Iterable[str] = ()) -> dict[str, Any]:
    """The manifest of the dataset being built in ``folder``, with the format and the file
    table (of the scenes and the files ``extra`` written beside them)."""
    return write_manifest(folder, {**manifest, "format_version": FORMAT_VERSION}, [SCENES, *extra])


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a dataset folder."""
    path = Path(path)
    file = path / MANIFEST
    if not path.is_dir():
        raise DatasetError(f"dataset folder '{path}' does not exist")
    if not file.is_file():
        raise DatasetError(f"'{path}' is not a dataset: '{file}' is missing")
    return read_manifest(file, FORMAT_VERSION, rebuild="generate the dataset again (overwrite=true replaces it)")


def read_manifest(file: Path, version: int, *, rebuild: str, error: type[Exception] = DatasetError) -> dict[str, Any]:
    """The JSON manifest ``file`` of a dataset or cache, refused (``error``, naming the file) when
    it is not valid JSON or of another ``format_version`` than ``version`` (with ``rebuild``:
    how to make it again)."""
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise error(f"'{file}' is not valid JSON: {err}") from err
    if not isinstance(manifest, dict) or manifest.get("format_version") != version:
        found = manifest.get("format_version") if isinstance(manifest, dict) else None
        raise error(f"'{file}': format_version {found!r}, this idol-rl reads {version}; {rebuild}")
    return manifest


def load_scenes(path: str | os.PathLike, *, check: bool = True, verify: bool = False) -> TensorDictBase:
    """Load a saved dataset as a memory-mapped TensorDict of batch size [N].

    Nothing is read into memory until it is indexed. The files are mapped copy-on-write: an
    in-place edit of a loaded tensor stays in this process and never reaches the dataset.
    The file sizes recorded in the manifest are always checked first (a truncated file is
    refused, not padded); with ``verify`` the SHA-256 of every file too; with ``check`` the
    manifest's scene count and the key contract (shapes, dtypes; not values).
    """
    path = Path(path)
    manifest = load_manifest(path)
    folder = path / SCENES
    if not folder.is_dir():
        raise DatasetError(f"'{path}' is not a complete dataset: '{folder}' is missing")
    check_files(path, manifest, path / MANIFEST, checksums=verify)
    td = TensorDict.load_memmap(folder, mode="r")
    if check:
        if td.batch_dims != 1 or td.shape[0] != manifest["num_scenes"]:
            raise DatasetError(f"'{folder}' holds batch size {list(td.batch_size)}, the manifest says {manifest['num_scenes']} scenes")
        validate(td, check_finite=False)
    return td
