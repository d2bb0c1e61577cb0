"""Scores before and after the NAVSIM round trip: highway scenes (``--per-family`` of every
family) -> idol-rl export -> the NAVSIM world's reader; five plans per scene (expert,
constant velocity, a left drift, a stop, the expert stretched by 20 %) scored by PDMScorer v1
and v2 on both. Prints per-scene differences, the sub-metrics that moved, the same with the
read-back route put into the original scenes (the share of the difference the derived route
explains), and the route length ahead of the ego. The last line is one JSON object.

    .venv/bin/python benchmarks/bench_navsim_round_trip.py --per-family 2
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from idol_rl.data.keys import Family, Split
from idol_rl.sim import PDMScorer
from idol_rl.worlds.highway import generate_scene
from idol_rl.worlds.navsim import SceneFilter, Sizes, export_scenes, iter_scenes

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.worlds.navsim.plans import round_trip_plans  # noqa: E402


def route_ahead(route) -> float:
    p = route["centerline"][route["valid"]].double().numpy()
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    return float(arc[-1] - arc[np.argmin(np.linalg.norm(p, axis=1))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-family", type=int, default=2)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    names = [f.name.lower() for f in Family for _ in range(args.per_family)]
    a = torch.stack([generate_scene(i, Split.TRAIN, seed=args.seed, families=[f]) for f in Family for i in range(args.per_family)])
    a["meta", "scene_id"] = torch.arange(len(a))
    with tempfile.TemporaryDirectory() as tmp:
        export_scenes(a, Path(tmp) / "export")
        b = torch.stack([td for _, td in iter_scenes(Path(tmp) / "export", Path(tmp) / "export" / "maps", "train",
                                                      SceneFilter(), Sizes())])
    swapped = a.clone()
    swapped["world", "route"] = b["world", "route"].clone()
    result = {"scenes": len(a), "families": names}
    for version in ("v1", "v2"):
        scorer = PDMScorer(version)
        key = scorer.aggregate_key
        p = round_trip_plans(a)
        ra, rb, rs = scorer(a, p), scorer(b, p), scorer(swapped, p)
        diff = (ra[key] - rb[key]).abs()
        moved = {m: [round(float(x), 4) for x in (ra[m] - rb[m]).abs().amax(1)] for m in scorer.metric_keys
                 if float((ra[m] - rb[m]).abs().max()) > 1e-6}
        result[version] = {"max_abs_diff_per_scene": [round(float(x), 4) for x in diff.amax(1)],
                           "mean_abs_diff": round(float(diff.mean()), 5), "mean_original": round(float(ra[key].mean()), 4),
                           "mean_read_back": round(float(rb[key].mean()), 4), "moved_sub_metrics": moved,
                           "max_abs_diff_with_read_back_route": round(float((rs[key] - rb[key]).abs().max()), 6)}
        print(f"{version} {key}: mean |diff| {result[version]['mean_abs_diff']}, per scene max "
              f"{result[version]['max_abs_diff_per_scene']}; moved: {moved}; with the read-back route in the originals: "
              f"{result[version]['max_abs_diff_with_read_back_route']}")
    result["route_ahead_m"] = {"original": [round(route_ahead(a[i]["world", "route"])) for i in range(len(a))],
                               "read_back": [round(route_ahead(b[i]["world", "route"])) for i in range(len(a))]}
    print(f"families {names}\nroute ahead (m): {result['route_ahead_m']}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
