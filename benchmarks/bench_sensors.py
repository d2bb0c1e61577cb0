"""Render speed of the sensors and of the batched ego-box stamper.

Renders the front camera, the LiDAR histogram and the BEV targets (current + U future maps)
of a few generated scenes at the paper's sizes (or the CPU model's with --small), in one
process, and times stamp_ego for [B, K, U] candidate poses; the last line is one JSON object.

    .venv/bin/python benchmarks/bench_sensors.py --scenes 4
"""

from __future__ import annotations

import argparse
import json
import os
import time

import idol_rl  # noqa: F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch

from idol_rl.sensors import BEVConfig, CameraConfig, LidarConfig, SensorConfig, render_features, stamp_ego
from idol_rl.sensors.bev import bev_targets, future_steps
from idol_rl.worlds.highway import generate_scene

SMALL = SensorConfig(camera=CameraConfig(size=(32, 128), map_resolution_m=0.25), lidar=LidarConfig(pixels_per_m=1.0),
                     bev=BEVConfig(resolution_m=1.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="generated scenes to render (one of each family first)")
    parser.add_argument("--small", action="store_true", help="model/idol_small sizes instead of the paper's")
    parser.add_argument("--batch", type=int, default=16, help="B of the stamp_ego timing")
    parser.add_argument("--candidates", type=int, default=16, help="K of the stamp_ego timing")
    args = parser.parse_args()
    cfg = SMALL if args.small else SensorConfig()

    from idol_rl.data.keys import Family

    fams = list(Family)
    scenes = [generate_scene(i, seed=21, families=[fams[i % len(fams)]]) for i in range(args.scenes)]
    render_features(scenes[0], cfg)  # warm caches and lazy imports
    timings: dict[str, float] = {}
    for s in scenes:
        render_features(s, cfg, timings)
    rates = {k: args.scenes / v for k, v in timings.items()}
    for k, v in rates.items():
        print(f"{k:7s} {v:7.2f} renders/s  ({1000 / v:7.1f} ms per scene)")

    layers = bev_targets(scenes[0], cfg.bev)["bev_scene_future"]  # [U, H, W]
    u = layers.shape[0]
    plan_idx, _ = future_steps(cfg.bev.future_steps)
    gen = torch.Generator().manual_seed(0)
    b, k = args.batch, args.candidates
    traj = torch.rand(b, k, 8, 3, generator=gen) * torch.tensor([30.0, 10.0, 0.5]) - torch.tensor([0.0, 5.0, 0.25])
    batch_layers = layers.expand(b, 1, u, *layers.shape[-2:]).clone()  # [B, 1, U, H, W]
    stamp_ego(batch_layers, traj[:, :, plan_idx], cfg.bev)
    start = time.perf_counter()
    reps = 5
    for _ in range(reps):
        stamp_ego(batch_layers, traj[:, :, plan_idx], cfg.bev)  # [B, K, U, H, W]
    stamp_s = (time.perf_counter() - start) / reps
    start = time.perf_counter()
    for _ in range(reps):
        batch_layers.expand(b, k, u, *layers.shape[-2:]).clone()
    copy_s = (time.perf_counter() - start) / reps
    print(f"stamp_ego [B={b}, K={k}, U={u}] on {tuple(layers.shape[-2:])}: {stamp_s * 1000:.1f} ms "
          f"(of which {copy_s * 1000:.1f} ms copying the output)")
    load = os.getloadavg()[0]
    print(f"load average {load:.2f} on {os.cpu_count()} cores (the machine may be shared: rates scale with it)")
    result = {
        "sizes": "small" if args.small else "paper", "load_average_1min": load,
        "camera_size": list(cfg.camera.size), "lidar_size": list(cfg.lidar.size), "bev_size": list(cfg.bev.size),
        "scenes": args.scenes, "threads": torch.get_num_threads(),
        "renders_per_s": rates,
        "stamp_ego_ms": stamp_s * 1000, "stamp_ego_copy_ms": copy_s * 1000, "stamp_ego_shape": [b, k, u, *layers.shape[-2:]],
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
