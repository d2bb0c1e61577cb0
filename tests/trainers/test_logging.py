"""The loggers of the training commands: scalars everywhere, images where the logger shows them
(TensorBoard, wandb), nothing for the csv logger."""

from __future__ import annotations

import numpy as np
import pytest

from idol_rl.trainers.common import close_logger, log_images, log_scalars, make_logger

IMAGE = np.zeros((12, 20, 3), np.uint8)
IMAGE[:, :10] = (230, 0, 126)


def test_tensorboard_event_file_holds_scalars_and_images(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = make_logger("tensorboard", tmp_path, "pretrain")
    log_scalars(logger, {"train/loss_total": 1.5, "train/lr": 2e-4}, step=3)
    assert log_images(logger, {"report/submetrics": IMAGE}, step=3) == ["report/submetrics"]
    close_logger(logger)
    (events,) = (tmp_path / "tensorboard" / "pretrain").glob("events.out.tfevents.*")
    acc = EventAccumulator(str(events.parent), size_guidance={"images": 0})
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"train/loss_total", "train/lr"}
    (point,) = acc.Scalars("train/loss_total")
    assert (point.step, point.value) == (3, 1.5)
    (image,) = acc.Images("report/submetrics")
    assert (image.step, image.width, image.height) == (3, 20, 12)


def test_images_go_only_to_loggers_that_show_them(tmp_path, monkeypatch):
    csv = make_logger("csv", tmp_path, "pretrain")
    assert log_images(csv, {"report/submetrics": IMAGE}, step=1) == []
    assert log_images(None, {"report/submetrics": IMAGE}, step=1) == []
    monkeypatch.setenv("WANDB_MODE", "disabled")
    wandb = make_logger("wandb", tmp_path, "pretrain")
    try:
        assert log_images(wandb, {"report/submetrics": IMAGE}, step=1) == ["report/submetrics"]
    finally:
        close_logger(wandb)
    with pytest.raises(ValueError, match="logger must be wandb, csv, tensorboard or none, got 'mlflow'"):
        make_logger("mlflow", tmp_path, "pretrain")
