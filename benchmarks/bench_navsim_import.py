"""Import throughput and peak memory of the NAVSIM world (one process).

Builds a synthetic OpenScene log set: ``--base`` highway scenes exported once, their logs
copied ``--copies`` times under new log names and tokens (the same map, so every copy reads
the same map region), then ``import_dataset`` reads them all into a memory-mapped dataset.
Prints scenes/s and the peak resident memory; the last line is one JSON object.

    .venv/bin/python benchmarks/bench_navsim_import.py --base 3 --copies 200
"""

from __future__ import annotations

import argparse
import json
import pickle
import resource
import tempfile
import threading
import time
from pathlib import Path

import torch

from idol_rl.data.keys import Family, Split
from idol_rl.worlds.highway import generate_scene
from idol_rl.worlds.navsim import SceneFilter, export_scenes, import_dataset


def synthetic_logs(root: Path, base: int, copies: int) -> int:
    families = list(Family)
    scenes = torch.stack([generate_scene(i, Split.TEST, seed=5, families=[families[i % len(families)]]) for i in range(base)])
    scenes["meta", "scene_id"] = torch.arange(base)
    export_scenes(scenes, root)
    logs = root / "navsim_logs" / "test"
    originals = sorted(logs.glob("*.pkl"))
    for c in range(1, copies):
        for path in originals:
            frames = pickle.loads(path.read_bytes())
            name = f"{path.stem}-copy{c:05d}"
            for f in frames:
                f["log_name"], f["token"] = name, f"{f['token'][:10]}{c:06x}"
            (logs / f"{name}.pkl").write_bytes(pickle.dumps(frames, protocol=4))
    return base * copies


def rss_anon_mib() -> float:
    """Anonymous resident memory (MiB; Linux): RSS less the pages of mapped files, which the
    memory-mapped dataset and chunks add to RSS but the kernel can drop at any time."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class PeakSampler(threading.Thread):
    """Samples :func:`rss_anon_mib` every 20 ms until stopped; ``peak`` is the largest seen."""

    def __init__(self):
        super().__init__(daemon=True)
        self.peak, self.done = rss_anon_mib(), threading.Event()

    def run(self) -> None:
        while not self.done.wait(0.02):
            self.peak = max(self.peak, rss_anon_mib())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--base", type=int, default=3, help="distinct highway scenes")
    ap.add_argument("--copies", type=int, default=100, help="copies of each scene's log")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "openscene"
        n = synthetic_logs(root, args.base, args.copies)
        anon_before = rss_anon_mib()
        sampler = PeakSampler()
        sampler.start()
        start = time.perf_counter()
        out, manifest = import_dataset(Path(tmp) / "ds", root, root / "maps", split=Split.TEST, log_folder="test",
                                       scene_filter=SceneFilter())
        seconds = time.perf_counter() - start
        sampler.done.set()
        sampler.join()
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        size = sum(p.stat().st_size for p in (out / "scenes").rglob("*") if p.is_file()) / 2**20
    result = {"scenes": manifest["num_scenes"], "logs": n, "seconds": round(seconds, 2),
              "scenes_per_s": round(manifest["num_scenes"] / seconds, 2), "peak_rss_mib": round(peak, 1),
              "anon_before_import_mib": round(anon_before, 1),
              "peak_anon_mib": round(sampler.peak, 1), "dataset_mib": round(size, 1),
              "mib_per_scene": round(size / manifest["num_scenes"], 4)}
    print(f"{result['scenes']} scenes in {seconds:.1f} s: {result['scenes_per_s']} scenes/s in one process, peak RSS "
          f"{result['peak_rss_mib']} MiB with mapped files; anonymous memory {result['anon_before_import_mib']} MiB before, "
          f"peak {result['peak_anon_mib']} MiB during the import; dataset "
          f"{result['dataset_mib']} MiB")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
