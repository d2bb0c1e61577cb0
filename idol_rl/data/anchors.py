"""The anchor vocabulary: k-means over the train split's expert trajectories.

Each expert trajectory ("expert", "trajectory", 8 poses x (x, y, heading) at t = 0.5 .. 4 s
in the current rear-axle frame) is flattened to 24 numbers, as WoTE and Hydra-MDP do
(MODEL_AND_LOSSES.md step 2), and clustered with k-means++ seeding and Lloyd iterations in
float64 torch; the same seed gives the same vocabulary. The vocabulary is written to one
file (``torch.save`` of ``{"anchors": [K, 8, 3] float32, "manifest": {...}}``) through a
temporary name and a rename, with a manifest naming the source dataset (path, world, split,
seed), k, the seed and the inertia, and the coverage report of :func:`anchor_coverage`.

``idol-rl anchors dataset=DIR k=256 out=FILE`` (configs/anchors.yaml) builds it;
:func:`load_anchors` reads it back and checks it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from idol_rl.data.dataset import atomic_write, load_manifest, load_scenes
from idol_rl.data.keys import PLAN_STEPS

ANCHOR_FORMAT_VERSION = 1

#: trajectory categories of the coverage report (thresholds on the final pose)
STANDSTILL_M = 1.0  #: final displacement below this: standing still
LANE_CHANGE_LATERAL_M = (2.5, 6.0)  #: |final lateral offset| in this range ...
LANE_CHANGE_HEADING_RAD = 0.2  #: ... with |final heading| below this: a lane change
TURN_HEADING_RAD = 0.5  #: |final heading| above this: a turn


class AnchorError(ValueError):
    """An anchor file is missing, malformed or does not match what was asked; the message names the file."""


def _check_trajectories(x: Any, name: str, *, k: int | None = None, rows: str = "N",
                        error: type[ValueError] = ValueError) -> torch.Tensor:
    """``x`` itself when it is a [N, 8, 3] tensor (x, y, heading; N >= 1, and N == ``k`` when
    given) of finite values; otherwise ``error`` with ``name`` and what is wrong. The one check
    of a vocabulary (built, saved, loaded or passed in) and of a set of expert trajectories."""
    if not isinstance(x, torch.Tensor) or x.ndim != 3 or tuple(x.shape[1:]) != (PLAN_STEPS, 3) or not len(x):
        seen = list(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        rows = rows if k is None else f"K={k}"
        raise error(f"{name}: expected shape [{rows}, {PLAN_STEPS}, 3] (x, y, heading; at least one row), got {seen}")
    if not torch.isfinite(x).all():
        raise error(f"{name}: {int((~torch.isfinite(x)).sum())} non-finite values")
    if k is not None and x.shape[0] != k:
        raise error(f"{name} holds K={x.shape[0]} anchors, {k} were asked for (e.g. the model's num_anchors)")
    return x


def _sq_dist(x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    # no matrix-product shortcut: exact and independent of the BLAS thread count
    return torch.cdist(x, c, compute_mode="donot_use_mm_for_euclid_dist").square()  # [N, K]


def _kmeans_pp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding (D^2 sampling), [k, D]."""
    n = x.shape[0]
    idx = [int(torch.randint(n, (1,), generator=gen))]
    d2 = _sq_dist(x, x[idx])[:, 0]  # [N] distance to the nearest chosen centre
    for _ in range(1, k):
        total = d2.sum()
        if total > 0:
            nxt = int(torch.multinomial(d2 / total, 1, generator=gen))
        else:  # every point sits on a centre already (duplicates): any point will do
            nxt = int(torch.randint(n, (1,), generator=gen))
        idx.append(nxt)
        d2 = torch.minimum(d2, _sq_dist(x, x[nxt:nxt + 1])[:, 0])
    return x[idx].clone()


