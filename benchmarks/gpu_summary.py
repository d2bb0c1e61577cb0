"""The summary of benchmarks/gpu.sh: the figures of its steps' JSON files (OUT/NAME.json) in
one block, with the navtrain-sized metric cache (100k scenes x 8,192 anchors) extrapolated from
the scorer's rate at K = 8,192 (PDM-Closed included), on the GPU and on one CPU thread.

    python benchmarks/gpu_summary.py OUT WALL_SECONDS
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

NAVTRAIN_SCENES, VOCABULARY = 100_000, 8192


def summary(r: dict, wall: int) -> list[str]:
    """The lines of the summary from the steps' results ``r`` (step name -> its JSON)."""
    proposals = NAVTRAIN_SCENES * VOCABULARY
    lines = [f"== idol-rl GPU figures ({r['planner']['gpu']})"]
    for k in (256, VOCABULARY):
        gpu, cpu = r[f"scorer_cuda_k{k}"], r[f"scorer_cpu_k{k}"]
        lines.append(f"scorer K = {k:>5}: {gpu['proposals_per_s']:>12,.0f} proposals/s on {gpu['device']} "
                     f"({gpu['proposals_per_s_with_pdm_closed']:,.0f} with PDM-Closed), {cpu['proposals_per_s']:,.0f} on "
                     f"{cpu['threads']} CPU thread(s): x{gpu['proposals_per_s'] / cpu['proposals_per_s']:.1f}")
    for name, step in (("GPU", "scorer_cuda_k8192"), ("CPU thread", "scorer_cpu_k8192")):
        hours = proposals / r[step]["proposals_per_s_with_pdm_closed"] / 3600
        lines.append(f"navtrain metric cache ({NAVTRAIN_SCENES:,} scenes x {VOCABULARY:,} anchors = {proposals / 1e9:.2f} G "
                     f"proposals) on one {name}: {hours:,.1f} h ({hours / 24:.2f} days), extrapolated from K = {VOCABULARY:,} "
                     f"with PDM-Closed")
    p = r["planner"]
    lines.append(f"idol_paper batch-1: {p['idol_paper_gpu_fps_b1']:.2f} FPS float32, {p['idol_paper_gpu_fps_b1_bf16']:.2f} FPS bf16 "
                 f"autocast (paper: {p['paper_fps_b1_rtx3090']} FPS on an RTX 3090); batch 8: "
                 f"{p['idol_paper_gpu_throughput_b8_scenes_per_s']:.1f} scenes/s")
    lines.append(f"idol_paper training: {p['idol_paper_gpu_train_samples_per_s']:.2f} samples/s (batch {p['idol_paper_gpu_train_batch']}, "
                 f"synthetic inputs, forward + backward + AdamW), peak memory {p['idol_paper_gpu_train_peak_memory_gib']:.1f} GiB")
    t = r["training"]["throughput"][0]
    lines.append(f"idol_small fine-tuning loop, learner on {t['device']}: {t['scenes_per_s']:.1f} scenes/s end to end, "
                 f"{t['learner_scenes_per_s']:.1f} in the learner (scoring, on the CPU, {100 * t['fraction_scoring']:.0f} % of the time)")
    lines.append(f"gpu.sh: {wall} s in all" + (" (over the 5-minute budget)" if wall > 300 else ""))
    return lines


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out, wall = Path(argv[0]), int(argv[1])
    r = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}
    print("\n" + "\n".join(summary(r, wall)))
    print(f"JSON of each step in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
