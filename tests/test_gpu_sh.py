"""benchmarks/gpu.sh without a GPU: it measures nothing and exits with status 3, saying so; and
its summary (benchmarks/gpu_summary.py) from the JSON lines its steps print."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
@pytest.mark.parametrize("device", ["cuda", "foo"])
def test_gpu_sh_without_cuda_exits_3_and_says_why(device, tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "DEVICE": device, "OUT": str(tmp_path / "out")}
    proc = subprocess.run(["bash", str(BENCHMARKS / "gpu.sh")], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert "gpu.sh: torch" in proc.stderr and "sees no CUDA device: nothing measured" in proc.stderr
    assert not list((tmp_path / "out").iterdir())


def test_gpu_summary_prints_every_figure_and_the_navtrain_extrapolation(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("gpu_summary", BENCHMARKS / "gpu_summary.py")
    summary = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summary)
    scorer = {"proposals_per_s": 1e5, "proposals_per_s_with_pdm_closed": 8192.0, "device": "cuda:0", "threads": 1}
    steps = {"scorer_cuda_k256": scorer, "scorer_cuda_k8192": scorer,
             "scorer_cpu_k256": {**scorer, "proposals_per_s": 1e3, "device": "cpu"},
             "scorer_cpu_k8192": {**scorer, "proposals_per_s": 1e3, "proposals_per_s_with_pdm_closed": 819.2, "device": "cpu"},
             "planner": {"gpu": "NVIDIA H100", "idol_paper_gpu_fps_b1": 30.0, "idol_paper_gpu_fps_b1_bf16": 50.0, "paper_fps_b1_rtx3090": 17.65,
                         "idol_paper_gpu_throughput_b8_scenes_per_s": 100.0, "idol_paper_gpu_train_samples_per_s": 20.0,
                         "idol_paper_gpu_train_batch": 4, "idol_paper_gpu_train_peak_memory_gib": 12.0},
             "training": {"throughput": [{"device": "cuda:0", "scenes_per_s": 5.0, "learner_scenes_per_s": 50.0, "fraction_scoring": 0.8}]}}
    for name, value in steps.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(value))
    assert summary.main([str(tmp_path), "280"]) == 0
    out = capsys.readouterr().out
    # 100k x 8,192 = 819.2 M proposals at 8,192 / s: 1e5 s = 27.8 h on the GPU; at 819.2 / s: 277.8 h on one CPU thread
    assert "on one GPU: 27.8 h (1.16 days)" in out and "on one CPU thread: 277.8 h (11.57 days)" in out
    assert "x100.0" in out and "30.00 FPS float32" in out and "20.00 samples/s (batch 4" in out and "gpu.sh: 280 s in all\n" in out
