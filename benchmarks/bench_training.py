"""Training throughput and memory of idol_small on CPU, and a navtrain-sized storage dry run.

Part 1 (``--dataset DIR``, a dataset with a feature cache at idol_small sizes, e.g. the
default pretrain run's ``runs/pretrain_data/highway_train_n160_s0``): for ``--steps``
reward fine-tuning steps (the loop of idol_rl/trainers/finetune.py, PDM-Closed computed once
per scene), the time spent collecting (planner forward of the collector's copy), scoring
(PDMScorer on the K candidates) and in the learner's model step (forward, loss, backward,
AdamW), scenes per second end to end and in the learner, and the peak resident memory;
once per ``--workers`` count (0: collection in the learner's process; N: a
MultiCandidateCollector with N worker processes, whose scoring overlaps the learner step).

Part 2 (``--dry-scenes N --dry-anchors K``): lays out a replay buffer of N rows with K
candidates each (LazyMemmapStorage) and a metric cache of [N, K, 7] float32 labels
(numpy memmap) on disk, writes and samples a few thousand rows scattered over them, and
shows that the resident memory grows by far less than the storage size: the files are
memory-mapped, never loaded whole.

The last line is one JSON object with every figure.

    python benchmarks/bench_training.py --dataset runs/pretrain_data/highway_train_n160_s0 --steps 10 --workers 0,1,2
    python benchmarks/bench_training.py --dry-scenes 100000 --dry-anchors 256
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def rss_mib(kind: str = "RssAnon") -> float:
    """Resident memory (MiB) from /proc/self/status: RssAnon (process memory) or RssFile
    (pages of mapped files, page cache the kernel can drop at any time)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(kind + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"{kind} not in /proc/self/status")


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def throughput(dataset: str, steps: int, batch: int, workers: int, device: torch.device | None = None) -> dict:
    """The fine-tuning loop of idol_rl/trainers/finetune.py (collect a batch, one learner
    step, push the weights) timed phase by phase, with ``workers`` collector processes; the
    learner on ``device`` (None: the CPU), the collector on the CPU as in ``idol-rl finetune``."""
    from functools import partial

    from omegaconf import OmegaConf

    from idol_rl.collectors import MultiCandidateCollector
    from idol_rl.data import load_scenes
    from idol_rl.device import on_cpu, to_device
    from idol_rl.modules import IDOLPlanner
    from idol_rl.objectives import IDOLLoss, total_loss
    from idol_rl.sensors import load_features
    from idol_rl.trainers.common import gather, prepare_pdm_closed
    from idol_rl.trainers.finetune import make_collector
    from idol_rl.trainers.pretrain import FEATURE_KEYS, SCENE_KEYS

    root = Path(__file__).resolve().parent.parent
    scenes, features = load_scenes(dataset), load_features(dataset)
    torch.manual_seed(0)
    anchors = scenes["expert", "trajectory"][torch.randperm(scenes.shape[0])[:16]].clone()
    cfg = OmegaConf.to_container(OmegaConf.load(root / "configs/model/idol_small.yaml"))
    learner = IDOLPlanner.from_config(cfg, anchors=anchors)
    loss_cfg = OmegaConf.to_container(OmegaConf.load(root / "configs/loss/idol.yaml"))
    loss_cfg["sim"].update(candidates="candidate", match_atol=None)
    device = torch.device("cpu") if device is None else device
    learner.to(device)
    loss = IDOLLoss.from_config(loss_cfg).to(device)
    opt = torch.optim.AdamW(learner.parameters(), lr=2e-4, weight_decay=1e-4)
    t = time.perf_counter()
    pdm = prepare_pdm_closed(Path(dataset), "v1")  # once per scene (cached next to the dataset after the first run)
    pdm_s = time.perf_counter() - t
    create = partial(make_collector, Path(dataset), None, on_cpu(learner), pdm, version="v1", noise_std=0.0, batch_size=batch, seed=0)
    timed = {"collect": 0.0, "score": 0.0, "model": 0.0}
    if workers == 0:
        col = create()
        real_call = col.scorer.__call__

        def timed_score(*a, **k):
            t = time.perf_counter()
            out = real_call(*a, **k)
            timed["score"] += time.perf_counter() - t
            return out

        col.scorer = type("TimedScorer", (), {"metric_keys": col.scorer.metric_keys, "aggregate_key": col.scorer.aggregate_key,
                                              "__call__": staticmethod(timed_score)})()
    else:
        col = MultiCandidateCollector(create, num_workers=workers)
    it = iter(col)
    next(it)  # warm-up (worker start-up)
    timed.update(collect=0.0, score=0.0)
    start = time.perf_counter()
    for _ in range(steps):
        t = time.perf_counter()
        rows = next(it)
        timed["collect"] += time.perf_counter() - t
        t = time.perf_counter()
        out = learner(to_device(gather(scenes, features, rows, FEATURE_KEYS, SCENE_KEYS), device))
        total = total_loss(loss(out))
        opt.zero_grad()
        total.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        timed["model"] += time.perf_counter() - t
        col.update_policy_weights_(learner)
    wall = time.perf_counter() - start
    col.shutdown()
    res = {
        "workers": workers, "steps": steps, "batch": batch, "step_s": wall / steps, "scenes_per_s": steps * batch / wall,
        "learner_scenes_per_s": steps * batch / timed["model"], "pdm_closed_s": pdm_s,
        "fraction_model": timed["model"] / wall, "peak_rss_mib": peak_mib(), "threads": torch.get_num_threads(),
        "device": str(device),
    }
    if workers == 0:
        res.update(fraction_scoring=timed["score"] / wall, fraction_collecting_policy=(timed["collect"] - timed["score"]) / wall)
    else:  # scoring and the collector's policy run in the workers: what the learner waits for
        res.update(fraction_waiting_for_collector=timed["collect"] / wall)
    return res