def kmeans(x: torch.Tensor, k: int, *, seed: int = 0, n_init: int = 1, max_iterations: int = 300, tolerance: float = 1e-6
           ) -> tuple[torch.Tensor, torch.Tensor, float, int]:
    """k-means++ seeded Lloyd iterations, the best of ``n_init`` runs by inertia.

    Args:
        x: [N, D] points (computed in float64).
        k: clusters, 1 <= k <= N.
        seed: the seeds of every run are drawn from one generator seeded with it.
        max_iterations: Lloyd iterations per run at most.
        tolerance: stop when the squared centre shift falls below ``tolerance`` times the
            mean per-dimension variance of x (scikit-learn's criterion).

    Returns:
        centres [k, D] (float64), labels [N], inertia (sum of squared distances to the
        nearest centre) and the iterations of the best run.
    """
    if x.ndim != 2:
        raise ValueError(f"kmeans: expected points of shape [N, D], got {list(x.shape)}")
    n = x.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"kmeans: k={k} clusters need 1 <= k <= N={n} points")
    if n_init < 1 or max_iterations < 1 or tolerance < 0:
        raise ValueError(f"kmeans: n_init={n_init} and max_iterations={max_iterations} must be >= 1, tolerance={tolerance} >= 0")
    x = x.double()
    tol = tolerance * float(x.var(0, unbiased=False).mean())
    gen = torch.Generator().manual_seed(int(seed))
    best = None
    for _ in range(n_init):
        c = _kmeans_pp(x, k, gen)
        iterations = 0
        for it in range(1, max_iterations + 1):
            iterations = it
            d2 = _sq_dist(x, c)  # [N, K]
            near, labels = d2.min(1)
            counts = torch.bincount(labels, minlength=k)
            new = torch.zeros_like(c).index_add_(0, labels, x) / counts.clamp_min(1)[:, None].double()
            empty = torch.nonzero(counts == 0)[:, 0]
            if empty.numel():  # re-seed empty clusters at the points worst served (deterministic)
                far = torch.argsort(near, descending=True, stable=True)[: empty.numel()]
                new[empty] = x[far]
            shift = (new - c).square().sum()
            c = new
            if shift <= tol:
                break
        near, labels = _sq_dist(x, c).min(1)
        inertia = float(near.sum())
        if best is None or inertia < best[2]:
            best = (c, labels, inertia, iterations)
    return best


def expert_trajectories(dataset: str | os.PathLike) -> torch.Tensor:
    """("expert", "trajectory") of every scene of a dataset folder: [N, 8, 3] float32."""
    scenes = load_scenes(dataset)
    return scenes.get(("expert", "trajectory")).as_subclass(torch.Tensor).float().clone()


def _categories(traj: torch.Tensor) -> dict[str, torch.Tensor]:
    """Boolean masks [N] of the trajectory kinds of the coverage report (final pose)."""
    final = traj[:, -1]  # [N, 3]
    disp, lat, head = final[:, :2].norm(dim=-1), final[:, 1], final[:, 2]
    lo, hi = LANE_CHANGE_LATERAL_M
    lane = (lat.abs() >= lo) & (lat.abs() <= hi) & (head.abs() < LANE_CHANGE_HEADING_RAD)
    return {
        "standstill": disp < STANDSTILL_M,
        "lane_change_left": lane & (lat > 0),
        "lane_change_right": lane & (lat < 0),
        "left_turn": head > TURN_HEADING_RAD,
        "right_turn": head < -TURN_HEADING_RAD,
    }


