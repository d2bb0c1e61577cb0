"""Speed of the reference scorer: ``python -m tests.sim.reference.bench [n_scenes] [k]``.

Scores ``k`` random proposals on each of ``n_scenes`` random three-lane scenes with 32
objects (v1 and v2) and prints proposals per second; the last line is one JSON object.
Each call of ``score_reference`` scores the proposal and PDM-Closed (two tracked plans).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from idol_rl.data import keys
from tests.sim.reference import score_reference
from tests.sim.reference.scenes import (
    Area,
    Light,
    box,
    constant_speed_plan,
    make_scene,
    moving_object,
    static_object,
    straight_lane,
)


def random_scene(rng: np.random.Generator, n_objects: int = 32):
    lanes = [straight_lane(-3.5, lane_id=0), straight_lane(0.0, lane_id=1), straight_lane(3.5, lane_id=2)]
    lanes.append(straight_lane(7.0, lane_id=3, reverse=True, on_route=False))
    objects = []
    for _ in range(n_objects):
        if rng.random() < 0.15:
            objects.append(static_object(rng.uniform(-20, 80), rng.uniform(-5, 8.5)))
        else:
            lane_y = rng.choice([-3.5, 0.0, 3.5, 7.0])
            heading = np.pi if lane_y == 7.0 else 0.0
            objects.append(moving_object(rng.uniform(-40, 90), lane_y + rng.normal(0, 0.3), heading + rng.normal(0, 0.05), rng.uniform(0, 15)))
    areas = [Area(box(40, -5.25, 55, 8.75), keys.AreaKind.INTERSECTION)] if rng.random() < 0.5 else []
    lights = [Light(box(38, -1.75, 40, 1.75), red=list(rng.random(keys.NUM_LIGHT_STEPS) < 0.5))] if rng.random() < 0.5 else []
    speed = rng.uniform(0, 15)
    return make_scene(lanes=lanes, objects=objects, areas=areas, lights=lights, ego_speed=speed), speed


def random_plan(rng: np.random.Generator, speed: float) -> np.ndarray:
    t = np.arange(1, 9) * 0.5
    v = max(0.0, speed + rng.normal(0, 3))
    accel = rng.normal(0, 1.5)
    kappa = rng.normal(0, 0.02)
    s = np.maximum(v * t + 0.5 * accel * t**2, 0.0)
    heading = kappa * s
    x = np.cumsum(np.diff(np.concatenate([[0.0], s])) * np.cos(heading))
    y = np.cumsum(np.diff(np.concatenate([[0.0], s])) * np.sin(heading))
    return np.stack([x, y, heading], axis=-1) + rng.normal(0, 0.1, (8, 3)) * [1, 1, 0.1]


def main(n_scenes: int = 10, k: int = 10) -> dict:
    rng = np.random.default_rng(0)
    result = {}
    for version in ("v1", "v2"):
        n, elapsed = 0, 0.0
        for _ in range(n_scenes):
            scene, speed = random_scene(rng)
            pdm = constant_speed_plan(speed)
            for _ in range(k):
                plan = random_plan(rng, speed)
                start = time.perf_counter()
                out = score_reference(scene, plan, pdm, version)
                elapsed += time.perf_counter() - start
                n += 1
                assert all(0.0 <= v <= 1.0 for v in out.values())
        result[f"reference_per_s_{version}"] = n / elapsed
        print(f"{version}: {n} proposals in {elapsed:.2f} s = {n / elapsed:.1f} proposals/s ({1e3 * elapsed / n:.1f} ms each)")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
