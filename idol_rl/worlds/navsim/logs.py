"""Reading NAVSIM log pickles and cutting them into scenes, as NAVSIM's ``filter_scenes``
does (navsim/common/dataloader.py).

A log is a list of frame dicts at 2 Hz. Windows of ``num_history_frames +
num_future_frames`` frames start every ``frame_interval`` frames (NAVSIM's default interval is
the window length: scenes do not overlap); a window shorter than that is dropped; with
``has_route`` a window whose current frame (index ``num_history_frames - 1``) has no
roadblock ids is dropped; ``tokens`` keeps the windows whose current-frame token is listed,
``log_names`` the logs listed, ``max_scenes`` stops after that many. The scene contract needs
t = -1.5 .. 5.0 s, so idol-rl reads windows of exactly 4 history and 10 future frames.

Every frame is checked for the fields :mod:`idol_rl.worlds.navsim.layout` lists, their
shapes and finite values; a problem is a :class:`LogError` naming the file, the frame and the
key (never a scene with silent zeros).
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from idol_rl.worlds.navsim import layout as L


class LogError(ValueError):
    """A log pickle is missing, unreadable or malformed; the message names the file (and frame, key)."""


@dataclass
class SceneFilter:
    """NAVSIM's scene filter (the keys of its scene-filter YAMLs that idol-rl reads)."""

    num_history_frames: int = L.NUM_HISTORY_FRAMES
    num_future_frames: int = L.NUM_FUTURE_FRAMES
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: list[str] | None = None
    tokens: list[str] | None = None
    #: keys of a NAVSIM filter YAML that do not change which original scenes are read
    IGNORED = ("_target_", "_convert_", "include_synthetic_scenes", "all_mapping", "synthetic_scene_tokens",
               "reactive_synthetic_initial_tokens", "non_reactive_synthetic_initial_tokens")

    def __post_init__(self):
        if (self.num_history_frames, self.num_future_frames) != (L.NUM_HISTORY_FRAMES, L.NUM_FUTURE_FRAMES):
            raise ValueError(f"scene filter: num_history_frames={self.num_history_frames}, num_future_frames="
                             f"{self.num_future_frames}; the scene contract holds t = -1.5 .. 5.0 s, i.e. "
                             f"{L.NUM_HISTORY_FRAMES} history and {L.NUM_FUTURE_FRAMES} future frames")
        if self.frame_interval is None:
            self.frame_interval = self.num_frames
        if self.frame_interval < 1:
            raise ValueError(f"scene filter: frame_interval must be >= 1, got {self.frame_interval}")

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @classmethod
    def from_yaml(cls, path: str | Path, **defaults) -> SceneFilter:
        """A NAVSIM scene-filter YAML (e.g. train_test_split/scene_filter/navtest.yaml); keys it
        lacks take ``defaults``. An unknown key is an error naming the file."""
        import yaml

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"scene filter '{path}' does not exist")
        data = yaml.safe_load(path.read_text()) or {}
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known - set(cls.IGNORED))
        if unknown:
            raise ValueError(f"scene filter '{path}': unknown keys {unknown}")
        if data.get("include_synthetic_scenes"):
            raise ValueError(f"scene filter '{path}': include_synthetic_scenes is not supported (idol-rl reads original scenes)")
        return cls(**{**defaults, **{k: v for k, v in data.items() if k in known}})


_ARRAYS = {"ego2global_translation": (3,), "ego2global_rotation": (4,), "ego_dynamic_state": (4,), "driving_command": (4,)}
_ANNS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
REQUIRED = ("token", "timestamp", "log_name", "scene_token", "map_location", *_ARRAYS, "roadblock_ids", "traffic_lights",
            "lidar_path", "cams", "anns")


#: the only globals a NAVSIM log pickle needs: numpy arrays, dtypes and scalars (the rest is
#: dicts, lists, strings and numbers, which need none)
_LOG_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),  # arrays in pickle protocol 5
    ("_codecs", "encode"),  # array bytes in protocol 2 (str -> bytes; torch's weights_only unpickler allows it too)
    ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
})


class UnexpectedGlobal(pickle.UnpicklingError):
    """A log pickle names a global a NAVSIM log does not hold."""


class _LogUnpickler(pickle.Unpickler):
    """Unpickles log data only: a pickle can run any callable it names, so a log that names
    anything beyond numpy's array reconstruction is refused (the counterpart of
    ``torch.load(weights_only=True)`` for the logs a user downloads)."""

    def find_class(self, module: str, name: str):
        if (module, name) not in _LOG_GLOBALS:
            raise UnexpectedGlobal(f"it names {module}.{name}, which a NAVSIM log does not hold; refused")
        return super().find_class(module, name)


