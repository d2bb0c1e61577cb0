"""Scorer speed: the batched PDMScorer against the per-trajectory shapely reference.

Scores the same batch (B scenes x K anchor-like proposals, up to 32 objects per scene) with
``idol_rl.sim.PDMScorer`` and with ``tests.sim.reference.score_reference`` (on a subset:
it is slow), prints proposals per second for each and their ratio; for v2 also the batched
scorer against reactive traffic (``traffic="reactive"``: one IDM rollout per proposal). The
last line is one JSON object with the keys ``proposals_per_s``, ``reference_per_s``, ``ratio``
and (v2) ``reactive_per_s``.

    python benchmarks/bench_scorer.py --version v1 --scenes 8 --anchors 256 --world highway
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import idol_rl  # noqa: F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from idol_rl.device import resolve_device  # noqa: E402
from idol_rl.sim import PDMScorer  # noqa: E402
from tests.sim.builders import random_plans, random_scene, stack_scenes  # noqa: E402


def make_scenes(world: str, n: int, seed: int):
    if world == "highway":
        from idol_rl.worlds.highway import generate_scenes

        scenes, _ = generate_scenes(n, seed=seed)
        return scenes
    rng = np.random.default_rng(seed)
    return stack_scenes([random_scene(rng, i) for i in range(n)])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--version", default="v1", choices=["v1", "v2"])
    p.add_argument("--world", default="highway", choices=["highway", "hand"])
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--anchors", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--reactive-repeats", type=int, default=2, help="v2: timed calls with traffic='reactive' (0: skip)")
    p.add_argument("--reference", type=int, default=48, help="proposals scored by the reference (0: skip it)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--device", default="cpu", help="auto | cpu | cuda | cuda:N (idol_rl.device.resolve_device)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    scenes = make_scenes(args.world, args.scenes, args.seed)
    rng = np.random.default_rng(args.seed)
    anchors = random_plans(rng, args.anchors, 8.0)  # one vocabulary for every scene
    plans = anchors[None].expand(args.scenes, -1, -1, -1).contiguous()
    scorer = PDMScorer(args.version)
    try:
        device = resolve_device(args.device, key="--device")
    except ValueError as err:
        p.error(str(err))  # exit status 2, the message naming the flag
    scenes_d, plans_d = scenes.to(device), plans.to(device)
    objects = int(scenes["world", "objects", "valid"][:, :, 15].sum(1).max())

    t0 = time.perf_counter()
    pdm = scorer.pdm_closed_states(scenes_d)  # [B, 41, 3]: NAVSIM's EP normaliser
    pdm_s = time.perf_counter() - t0
    scorer(scenes_d, plans_d[:, :8], pdm_closed=pdm)  # warm-up (operator caches)
    times = []
    for _ in range(args.repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = scorer(scenes_d, plans_d, pdm_closed=pdm)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    n = args.scenes * args.anchors
    best = min(times)
    rate = n / best
    end_to_end = n / (best + pdm_s)
    reactive_times = []
    if args.version == "v2" and args.reactive_repeats > 0:
        reactive = PDMScorer("v2", traffic="reactive")
        reactive(scenes_d, plans_d[:, :8], pdm_closed=pdm)  # warm-up
        for _ in range(args.reactive_repeats):
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            reactive(scenes_d, plans_d, pdm_closed=pdm)
            if device.type == "cuda":
                torch.cuda.synchronize()
            reactive_times.append(time.perf_counter() - t0)

    from tests.sim.reference import score_reference, score_reference_human_filtered

    pairs = [(i % args.scenes, (i * 7919) % args.anchors) for i in range(args.reference)]
    scenes_cpu, pdm_cpu = scenes, pdm.cpu()
    t0 = time.perf_counter()
    if scorer.human_filter:  # v2: NAVSIM's default, as the scorer's
        ref_out = [score_reference_human_filtered(scenes_cpu[b], plans[b, k], pdm_cpu[b]) for b, k in pairs]
    else:
        ref_out = [score_reference(scenes_cpu[b], plans[b, k], pdm_cpu[b], args.version) for b, k in pairs]
    ref_s = time.perf_counter() - t0
    ref_rate = len(pairs) / ref_s if pairs else float("nan")
    agg = scorer.aggregate_key
    same = sum(abs(float(r[agg]) - float(out[agg][b, k])) < 1e-3 for r, (b, k) in zip(ref_out, pairs, strict=True))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"world={args.world} version={args.version} scenes={args.scenes} anchors={args.anchors} max objects={objects} "
          f"device={device} threads={torch.get_num_threads()} human_filter={scorer.human_filter} load average={load:.2f}")
    print(f"batched scorer : {rate:10.1f} proposals/s  (best of {args.repeats}: {best:.3f} s for {n}; runs {[round(t, 3) for t in times]})")
    print(f"  + PDM-Closed : {end_to_end:10.1f} proposals/s  (PDM-Closed {pdm_s:.3f} s for {args.scenes} scenes x 15 proposals)")
    if reactive_times:
        print(f"reactive       : {n / min(reactive_times):10.1f} proposals/s  (traffic='reactive', best of {len(reactive_times)}: "
              f"{min(reactive_times):.3f} s for {n}; runs {[round(t, 3) for t in reactive_times]})")
    print(f"reference      : {ref_rate:10.1f} proposals/s  ({len(pairs)} proposals in {ref_s:.2f} s; {same}/{len(pairs)} agree on {agg})")
    print(f"ratio          : {rate / ref_rate:10.1f} x")
    result = {"proposals_per_s": round(rate, 1), "reference_per_s": round(ref_rate, 2), "ratio": round(rate / ref_rate, 1),
              "proposals_per_s_with_pdm_closed": round(end_to_end, 1), "device": str(device), "threads": torch.get_num_threads(),
              "scenes": args.scenes, "anchors": args.anchors}
    if reactive_times:
        result["reactive_per_s"] = round(n / min(reactive_times), 1)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
