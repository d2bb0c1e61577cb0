"""The training commands: ``idol-rl pretrain`` and ``idol-rl finetune``.

Each checks every key of its configuration before any work (:mod:`idol_rl.commands.schema`),
then runs the library trainer (:func:`idol_rl.trainers.pretrain.pretrain`,
:func:`idol_rl.trainers.finetune.finetune`).
"""

from __future__ import annotations

from omegaconf import DictConfig

from idol_rl.commands.schema import check_finetune, check_pretrain


def pretrain(cfg: DictConfig) -> int:
    """``idol-rl pretrain`` (configs/pretrain.yaml)."""
    from idol_rl.trainers.pretrain import pretrain as run

    check_pretrain(cfg)  # every key typed and in range before any work
    return run(cfg)


def finetune(cfg: DictConfig) -> int:
    """``idol-rl finetune`` (configs/finetune.yaml)."""
    from idol_rl.trainers.finetune import finetune as run

    check_finetune(cfg)
    return run(cfg)
