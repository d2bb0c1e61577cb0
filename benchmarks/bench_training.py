"""Training throughput and memory of idol_small on CPU, and a navtrain-sized storage dry run.

Part 1 (``--dataset DIR``, a dataset with a feature cache at idol_small sizes, e.g. the
default pretrain run's ``runs/pretrain_data/highway_train_n160_s0``): for ``--steps``
reward fine-tuning steps, the time spent collecting (planner forward of the collector's
copy), scoring (PDMScorer on the K candidates) and in the learner's model step (forward,
loss, backward, AdamW), scenes per second of the learner, and the peak resident memory.

Part 2 (``--dry-scenes N --dry-anchors K``): lays out a replay buffer of N rows with K
candidates each (LazyMemmapStorage) and a metric cache of [N, K, 7] float32 labels
(numpy memmap) on disk, writes and samples a few thousand rows scattered over them, and
shows that the resident memory grows by far less than the storage size: the files are
memory-mapped, never loaded whole.

The last line is one JSON object with every figure.

    python benchmarks/bench_training.py --dataset runs/pretrain_data/highway_train_n160_s0 --steps 10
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


def throughput(dataset: str, steps: int, batch: int) -> dict:
    from omegaconf import OmegaConf

    from idol_rl.collectors import CandidateCollector, PlannerCandidatePolicy
    from idol_rl.data import load_scenes
    from idol_rl.modules import IDOLPlanner
    from idol_rl.objectives import IDOLLoss, total_loss
    from idol_rl.sensors import load_features
    from idol_rl.sim import PDMScorer
    from idol_rl.trainers.common import gather
    from idol_rl.trainers.pretrain import FEATURE_KEYS, SCENE_KEYS

    scenes, features = load_scenes(dataset), load_features(dataset)
    torch.manual_seed(0)
    anchors = scenes["expert", "trajectory"][torch.randperm(scenes.shape[0])[:16]].clone()
    cfg = OmegaConf.to_container(OmegaConf.load(Path(__file__).resolve().parent.parent / "configs/model/idol_small.yaml"))
    cfg["reward"]["candidates"] = "candidate"
    learner = IDOLPlanner.from_config(cfg, anchors=anchors)
    actor = IDOLPlanner.from_config(cfg, anchors=anchors)
    actor.load_state_dict(learner.state_dict())
    loss_cfg = OmegaConf.to_container(OmegaConf.load(Path(__file__).resolve().parent.parent / "configs/loss/idol.yaml"))
    loss_cfg["sim"].update(candidates="candidate", match_atol=None)
    loss = IDOLLoss.from_config(loss_cfg)
    opt = torch.optim.AdamW(learner.parameters(), lr=2e-4, weight_decay=1e-4)
    scorer = PDMScorer("v1")
    timed = {"collect": 0.0, "score": 0.0, "model": 0.0}
    real_call = scorer.__call__

    class TimedScorer:
        metric_keys, aggregate_key = scorer.metric_keys, scorer.aggregate_key

        def __call__(self, *a, **k):
            t = time.perf_counter()
            out = real_call(*a, **k)
            timed["score"] += time.perf_counter() - t
            return out

    col = CandidateCollector(scenes, PlannerCandidatePolicy(actor), TimedScorer(), features=features, batch_size=batch)
    it = iter(col)
    next(it)  # warm-up
    timed.update(collect=0.0, score=0.0)
    start = time.perf_counter()
    for _ in range(steps):
        t = time.perf_counter()
        rows = next(it)
        timed["collect"] += time.perf_counter() - t
        t = time.perf_counter()
        out = learner(gather(scenes, features, rows, FEATURE_KEYS, SCENE_KEYS))
        total = total_loss(loss(out))
        opt.zero_grad()
        total.backward()
        opt.step()
        timed["model"] += time.perf_counter() - t
        col.update_policy_weights_(learner)
    wall = time.perf_counter() - start
    col.shutdown()
    return {
        "steps": steps, "batch": batch, "step_s": wall / steps, "scenes_per_s": steps * batch / wall,
        "learner_scenes_per_s": steps * batch / timed["model"],
        "fraction_scoring": timed["score"] / wall, "fraction_collecting_policy": (timed["collect"] - timed["score"]) / wall,
        "fraction_model": timed["model"] / wall, "peak_rss_mib": peak_mib(), "threads": torch.get_num_threads(),
    }


def dry_run(n: int, k: int, rows: int) -> dict:
    from tensordict import TensorDict
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        before, before_file = rss_mib(), rss_mib("RssFile")
        rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=tmp + "/buffer"), batch_size=64)
        gen = torch.Generator().manual_seed(0)

        def make(b: int, start: int) -> TensorDict:
            return TensorDict({"index": torch.arange(start, start + b),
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
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--dry-scenes", type=int, default=100_000)
    p.add_argument("--dry-anchors", type=int, default=256)
    p.add_argument("--dry-rows", type=int, default=4096)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out: dict = {}
    if args.dry_scenes > 0:
        out.update(dry_run(args.dry_scenes, args.dry_anchors, args.dry_rows))
        print(f"dry run: {out['dry_scenes']} scenes x {out['dry_anchors']} anchors = {out['storage_gib']:.2f} GiB on disk; "
              f"process memory (RssAnon) grew by {out['anon_rss_growth_mib']:.0f} MiB, mapped-file pages (RssFile, droppable) "
              f"by {out['file_rss_growth_mib']:.0f} MiB after {out['rows_written']} scattered writes and samples "
              f"({out['write_rows_per_s']:.0f} rows/s written, {out['sample_rows_per_s']:.0f} rows/s sampled)")
    if args.dataset:
        out.update(throughput(args.dataset, args.steps, args.batch))
        print(f"idol_small fine-tuning step (B={out['batch']}, {out['threads']} threads): {out['step_s']:.2f} s, "
              f"{out['scenes_per_s']:.2f} scenes/s end to end ({out['learner_scenes_per_s']:.2f} in the learner); "
              f"scoring {100 * out['fraction_scoring']:.0f} %, collector policy {100 * out['fraction_collecting_policy']:.0f} %, "
              f"model {100 * out['fraction_model']:.0f} %; peak RSS {out['peak_rss_mib']:.0f} MiB")
    out["load_average"] = os.getloadavg()[0]
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
