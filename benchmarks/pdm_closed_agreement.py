"""PDM-Closed's proposals: the batched ``idol_rl.sim.pdm_closed_proposals`` against the shapely
transcription of NAVSIM's generator (``tests/sim/reference/pdm_closed.py``) on a dataset.

For each selected scene, the largest position difference (m) over its 15 proposals and 41
states; prints the scenes that differ by more than ``--tol`` and a summary (scenes, max,
median). ``--select red`` keeps the scenes with a valid on-route light red at some 2 Hz state
(the ones PDM-Closed can stop for), ``clear`` the others, ``all`` every scene. The last line
is one JSON object with the keys ``scenes``, ``max_m``, ``median_m`` and ``over_tol``.

    python benchmarks/pdm_closed_agreement.py /work/data/highway_test_n200_s0 --select red
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import idol_rl  # noqa: F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from idol_rl.data.dataset import load_scenes  # noqa: E402
from idol_rl.sim import IDMConfig, pdm_closed_proposals  # noqa: E402
from tests.sim.reference.pdm_closed import pdm_closed_proposals_reference  # noqa: E402


def red_on_route(scenes) -> torch.Tensor:
    """[B] the scenes with a valid on-route light red at some 2 Hz state."""
    lights = scenes["world", "lights"]
    return (lights["valid"] & lights["on_route"] & lights["red"].any(-1)).any(-1)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--select", default="red", choices=["red", "clear", "all"])
    p.add_argument("--logged-future", action="store_true", help="IDMConfig(leads_from_logged_future=True) on both sides")
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--chunk", type=int, default=16)
    args = p.parse_args(argv)
    scenes = load_scenes(args.dataset)
    red = red_on_route(scenes)
    keep = {"red": red, "clear": ~red, "all": torch.ones_like(red)}[args.select]
    index = keep.nonzero()[:, 0].tolist()
    cfg = IDMConfig(leads_from_logged_future=args.logged_future)
    worst = []
    for start in range(0, len(index), args.chunk):
        part = index[start:start + args.chunk]
        batch = scenes[torch.tensor(part)]
        fast = pdm_closed_proposals(batch, cfg).numpy()  # [b, 15, 41, 3]
        for j, i in enumerate(part):
            ref = pdm_closed_proposals_reference(batch[j], logged_future=args.logged_future)
            d = float(np.linalg.norm(fast[j, ..., :2] - ref[..., :2], axis=-1).max())
            worst.append(d)
            if d > args.tol:
                print(f"scene {i}: max position difference {d:.3g} m")
    worst_arr = np.asarray(worst)
    out = {"scenes": len(worst), "max_m": float(worst_arr.max()) if worst else 0.0,
           "median_m": float(np.median(worst_arr)) if worst else 0.0, "over_tol": int((worst_arr > args.tol).sum())}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
