"""Step rates of the gymnasium environments (one process).

Drive-v0: reset (scene from a dataset, sensors rendered) + one scored step; the
closed loop: steps of 0.5 s (tracking, a 5 s look-ahead of the reactive world, scoring,
rendering). The last line is one JSON object.

    .venv/bin/python benchmarks/bench_envs.py --episodes 10 --sensors small
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from idol_rl.data.keys import Split
from idol_rl.envs import DriveClosedLoopEnv, DriveEnv
from idol_rl.sensors import CameraConfig, LidarConfig, SensorConfig
from idol_rl.worlds.highway import generate_dataset


def cv_plan(obs) -> np.ndarray:
    v = float(obs["ego_status"][4])
    return np.stack([np.arange(1, 9) * 0.5 * v, np.zeros(8), np.zeros(8)], 1).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--closed-loop-steps", type=int, default=8)
    parser.add_argument("--sensors", choices=["paper", "small"], default="small")
    args = parser.parse_args()
    sensors = SensorConfig() if args.sensors == "paper" else SensorConfig(
        lidar=LidarConfig(pixels_per_m=1.0), camera=CameraConfig(size=(64, 192)))
    result = {"sensors": args.sensors}
    with tempfile.TemporaryDirectory() as tmp:
        ds, _ = generate_dataset(Path(tmp) / "ds", args.episodes, split=Split.TEST, progress=False)
        env = DriveEnv(dataset=ds, sensors=sensors)
        t_reset = t_step = 0.0
        for i in range(args.episodes):
            t0 = time.perf_counter()
            obs, _ = env.reset(options={"scene_index": i})
            t1 = time.perf_counter()
            env.step(cv_plan(obs))
            t2 = time.perf_counter()
            t_reset, t_step = t_reset + t1 - t0, t_step + t2 - t1
        result.update(drive_resets_per_s=args.episodes / t_reset, drive_steps_per_s=args.episodes / t_step,
                      drive_episodes_per_s=args.episodes / (t_reset + t_step))
        print(f"Drive-v0: reset {args.episodes / t_reset:.2f}/s (render), step {args.episodes / t_step:.2f}/s (score)")
    env = DriveClosedLoopEnv(sensors=sensors, max_steps=args.closed_loop_steps)
    obs, _ = env.reset(seed=0)
    n, start = 0, time.perf_counter()
    while n < args.closed_loop_steps:
        obs, _, terminated, truncated, _ = env.step(cv_plan(obs))
        n += 1
        if terminated or truncated:
            obs, _ = env.reset()
    dt = time.perf_counter() - start
    result.update(closed_loop_steps_per_s=n / dt)
    print(f"DriveClosedLoop-v0: {n / dt:.2f} steps/s ({n / dt * 0.5:.2f} simulated s per s)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