def anchor_coverage(anchors: torch.Tensor, trajectories: torch.Tensor) -> dict[str, Any]:
    """How well a vocabulary covers a set of expert trajectories.

    Args:
        anchors: [K, 8, 3]; trajectories: [N, 8, 3] (x, y, heading, rear-axle frame).

    Returns a dict: ``within_1m`` / ``within_2m`` (fraction of trajectories whose nearest
    anchor is within 1 m / 2 m in the 24-D Euclidean distance of the flattened poses, the
    distance the planner's losses use), ``within_1m_max_pose`` / ``within_2m_max_pose`` (the
    same with the largest position error over the 8 poses), ``mean_nearest_distance``
    (24-D), and per trajectory kind (standstill: final displacement < 1 m; lane change left /
    right: |final lateral| in [2.5, 6] m with |final heading| < 0.2 rad; left / right turn:
    |final heading| > 0.5 rad) ``represented`` (True when at least one anchor is of that kind),
    ``anchors_of_kind`` and ``experts_of_kind`` (counts).
    """
    a = _check_trajectories(anchors, "anchors").double()
    t = _check_trajectories(trajectories, "trajectories").double()
    l2 = torch.cdist(t.flatten(1), a.flatten(1), compute_mode="donot_use_mm_for_euclid_dist").min(1).values  # [N]
    pose = (t[:, None, :, :2] - a[None, :, :, :2]).norm(dim=-1).amax(-1).min(1).values  # [N] over [N, K, 8]
    kinds_a, kinds_t = _categories(a), _categories(t)
    return {
        "num_trajectories": int(t.shape[0]),
        "num_anchors": int(a.shape[0]),
        "within_1m": float((l2 <= 1.0).double().mean()),
        "within_2m": float((l2 <= 2.0).double().mean()),
        "within_1m_max_pose": float((pose <= 1.0).double().mean()),
        "within_2m_max_pose": float((pose <= 2.0).double().mean()),
        "mean_nearest_distance": float(l2.mean()),
        "represented": {k: bool(v.any()) for k, v in kinds_a.items()},
        "anchors_of_kind": {k: int(v.sum()) for k, v in kinds_a.items()},
        "experts_of_kind": {k: int(v.sum()) for k, v in kinds_t.items()},
    }


def build_anchors(dataset: str | os.PathLike, k: int = 256, *, seed: int = 0, n_init: int = 1, max_iterations: int = 300,
                  tolerance: float = 1e-6) -> tuple[torch.Tensor, dict[str, Any]]:
    """k-means vocabulary [K, 8, 3] float32 of a train-split dataset and its manifest."""
    source = load_manifest(dataset)
    if source.get("split") != "train":
        raise ValueError(f"anchors are built from the train split; dataset '{dataset}' is split {source.get('split')!r}")
    traj = expert_trajectories(dataset)  # [N, 8, 3]
    if traj.shape[0] < k:
        raise ValueError(f"k={k} anchors need at least {k} expert trajectories; dataset '{dataset}' has {traj.shape[0]}")
    centres, _, inertia, iterations = kmeans(traj.flatten(1), k, seed=seed, n_init=n_init, max_iterations=max_iterations,
                                             tolerance=tolerance)
    anchors = centres.reshape(k, PLAN_STEPS, 3).float()
    manifest = {
        "format_version": ANCHOR_FORMAT_VERSION,
        "source": {"path": str(dataset), **{key: source.get(key) for key in ("world", "world_version", "split", "seed", "num_scenes")}},
        "k": int(k),
        "seed": int(seed),
        "n_init": int(n_init),
        "max_iterations": int(max_iterations),
        "tolerance": float(tolerance),
        "iterations": int(iterations),
        "inertia": inertia,
        "coverage": anchor_coverage(anchors, traj),
    }
    return anchors, manifest


def save_anchors(path: str | os.PathLike, anchors: torch.Tensor, manifest: dict[str, Any], *, overwrite: bool = False) -> Path:
    """Write the vocabulary and its manifest to ``path`` through a temporary file and a rename."""
    path = Path(path)
    _check_trajectories(anchors, "anchors")
    if path.exists() and not overwrite:
        raise FileExistsError(f"anchor file '{path}' exists; pass overwrite=true to replace it")
    payload = {"anchors": anchors.detach().float().contiguous().clone(), "manifest": manifest}
    return atomic_write(path, lambda f: torch.save(payload, f))


