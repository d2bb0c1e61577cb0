"""On-disk scene datasets: a memory-mapped TensorDict [N] plus a JSON manifest.

Layout of a dataset folder::

    DIR/
      manifest.json     world, version, split, seeds, counts per family, key table
      scenes/           TensorDict.memmap_ of the stacked scenes, batch size [N]

A dataset is written into a temporary sibling folder and renamed into place, so a reader
never sees half of one.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from tensordict import TensorDict, TensorDictBase

from idol_rl.data.validate import validate

MANIFEST = "manifest.json"
SCENES = "scenes"
FORMAT_VERSION = 1


class DatasetError(FileNotFoundError):
    """A dataset folder is missing, incomplete or of another format; the message names the file."""


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then rename it to ``path``:
    a reader sees the old file or the complete new one, never half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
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
    ``overwrite=False`` an existing ``out`` is an error.
    """
    out = Path(out)
    if scenes.batch_dims != 1:
        raise ValueError(f"save_scenes expects a TensorDict of batch size [N], got {list(scenes.batch_size)}")
    validate(scenes)
    if out.exists() and not overwrite:
        raise FileExistsError(f"dataset folder '{out}' exists; pass overwrite=true to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        scenes.memmap(tmp / SCENES, copy_existing=True)  # not memmap_: the caller keeps its tensors
        full = {"format_version": FORMAT_VERSION, "num_scenes": int(scenes.shape[0]), **manifest}
        (tmp / MANIFEST).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
        publish_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a dataset folder."""
    path = Path(path)
    file = path / MANIFEST
    if not path.is_dir():
        raise DatasetError(f"dataset folder '{path}' does not exist")
    if not file.is_file():
        raise DatasetError(f"'{path}' is not a dataset: '{file}' is missing")
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"'{file}' is not valid JSON: {err}") from err
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"'{file}': format_version {manifest.get('format_version')!r}, this idol-rl reads {FORMAT_VERSION}")
    return manifest


def load_scenes(path: str | os.PathLike, *, check: bool = True) -> TensorDictBase:
    """Load a saved dataset as a memory-mapped TensorDict of batch size [N].

    Nothing is read into memory until it is indexed. With ``check`` the manifest's scene
    count and the key contract (shapes, dtypes; not values) are verified.
    """
    path = Path(path)
    manifest = load_manifest(path)
    folder = path / SCENES
    if not folder.is_dir():
        raise DatasetError(f"'{path}' is not a complete dataset: '{folder}' is missing")
    td = TensorDict.load_memmap(folder)
    if check:
        if td.batch_dims != 1 or td.shape[0] != manifest["num_scenes"]:
            raise DatasetError(f"'{folder}' holds batch size {list(td.batch_size)}, the manifest says {manifest['num_scenes']} scenes")
        validate(td, check_finite=False)
    return td