def dry_run(n: int, k: int, rows: int) -> dict:
    from tensordict import TensorDict
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        before, before_file = rss_mib(), rss_mib("RssFile")
        rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=tmp + "/buffer"), batch_size=64)
        gen = torch.Generator().manual_seed(0)

        def make(b: int, start: int) -> TensorDict:
            return TensorDict({"scene_index": torch.arange(start, start + b),
                               "expert": {"trajectory": torch.randn(b, 8, 3, generator=gen)},
                               "candidates": {"trajectory": torch.randn(b, k, 8, 3, generator=gen), "score": torch.rand(b, k, generator=gen),
                                              **{m: torch.rand(b, k, generator=gen) for m in ("nc", "dac", "ep", "ttc", "comfort")}}},
                              batch_size=[b])

        rb.extend(make(1, 0))  # lays the storage out for all n rows (files on disk)
        rb._storage._len = n  # pretend it is full: sample over every row (no data copied)
        rb._writer._cursor = 0
        # scattered writes of `rows` rows
        t = time.perf_counter()
        for i in range(0, rows, 256):
            idx = torch.randint(0, n, (256,), generator=gen)
            rb._storage.set(idx, make(256, i))
        write_s = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(rows // 64):
            rb.sample()
        sample_s = time.perf_counter() - t
        labels = np.lib.format.open_memmap(tmp + "/labels.npy", mode="w+", dtype=np.float32, shape=(n, k, 7))
        picks = np.random.default_rng(0).integers(0, n, rows)
        labels[picks] = 0.5
        view = torch.from_numpy(np.load(tmp + "/labels.npy", mmap_mode="c"))
        _ = view[torch.as_tensor(picks[:256])].sum()
        after, after_file = rss_mib(), rss_mib("RssFile")
        storage_bytes = sum(f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file())
        del rb, labels, view
    return {"dry_scenes": n, "dry_anchors": k, "storage_gib": storage_bytes / 2**30, "anon_rss_growth_mib": after - before,
            "file_rss_growth_mib": after_file - before_file,
            "rows_written": rows, "write_rows_per_s": rows / write_s, "sample_rows_per_s": rows / sample_s}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default=None, help="dataset folder with an idol_small feature cache (part 1)")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--threads", type=int, default=1, help="torch threads of the learner (and of each collector worker)")
    p.add_argument("--workers", type=lambda v: [int(x) for x in v.split(",")], default=[0, 1],
                   help="collector worker counts to compare, comma-separated (0: in the learner's process)")
    p.add_argument("--dry-scenes", type=int, default=100_000)
    p.add_argument("--dry-anchors", type=int, default=256)
    p.add_argument("--dry-rows", type=int, default=4096)
    p.add_argument("--device", default="cpu", help="where the learner runs (part 1): auto | cpu | cuda | cuda:N")
    args = p.parse_args(argv)
    from idol_rl.device import resolve_device

    try:
        device = resolve_device(args.device, key="--device")
    except ValueError as err:
        p.error(str(err))  # exit status 2, the message naming the flag
    torch.set_num_threads(args.threads)
    out: dict = {}
    if args.dry_scenes > 0:
        out.update(dry_run(args.dry_scenes, args.dry_anchors, args.dry_rows))
        print(f"dry run: {out['dry_scenes']} scenes x {out['dry_anchors']} anchors = {out['storage_gib']:.2f} GiB on disk; "
              f"process memory (RssAnon) grew by {out['anon_rss_growth_mib']:.0f} MiB, mapped-file pages (RssFile, droppable) "
              f"by {out['file_rss_growth_mib']:.0f} MiB after {out['rows_written']} scattered writes and samples "
              f"({out['write_rows_per_s']:.0f} rows/s written, {out['sample_rows_per_s']:.0f} rows/s sampled)")
    if args.dataset:
        runs = []
        for w in args.workers:
            r = throughput(args.dataset, args.steps, args.batch, w, device)
            runs.append(r)
            where = (f"scoring {100 * r['fraction_scoring']:.0f} %, collector policy {100 * r['fraction_collecting_policy']:.0f} %"
                     if w == 0 else f"waiting for the {w} collector workers {100 * r['fraction_waiting_for_collector']:.0f} %")
            print(f"idol_small fine-tuning step (B={r['batch']}, learner on {r['device']}, {r['threads']} threads, collector workers {w}): "
                  f"{r['step_s']:.2f} s, "
                  f"{r['scenes_per_s']:.2f} scenes/s end to end ({r['learner_scenes_per_s']:.2f} in the learner); "
                  f"{where}, model {100 * r['fraction_model']:.0f} %; peak RSS {r['peak_rss_mib']:.0f} MiB")
        out["throughput"] = runs
    out["load_average"] = os.getloadavg()[0]
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
