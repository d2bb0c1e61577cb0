"""Reactive traffic speed: NAVSIM v2's IDM agents rolled out for every proposal.

Generates B highway-world scenes, tracks P random plans per scene with the scorer's tracker
(``PDMScorer.simulate``) and times ``idol_rl.sim.reactive_traffic`` on the [B, P] simulated
ego states, printing rollouts (proposals) per second. The last line is one JSON object with
the keys ``rollouts_per_s``, ``seconds`` and ``idm_agents``.

    python benchmarks/bench_traffic.py --scenes 8 --proposals 16 --threads 1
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

from idol_rl.sim import PDMScorer, ReactiveTrafficConfig, reactive_traffic  # noqa: E402
from tests.sim.builders import random_plans  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--proposals", type=int, default=16)
    p.add_argument("--max-objects", type=int, default=20, help="objects kept per scene (nearest first)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from idol_rl.worlds.highway import generate_scenes

    scenes, _ = generate_scenes(args.scenes, seed=args.seed)
    # Keep the nearest objects (the world exports them nearest first, padded to 32).
    scenes = scenes.clone()
    obj = scenes["world", "objects"]
    for key in obj.keys():
        obj[key] = obj[key][:, : args.max_objects]
    rng = np.random.default_rng(args.seed)
    plans = random_plans(rng, args.proposals, 10.0)[None].expand(args.scenes, -1, -1, -1).contiguous()
    states = PDMScorer("v2").simulate(scenes, plans)  # [B, P, 41, 11]
    device = torch.device(args.device)
    scenes_d, states_d = scenes.to(device), states.to(device)
    cfg = ReactiveTrafficConfig()
    out = reactive_traffic(scenes_d, states_d, cfg)  # warm-up
    times = []
    for _ in range(args.repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = reactive_traffic(scenes_d, states_d, cfg)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    best = min(times)
    n = args.scenes * args.proposals
    m = int(scenes["world", "objects", "pose"].shape[1])
    idm = int(out["idm"][:, 0, :, 1].sum())
    vehicles = int(((scenes["world", "objects", "class"] == 0) & scenes["world", "objects", "valid"][:, :, 15]).sum())
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"scenes={args.scenes} proposals={args.proposals} objects={m} vehicles at t=0={vehicles} IDM agents={idm} "
          f"device={device} threads={torch.get_num_threads()} load average={load:.2f}")
    print(f"reactive traffic: {n / best:8.1f} rollouts/s  (best of {args.repeats}: {best:.3f} s for {n}; runs {[round(t, 3) for t in times]})")
    result = {"rollouts_per_s": round(n / best, 1), "seconds": round(best, 4), "idm_agents": idm}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
