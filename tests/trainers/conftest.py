"""The tiny pretraining world of the trainer tests: a data root and a 2-step pretrained run,
made once for the package (test_pretrain.py and test_finetune.py fine-tune the same run)."""

from __future__ import annotations

import shutil

import pytest

from idol_rl.cli import main
from tests.trainers.test_pretrain import tiny


@pytest.fixture(scope="package")
def data_root(small_dataset, tmp_path_factory):
    """A data root holding the shared 24-scene train split under the name pretrain reuses."""
    root = tmp_path_factory.mktemp("pretrain_data")
    shutil.copytree(small_dataset[0], root / "highway_train_n24_s3")
    return root


@pytest.fixture(scope="package")
def pretrained(data_root, tmp_path_factory):
    """A 2-step pretraining run on ``data_root`` (tensorboard logs, report.html); read-only by convention."""
    pre = tmp_path_factory.mktemp("pretrained") / "pre"
    assert main(["pretrain", *tiny(data_root, pre, "train.steps=2", "eval.baselines=false", "logger=tensorboard",
                                   "report.html=true", "report.gallery=1", "report.dpi=20")]) == 0
    return pre
