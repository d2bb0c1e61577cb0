"""Scene generation speed of the embedded highway world.

Prints scenes per second per worker for each family (in-process, one core) and the rate of
a full `generate_dataset` run with several workers; the last line is one JSON object.

    .venv/bin/python benchmarks/bench_world.py --per-family 5 --dataset 40 --workers 2
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from idol_rl.data.keys import Family, Split
from idol_rl.worlds.highway import generate_dataset, generate_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-family", type=int, default=5, help="scenes per family, one process")
    parser.add_argument("--dataset", type=int, default=40, help="scenes in the multi-worker dataset run (0 to skip)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    generate_scene(0)  # warm imports and caches
    per_family = {}
    total_t, total_n = 0.0, 0
    for fam in Family:
        start = time.perf_counter()
        for i in range(args.per_family):
            generate_scene(i, Split.TRAIN, seed=123, families=[fam])
        dt = time.perf_counter() - start
        per_family[fam.name.lower()] = args.per_family / dt
        total_t += dt
        total_n += args.per_family
        print(f"{fam.name.lower():15s} {args.per_family / dt:6.2f} scenes/s per worker")
    result = {"scenes_per_s_per_worker": total_n / total_t, "per_family": per_family}
    print(f"{'all families':15s} {result['scenes_per_s_per_worker']:6.2f} scenes/s per worker")
    if args.dataset:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            generate_dataset(Path(tmp) / "ds", args.dataset, workers=args.workers, progress=False)
            dt = time.perf_counter() - start
        result.update(dataset_scenes=args.dataset, dataset_workers=args.workers, dataset_scenes_per_s=args.dataset / dt,
                      dataset_scenes_per_s_per_worker=args.dataset / dt / args.workers)
        print(f"generate_dataset: {args.dataset} scenes with {args.workers} workers in {dt:.1f} s "
              f"({args.dataset / dt:.2f} scenes/s, {args.dataset / dt / args.workers:.2f} per worker, start-up included)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
