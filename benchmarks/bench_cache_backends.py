"""Metric-cache throughput per backend: ``build_metric_cache`` on one small highway split with
backend=local and backend=ray at 1 and 2 workers, the same shards each time.

Generates the split once (``--scenes`` scenes, seed 0) and ``--anchors`` anchor-like plans
(``tests.sim.builders.random_plans``: a split this small has too few trajectories for k-means), then builds the cache ``--repeats`` times per setting, the settings
interleaved so that a load from other jobs on a shared machine falls on all of them alike.
Each time includes everything a user waits for: for Ray, starting the local Ray and its
workers' imports; for the local pool, spawning its processes. Checks that every cache has the
file table of the first (bit-identical labels). The last line is one JSON object: seconds and
proposals/s (best of the repeats) per setting.

    python benchmarks/bench_cache_backends.py --scenes 48 --anchors 1024 --batch-size 4
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import idol_rl  # noqa: F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from idol_rl.collectors.metric_cache import META, build_metric_cache  # noqa: E402
from idol_rl.data.distributed import Backend  # noqa: E402
from idol_rl.worlds.highway import generate_dataset  # noqa: E402
from tests.sim.builders import random_plans  # noqa: E402

SETTINGS = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=48)
    p.add_argument("--anchors", type=int, default=1024)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--root", default=None, help="folder for the split and the caches (default: a temporary one)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    root = Path(args.root or tempfile.mkdtemp(prefix="bench_cache_"))
    ds = root / "ds"
    if not ds.exists():
        generate_dataset(ds, args.scenes, seed=0, workers=2, progress=False)
    anchor_file = root / f"anchors_k{args.anchors}.pt"
    if not anchor_file.exists():
        torch.save(random_plans(np.random.default_rng(0), args.anchors, 8.0), anchor_file)
    times: dict[str, list[float]] = {f"{b}_{w}": [] for b, w in SETTINGS}
    tables = set()
    for r in range(args.repeats):
        for name, workers in SETTINGS:
            start = time.perf_counter()
            out = build_metric_cache(ds, anchor_file, batch_size=args.batch_size, out=root / f"cache_{name}_{workers}_{r}",
                                     backend=Backend(name, workers=workers), threads=1)
            times[f"{name}_{workers}"].append(time.perf_counter() - start)
            tables.add(json.dumps(json.loads((out / META).read_text())["files"], sort_keys=True))
    if len(tables) != 1:
        raise SystemExit("the caches differ between backends")
    proposals = args.scenes * args.anchors
    result = {key: {"seconds": min(t), "proposals_per_s": proposals / min(t), "all_seconds": t} for key, t in times.items()}
    print(f"{args.scenes} scenes x {args.anchors} anchors, batch_size {args.batch_size} (shards of that many scenes), "
          f"best of {args.repeats}; identical caches: yes")
    print("| backend | workers | seconds | proposals/s | scenes/s |\n|---|---:|---:|---:|---:|")
    for (name, workers), row in zip(SETTINGS, result.values(), strict=True):
        print(f"| {name} | {workers} | {row['seconds']:.1f} | {row['proposals_per_s']:.0f} | "
              f"{args.scenes / row['seconds']:.2f} |")
    print(json.dumps({"scenes": args.scenes, "anchors": args.anchors, "batch_size": args.batch_size, **result}))
    return result


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