def _read(path: Path) -> Any:
    """What ``path`` holds (tensors and plain data only: ``weights_only``)."""
    if not path.is_file():
        raise AnchorError(f"anchor file '{path}' does not exist (build it with `idol-rl anchors dataset=DIR out={path}`)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001  (any unpickling failure means the same thing)
        raise AnchorError(f"'{path}' is not an anchor file: {type(err).__name__}: {err}") from err


def load_anchor_file(path: str | os.PathLike) -> tuple[torch.Tensor, dict[str, Any]]:
    """The vocabulary [K, 8, 3] float32 and the manifest of an anchor file, checked."""
    path = Path(path)
    data = _read(path)
    if not isinstance(data, dict) or set(data) != {"anchors", "manifest"}:
        raise AnchorError(f"'{path}' is not an anchor file: expected the entries 'anchors' and 'manifest'")
    anchors, manifest = data["anchors"], data["manifest"]
    if not isinstance(manifest, dict) or manifest.get("format_version") != ANCHOR_FORMAT_VERSION:
        version = manifest.get("format_version") if isinstance(manifest, dict) else None
        raise AnchorError(f"'{path}': anchor format_version {version!r}, this idol-rl reads {ANCHOR_FORMAT_VERSION}")
    for key in ("source", "k", "seed", "inertia"):
        if key not in manifest:
            raise AnchorError(f"'{path}': the manifest lacks '{key}'")
    if not isinstance(anchors, torch.Tensor) or anchors.dtype != torch.float32:
        raise AnchorError(f"'{path}': anchors must be a float32 tensor, got {getattr(anchors, 'dtype', type(anchors).__name__)}")
    _check_trajectories(anchors, f"'{path}': anchors", k=int(manifest["k"]), error=AnchorError)
    return anchors, manifest


def load_anchors(path: str | os.PathLike, k: int | None = None) -> torch.Tensor:
    """The anchor vocabulary of ``path``: [K, 8, 3] float32 (x, y, heading at t = 0.5 .. 4 s,
    rear-axle frame). With ``k`` the file must hold exactly that many anchors.

    Raises:
        AnchorError: naming the file, when it is missing, malformed or holds another K.
    """
    anchors, _ = load_anchor_file(path)
    return _check_trajectories(anchors, f"'{path}'", k=k, rows="K", error=AnchorError)


def anchor_tensor(anchors: torch.Tensor | str | os.PathLike, k: int | None = None) -> torch.Tensor:
    """A [K, 8, 3] float32 vocabulary (K >= 1) from a tensor, from an ``idol-rl anchors``
    file (read by :func:`load_anchors`, its manifest checked) or from a bare ``torch.save``d
    tensor (a vocabulary built elsewhere). With ``k`` it must hold exactly that many anchors.

    Raises:
        AnchorError: naming the file or the value, when it is missing, malformed or holds another K.
    """
    name = "anchors"
    if isinstance(anchors, str | os.PathLike):
        path = Path(anchors)
        data = _read(path)
        if isinstance(data, dict):
            return load_anchors(path, k)
        anchors, name = data, f"'{path}'"
    if not isinstance(anchors, torch.Tensor):
        raise AnchorError(f"{name}: expected a [K, {PLAN_STEPS}, 3] tensor (x, y, heading) or an anchor file, got {type(anchors).__name__}")
    _check_trajectories(anchors, name, k=k, rows="K", error=AnchorError)
    return anchors.detach().float().clone()


def format_coverage(coverage: dict[str, Any]) -> str:
    """The coverage report as a Markdown table."""
    lines = [
        f"anchor coverage of {coverage['num_trajectories']} expert trajectories by {coverage['num_anchors']} anchors",
        "",
        "| distance to the nearest anchor | <= 1 m | <= 2 m |",
        "|---|---:|---:|",
        f"| 24-D Euclidean | {coverage['within_1m']:.1%} | {coverage['within_2m']:.1%} |",
        f"| max pose distance | {coverage['within_1m_max_pose']:.1%} | {coverage['within_2m_max_pose']:.1%} |",
        "",
        f"mean 24-D distance to the nearest anchor: {coverage['mean_nearest_distance']:.3f}",
        "",
        "| kind | represented | anchors | expert trajectories |",
        "|---|---|---:|---:|",
    ]
    for kind, ok in coverage["represented"].items():
        lines.append(f"| {kind} | {'yes' if ok else 'NO'} | {coverage['anchors_of_kind'][kind]} | {coverage['experts_of_kind'][kind]} |")
    return "\n".join(lines)
