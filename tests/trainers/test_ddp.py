"""2-process data-parallel pretraining on CPU (torchrun, gloo): runs a few steps, replicas stay equal."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path


def test_two_process_ddp_keeps_replicas_equal(small_dataset, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(small_dataset[0], root / "highway_train_n24_s3")
    run = tmp_path / "ddp"
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    cmd = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "idol_rl.cli", "pretrain", f"data.root={root}",
           "data.train_scenes=24", "data.test_scenes=2", "data.seed=3", "data.workers=1", f"run_dir={run}", "train.steps=3", "reward_stage.steps=2",
           "buffer.batch_size=2", "progress=false", "logger=csv", "threads=1", "eval.baselines=false", "eval.batch_size=2"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == f"run folder: {run}"
    timing = json.loads((run / "timing.json").read_text())
    assert timing["world_size"] == 2 and timing["replicas_equal"] is True
    assert not list(run.glob("csv/**/rank1*"))  # only rank 0 logs
