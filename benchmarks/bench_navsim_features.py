"""Feature-cache speed of NAVSIM scenes: camera and LiDAR read from their sensor files vs
rendered from the scene tensors (one process).

``--scenes`` highway scenes are exported with their sensor blobs (``idol-rl export
sensor_blobs=true``), read back (``generate world=navsim``), and the feature cache is built
twice, ``source.camera_lidar=files`` and ``=synthetic``, at the sizes of ``--model``. The
exported views are small (the 256 x 1024 render cut in three, inside TransFuser's crop
border); ``--navsim-size`` also times :func:`idol_rl.sensors.files.read_scene_features` on
files of NAVSIM's sizes (three 1920 x 1080 JPEGs of smooth noise at quality 95 and a PCD of
``--points`` points), for what a real OpenScene scene costs. The last line is one JSON object.

    .venv/bin/python benchmarks/bench_navsim_features.py --scenes 12 --navsim-size
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from idol_rl.data.keys import Family, Split
from idol_rl.sensors.blobs import SyntheticBlobs
from idol_rl.sensors.config import SourceConfig
from idol_rl.sensors.features import build_feature_cache
from idol_rl.sensors.files import SceneFiles, read_scene_features
from idol_rl.trainers.common import small_sensor_config
from idol_rl.worlds.highway import generate_scene
from idol_rl.worlds.navsim import SceneFilter, export_scenes, import_dataset


def navsim_size_files(folder: Path, points: int) -> SceneFiles:
    import cv2

    from idol_rl.worlds.navsim.blobs import write_pcd

    rng = np.random.default_rng(0)
    paths = {}
    for cam in ("CAM_L0", "CAM_F0", "CAM_R0"):
        small = rng.integers(0, 255, (68, 120, 3), dtype=np.uint8)
        image = cv2.resize(small, (1920, 1080), interpolation=cv2.INTER_CUBIC)  # smooth: JPEG-like content
        paths[cam] = folder / f"{cam}.jpg"
        cv2.imwrite(str(paths[cam]), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    paths["lidar"] = folder / "lidar.pcd"
    write_pcd(paths["lidar"], rng.uniform([-80, -80, -2], [80, 80, 6], (points, 3)).astype(np.float32))
    return SceneFiles("navsim-size", paths)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--model", default="idol_paper", help="model config whose camera / LiDAR / BEV sizes are rendered")
    parser.add_argument("--navsim-size", action="store_true", help="also time one scene's files at NAVSIM's sizes")
    parser.add_argument("--points", type=int, default=250_000, help="PCD points of the --navsim-size scene")
    parser.add_argument("--repeat", type=int, default=5, help="reads of the --navsim-size scene")
    args = parser.parse_args()
    torch.set_num_threads(1)
    families = list(Family)
    scenes = torch.stack([generate_scene(i, Split.TEST, seed=5, families=[families[i % len(families)]]) for i in range(args.scenes)])
    scenes["meta", "scene_id"] = torch.arange(args.scenes)
    cfg = small_sensor_config(args.model)
    out = {"scenes": args.scenes, "model": args.model, "camera_size": list(cfg.camera.size), "lidar_size": list(cfg.lidar.size)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        export_scenes(scenes, tmp / "export", renderer=SyntheticBlobs())
        out["export_s"] = round(time.perf_counter() - t0, 2)
        ds, _ = import_dataset(tmp / "ds", tmp / "export", tmp / "export" / "maps", split=Split.TEST, log_folder="test",
                               scene_filter=SceneFilter())
        for source in ("files", "synthetic"):
            shutil.rmtree(ds / "features", ignore_errors=True)
            run = dataclasses.replace(cfg, source=SourceConfig(camera_lidar=source))
            _, manifest = build_feature_cache(ds, run)
            total = manifest["seconds"]["total"]
            out[source] = {"scenes_per_s": round(args.scenes / total, 3), "seconds": manifest["seconds"],
                           "renders_per_second": manifest["renders_per_second"]}
            print(f"{source:9s}: {args.scenes / total:.2f} scenes/s (camera {manifest['renders_per_second']['camera']:.1f}/s, "
                  f"lidar {manifest['renders_per_second']['lidar']:.1f}/s, bev {manifest['renders_per_second']['bev']:.1f}/s)")
        if args.navsim_size:
            files = navsim_size_files(tmp, args.points)
            read_scene_features(files, cfg.camera, cfg.lidar)  # warm-up
            timings: dict[str, float] = {}
            for _ in range(args.repeat):
                read_scene_features(files, cfg.camera, cfg.lidar, timings)
            rates = {k: round(args.repeat / v, 2) for k, v in timings.items()}
            out["navsim_size"] = {"points": args.points, "reads_per_s": rates,
                                  "jpeg_kib": round(sum(files.paths[c].stat().st_size for c in ("CAM_L0", "CAM_F0", "CAM_R0")) / 3072, 1)}
            print(f"NAVSIM-size files (3 x 1920 x 1080 JPEG, {args.points} points): camera {rates['camera']}/s, lidar {rates['lidar']}/s")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
