"""Smoke test of benchmarks/bench_planner.py: it runs and its last line is the JSON of its figures."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch


def _bench():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_planner.py"
    spec = importlib.util.spec_from_file_location("bench_planner", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_bench_planner_prints_its_figures_as_json(capsys):
    bench = _bench()
    threads = torch.get_num_threads()
    try:
        result = bench.main(["--threads", "1", "--repeats", "1", "--warmup", "0", "--no-gpu"])
    finally:
        torch.set_num_threads(threads)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == result
    assert abs(result["idol_paper_vs_paper_69.36M"]) < 0.05
    assert result["idol_paper_parameters"]["total"] == sum(v for k, v in result["idol_paper_parameters"].items() if k != "total")
    assert result["idol_small_cpu_latency_b1_ms"] > 0 and result["idol_small_cpu_train_step_b8_s"] > 0


def test_bench_planner_on_cuda_without_a_gpu_fails_naming_the_flag(capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as exit_info:
        _bench().main(["--device", "cuda"])
    assert exit_info.value.code == 2
    assert "key '--device'='cuda' but torch sees no CUDA device" in capsys.readouterr().err