def load_log(path: str | Path) -> list[dict]:
    """The frames of the log pickle ``path``, every one checked (LogError naming the file).
    Read with a restricted unpickler: numpy arrays and plain containers only."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"log '{path}' does not exist")
    try:
        with open(path, "rb") as f:
            frames = _LogUnpickler(f).load()
    except UnexpectedGlobal as err:
        raise LogError(f"log '{path}' is not a NAVSIM log pickle: {err}") from err
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, AttributeError, ImportError, IndexError) as err:
        raise LogError(f"log '{path}' is not a readable log pickle (truncated or corrupted?): "
                       f"{type(err).__name__}: {err}") from err
    if not isinstance(frames, list) or not all(isinstance(fr, dict) for fr in frames):
        raise LogError(f"log '{path}' holds a {type(frames).__name__}, not a list of frame dicts")
    for i, frame in enumerate(frames):
        check_frame(frame, f"log '{path}', frame {i} (token {frame.get('token')!r})")
    return frames


def check_frame(frame: dict, where: str) -> None:
    """Raise LogError (prefixed ``where``) unless ``frame`` has every field with its shape."""
    missing = [k for k in REQUIRED if k not in frame]
    if missing:
        raise LogError(f"{where}: lacks the key(s) {missing}")
    for key, shape in _ARRAYS.items():
        value = np.asarray(frame[key], dtype=np.float64)
        if value.shape != shape or not np.isfinite(value).all():
            raise LogError(f"{where}: '{key}' must be {list(shape)} finite numbers, got {value.tolist()!r}")
    anns = frame["anns"]
    if not isinstance(anns, dict) or (gone := [k for k in _ANNS if k not in anns]):
        raise LogError(f"{where}: 'anns' lacks the key(s) {gone if isinstance(anns, dict) else list(_ANNS)}")
    n = len(anns["gt_names"])
    boxes = np.asarray(anns["gt_boxes"], np.float64)
    if boxes.shape != (n, 7) and not (n == 0 and boxes.size == 0):
        raise LogError(f"{where}: 'anns.gt_boxes' has shape {list(boxes.shape)}, expected [{n}, 7]")
    boxes = boxes.reshape(n, 7)
    velocity = np.asarray(anns["gt_velocity_3d"], np.float64)
    if velocity.shape != (n, 3) and not (n == 0 and velocity.size == 0):
        raise LogError(f"{where}: 'anns.gt_velocity_3d' has shape {list(velocity.shape)}, expected [{n}, 3]")
    velocity = velocity.reshape(n, 3)
    if len(anns["track_tokens"]) != n or len(anns["instance_tokens"]) != n:
        raise LogError(f"{where}: 'anns' lists {n} names, {len(anns['track_tokens'])} track tokens and "
                       f"{len(anns['instance_tokens'])} instance tokens")
    if not (np.isfinite(boxes).all() and np.isfinite(velocity[:, :2]).all()):
        raise LogError(f"{where}: 'anns.gt_boxes' or 'anns.gt_velocity_3d' hold non-finite values")
    unknown = sorted({str(x) for x in anns["gt_names"]} - set(L.CLASS_NAMES))
    if unknown:
        raise LogError(f"{where}: 'anns.gt_names' holds unknown types {unknown} (known: {sorted(L.CLASS_NAMES)})")


@dataclass
class SceneRef:
    """One scene cut from a log: the log file, the window's frames and its current-frame token."""

    log_file: Path
    token: str
    frames: list[dict] = field(repr=False)


def log_files(folder: Path, scene_filter: SceneFilter) -> list[Path]:
    """The log pickles of ``folder`` (sorted by name), those of ``log_names`` only when given;
    a listed log that is absent is an error naming it."""
    if not folder.is_dir():
        raise LogError(f"log folder '{folder}' does not exist (expected <data_root>/navsim_logs/<split>)")
    files = sorted(p for p in folder.iterdir() if p.suffix == ".pkl")
    if scene_filter.log_names is not None:
        wanted = set(scene_filter.log_names)
        files = [p for p in files if p.stem in wanted]
        absent = sorted(wanted - {p.stem for p in files})
        if absent:
            raise LogError(f"log folder '{folder}' lacks {len(absent)} log(s) the scene filter lists, e.g. "
                           f"'{folder / (absent[0] + '.pkl')}'")
    return files


def cut_scenes(log_file: Path, frames: list[dict], scene_filter: SceneFilter) -> Iterator[SceneRef]:
    """The scenes of one log, in order (NAVSIM's windows and filters, ``max_scenes`` aside)."""
    n, h = scene_filter.num_frames, scene_filter.num_history_frames
    tokens = set(scene_filter.tokens) if scene_filter.tokens is not None else None
    for start in range(0, len(frames), scene_filter.frame_interval):
        window = frames[start:start + n]
        if len(window) < n:
            continue
        current = window[h - 1]
        if scene_filter.has_route and len(current["roadblock_ids"]) == 0:
            continue
        if tokens is not None and current["token"] not in tokens:
            continue
        yield SceneRef(log_file, str(current["token"]), window)
