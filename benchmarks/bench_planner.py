"""Planner speed and size: parameters per step for idol_paper and idol_small, CPU latency
(batch 1) and throughput (batch 8) of idol_small, one training step (forward + backward,
batch 8) of idol_small, and the same for idol_paper on a GPU when CUDA is available
(``--paper-cpu`` also times one idol_paper forward on the CPU). ``--device cuda`` (or
``cuda:N``) gives the GPU figures only and fails, naming the flag, without CUDA;
``--device cpu`` the CPU ones only.

    .venv/bin/python benchmarks/bench_planner.py [--threads 2] [--repeats 10] [--paper-cpu] [--device cuda]

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import idol_rl  # noqa: F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from idol_rl.device import resolve_device  # noqa: E402
from idol_rl.modules import IDOLPlanner, load_model_config  # noqa: E402
from tests.modules.helpers import arc_anchors, loss_outputs, make_obs  # noqa: E402

PAPER_PARAMETERS = 69.36e6
PAPER_FPS_RTX3090 = 17.65


def build(name: str, device: str, overrides: list[str] | None = None) -> IDOLPlanner:
    cfg = load_model_config(name, overrides)
    torch.manual_seed(0)
    return IDOLPlanner.from_config(cfg, anchors=arc_anchors(cfg.num_anchors)).to(device)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_forward(planner: IDOLPlanner, batch: int, device: str, repeats: int, warmup: int, amp: bool = False) -> float:
    """Median seconds of one eval forward (no grad) at ``batch``."""
    planner.eval()
    td = make_obs(planner.config, batch).to(device)
    times = []
    with torch.no_grad(), torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
        for i in range(warmup + repeats):
            _sync(device)
            t = time.perf_counter()
            planner(td.clone())
            _sync(device)
            if i >= warmup:
                times.append(time.perf_counter() - t)
    return statistics.median(times)


def time_train_step(planner: IDOLPlanner, batch: int, device: str, repeats: int, warmup: int) -> tuple[float, float]:
    """Median wall seconds and median process CPU seconds of forward + backward + AdamW
    step on the loss outputs at ``batch``. On a shared machine the CPU seconds are the
    figure that does not depend on what else runs (with one thread they are the wall
    time the step would take alone)."""
    planner.train()
    opt = torch.optim.AdamW(planner.parameters(), lr=2e-4, weight_decay=1e-4)
    td = make_obs(planner.config, batch).to(device)
    times, cpu = [], []
    for i in range(warmup + repeats):
        _sync(device)
        t, c = time.perf_counter(), time.process_time()
        out = planner(td.clone())
        loss = sum(x.float().square().mean() for x in loss_outputs(planner, out))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    return statistics.median(times), statistics.median(cpu)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (torch.set_num_threads)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--no-gpu", action="store_true", help="skip the GPU figures even when CUDA is available")
    parser.add_argument("--paper-cpu", action="store_true", help="also time one idol_paper batch-1 forward on the CPU")
    parser.add_argument("--device", default=None, help="cpu: the CPU figures only; cuda / cuda:N: the GPU figures only, on that "
                                                       "GPU (default: the CPU figures, then the GPU ones when CUDA is available)")
    parser.add_argument("--train-batch", type=int, default=4, help="batch of the idol_paper GPU training step")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        only = None if args.device is None else resolve_device(args.device, key="--device")
    except ValueError as err:
        parser.error(str(err))  # exit status 2, the message naming the flag
    result: dict = {"threads": args.threads, "torch": torch.__version__}

    for name in ("idol_paper", "idol_small"):
        counts = build(name, "cpu").parameter_counts()
        result[f"{name}_parameters"] = counts
        print(f"{name} parameters per step:")
        for part, n in counts.items():
            print(f"  {part:<15} {n:>12,d}  ({n / 1e6:.3f} M)")
    total = result["idol_paper_parameters"]["total"]
    result["idol_paper_vs_paper_69.36M"] = round(total / PAPER_PARAMETERS - 1, 4)
    print(f"idol_paper total {total / 1e6:.2f} M vs paper {PAPER_PARAMETERS / 1e6:.2f} M "
          f"({100 * result['idol_paper_vs_paper_69.36M']:+.1f} %)")

    if only is None or only.type == "cpu":
        cpu_figures(args, result)
    gpu = only if only is not None else (torch.device("cuda") if torch.cuda.is_available() and not args.no_gpu else None)
    if gpu is not None and gpu.type == "cuda":
        gpu_figures(args, result, str(gpu))
    else:
        result["gpu"] = None
        print("no CUDA device: idol_paper GPU figures skipped")
    print(json.dumps(result))
    return result


def cpu_figures(args, result: dict) -> None:
    small = build("idol_small", "cpu")
    lat = time_forward(small, 1, "cpu", args.repeats, args.warmup)
    b8 = time_forward(small, 8, "cpu", args.repeats, args.warmup)
    step, step_cpu = time_train_step(small, 8, "cpu", args.repeats, args.warmup)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    result.update(idol_small_cpu_latency_b1_ms=round(1e3 * lat, 2), idol_small_cpu_throughput_b8_scenes_per_s=round(8 / b8, 1),
                  idol_small_cpu_train_step_b8_s=round(step, 3), idol_small_cpu_train_step_b8_cpu_s=round(step_cpu, 3),
                  load_average_1min=load)
    print(f"idol_small CPU ({args.threads} threads, load average {load}): batch-1 latency {1e3 * lat:.1f} ms, batch-8 "
          f"throughput {8 / b8:.1f} scenes/s, training step (batch 8) {step:.3f} s wall, {step_cpu:.3f} CPU-s")
    # reference, same run: the reward heads reading the 8 planned poses instead of the tracked path
    plain = build("idol_small", "cpu", ["reward.path_tracking=false"])
    plain_step, _ = time_train_step(plain, 8, "cpu", args.repeats, args.warmup)
    result.update(idol_small_untracked_train_step_b8_s=round(plain_step, 3), path_tracking_step_ratio=round(step / plain_step, 3))
    print(f"  reference without reward.path_tracking: training step {plain_step:.3f} s; path tracking costs x{step / plain_step:.2f}")
    del plain

    if args.paper_cpu:
        paper = build("idol_paper", "cpu")
        lat = time_forward(paper, 1, "cpu", 1, 1)
        result["idol_paper_cpu_latency_b1_s"] = round(lat, 2)
        print(f"idol_paper CPU ({args.threads} threads): batch-1 forward {lat:.2f} s")
        del paper


def gpu_figures(args, result: dict, device: str) -> None:
    """idol_paper on ``device``: batch-1 latency (FPS, float32 and bf16 autocast), batch-8
    throughput, one training step at ``--train-batch`` (samples per second) and its peak memory."""
    result["gpu"] = torch.cuda.get_device_name(torch.device(device))
    result["gpu_device"] = device
    paper = build("idol_paper", device)
    lat = time_forward(paper, 1, device, args.repeats, args.warmup)
    lat_bf16 = time_forward(paper, 1, device, args.repeats, args.warmup, amp=True)
    b8 = time_forward(paper, 8, device, args.repeats, args.warmup)
    torch.cuda.reset_peak_memory_stats(device)
    tb = int(args.train_batch)
    step, _ = time_train_step(paper, tb, device, args.repeats, args.warmup)
    peak = torch.cuda.max_memory_allocated(device) / 2**30
    result.update(idol_paper_gpu_latency_b1_ms=round(1e3 * lat, 2), idol_paper_gpu_fps_b1=round(1 / lat, 2),
                  idol_paper_gpu_latency_b1_bf16_ms=round(1e3 * lat_bf16, 2), idol_paper_gpu_fps_b1_bf16=round(1 / lat_bf16, 2),
                  idol_paper_gpu_throughput_b8_scenes_per_s=round(8 / b8, 1), idol_paper_gpu_train_batch=tb,
                  idol_paper_gpu_train_step_s=round(step, 3), idol_paper_gpu_train_samples_per_s=round(tb / step, 2),
                  idol_paper_gpu_train_peak_memory_gib=round(peak, 2), paper_fps_b1_rtx3090=PAPER_FPS_RTX3090)
    print(f"idol_paper on {result['gpu']}: batch-1 latency {1e3 * lat:.1f} ms ({1 / lat:.2f} FPS; paper "
          f"{PAPER_FPS_RTX3090} FPS on an RTX 3090), bf16 autocast {1e3 * lat_bf16:.1f} ms ({1 / lat_bf16:.2f} FPS), batch-8 "
          f"throughput {8 / b8:.1f} scenes/s, training step (batch {tb}) {step:.3f} s = {tb / step:.2f} samples/s, "
          f"peak memory {peak:.2f} GiB")


if __name__ == "__main__":
    main()
