"""Typed schemas of the run configurations, checked before any work.

``configs/<command>.yaml`` stays the place of the defaults and their comments; the
dataclasses here give each of a command's own keys a type and a range, so a bad value
(``train.steps=abc``, ``train.steps=-5``) is refused at the start, naming the key, instead of
failing after minutes of data preparation (or, worse, being accepted). The config groups
(``world``, ``model``, ``loss``, ``buffer``) are typed by their own readers
(:func:`idol_rl.modules.load_model_config`, :meth:`idol_rl.objectives.IDOLLoss.from_config`,
...), which :func:`check_pretrain` and :func:`check_finetune` call up front too.

A field's ``metadata`` holds its range: ``ge`` / ``gt`` (bounds), ``le``, ``choices``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from idol_rl.data.distributed import BACKENDS
from idol_rl.device import resolve_device

#: the ``logger=`` choices (:func:`idol_rl.trainers.common.make_logger` builds them)
LOGGERS = ("wandb", "csv", "tensorboard", "none")


def _int(ge: int | None = None, **more: Any) -> Any:
    return field(default=MISSING, metadata={"ge": ge, **more})


def _float(gt: float | None = None, ge: float | None = None, **more: Any) -> Any:
    return field(default=MISSING, metadata={"gt": gt, "ge": ge, **more})


def _choice(*choices: str) -> Any:
    return field(default=MISSING, metadata={"choices": choices})


@dataclass
class PretrainData:
    root: str = MISSING
    seed: int = _int(ge=0)
    train_scenes: int = _int(ge=1)
    test_scenes: int = _int(ge=1)
    workers: int = _int(ge=1)
    cache_batch_size: int = _int(ge=1)
    train_dataset: str | None = None
    test_dataset: str | None = None


@dataclass
class Schedule:
    """The optimiser and schedule keys every training command shares."""

    steps: int = _int(ge=1)
    weight_decay: float = _float(ge=0.0)
    warmup_steps: int = _int(ge=0)
    min_lr_ratio: float = _float(ge=0.0, le=1.0)
    grad_clip: float = _float(ge=0.0)
    log_every: int = _int(ge=1)
    checkpoint_every: int = _int(ge=1)


@dataclass
class PretrainTrain(Schedule):
    lr: float = _float(gt=0.0)
    reward_lr: float | None = field(default=MISSING, metadata={"gt": 0.0})
    planning_lr: float | None = field(default=MISSING, metadata={"gt": 0.0})


@dataclass
class RewardStage:
    steps: int = _int(ge=0)
    lr: float = _float(gt=0.0)
    batch_size: int = _int(ge=1)


@dataclass
class Init:
    anchor_prior: bool = MISSING
    zero_output: bool = MISSING
    zero_offsets: bool = MISSING
    evidence_prior: bool = MISSING


@dataclass
class PretrainEval:
    batch_size: int = _int(ge=1)
    baselines: bool = MISSING
    ego_mlp_steps: int = _int(ge=0)


@dataclass
class Report:
    """report.html beside report.md (:func:`idol_rl.viz.report.write_html_report`)."""

    html: bool = MISSING
    gallery: int = _int(ge=0)
    dpi: int = _int(ge=10, le=600)


@dataclass
class Run:
    """The keys every training command shares."""

    run_dir: str = MISSING
    resume: bool = MISSING
    resume_changes: bool = MISSING
    seed: int = _int(ge=0)
    threads: int = _int(ge=0)
    device: str = MISSING  # auto | cpu | cuda | cuda:N, checked by idol_rl.device.resolve_device
    progress: bool = MISSING
    logger: str = _choice(*LOGGERS)


@dataclass
class Pretrain(Run):
    scorer_version: str = _choice("v1", "v2")
    scorer_traffic: str = _choice("log", "reactive")
    data: PretrainData = field(default_factory=PretrainData)
    train: PretrainTrain = field(default_factory=PretrainTrain)
    reward_stage: RewardStage = field(default_factory=RewardStage)
    init: Init = field(default_factory=Init)
    eval: PretrainEval = field(default_factory=PretrainEval)
    report: Report = field(default_factory=Report)


@dataclass
class Exploration:
    samples: int = _int(ge=0)
    top_m: int | None = field(default=MISSING, metadata={"ge": 1})
    sigma: list[float] = MISSING
    degree: int = _int(ge=0)


@dataclass
class RayOptions:
    """``ray.*`` of a stage command (:class:`idol_rl.data.distributed.Backend`) and of the fine-tuning collector."""

    address: str | None = MISSING
    max_retries: int = _int(ge=0)


@dataclass
class Collector:
    workers: int = _int(ge=0)
    backend: str = _choice(*BACKENDS)
    ray: RayOptions = field(default_factory=RayOptions)
    batch_size: int = _int(ge=1)
    collect_every: int = _int(ge=1)
    update_every: int = _int(ge=1)
    noise_std: float = _float(ge=0.0)
    exploration: Exploration = field(default_factory=Exploration)


@dataclass
class FinetuneTrain(Schedule):
    lr: float = _float(ge=0.0)
    offset_lr: float = _float(ge=0.0)
    selection_lr: float = _float(ge=0.0)
    freeze_batchnorm: bool = MISSING
    reuse_frozen: bool = MISSING
    ema_decay: float = _float(ge=0.0, le=0.9999)


@dataclass
class FinetuneData:
    train_scenes: int | None = field(default=MISSING, metadata={"ge": 1})


@dataclass
class FinetuneEval:
    batch_size: int = _int(ge=1)
    train_scenes: int = _int(ge=0)
    val_scenes: int = _int(ge=0)
    val_every: int = _int(ge=1)
    keep: str = _choice("last", "best_val")


@dataclass
class Finetune(Run):
    checkpoint: str = MISSING
    reward_candidates: str = _choice("anchor", "candidate")
    data: FinetuneData = field(default_factory=FinetuneData)
    collector: Collector = field(default_factory=Collector)
    train: FinetuneTrain = field(default_factory=FinetuneTrain)
    eval: FinetuneEval = field(default_factory=FinetuneEval)
    report: Report = field(default_factory=Report)


@dataclass
class StageBackend:
    """The keys every sharded data stage shares: where its shards run."""

    workers: int = _int(ge=1)
    backend: str = _choice(*BACKENDS)
    ray: RayOptions = field(default_factory=RayOptions)


@dataclass
class Generate(StageBackend):
    split: str = _choice("train", "val", "test", "hard")
    num_scenes: int | None = field(default=MISSING, metadata={"ge": 1})  # null: every scene (world=navsim only)
    seed: int = _int(ge=0)
    out: str = MISSING
    shard_size: int = _int(ge=1)
    overwrite: bool = MISSING
    progress: bool = MISSING


@dataclass
class Eval(StageBackend):
    checkpoint: str = MISSING
    out: str | None = MISSING
    baselines: bool = MISSING
    reward_candidates: str | None = field(default=MISSING, metadata={"choices": ("anchor", "candidate")})
    batch_size: int = _int(ge=1)
    ego_mlp_steps: int = _int(ge=0)
    threads: int = _int(ge=0)
    device: str = MISSING  # auto | cpu | cuda | cuda:N, checked by idol_rl.device.resolve_device
    progress: bool = MISSING
    report: Report = field(default_factory=Report)
    shard_size: int = _int(ge=1)  # a multiple of batch_size, checked by idol_rl.commands.evaluate


@dataclass
class Cache(StageBackend):
    dataset: str = MISSING
    anchors: str = MISSING
    version: str = _choice("v1", "v2")
    human_filter: bool | None = MISSING
    traffic: str = _choice("log", "reactive")
    batch_size: int = _int(ge=1)
    out: str | None = MISSING
    overwrite: bool = MISSING
    progress: bool = MISSING
    threads: int = _int(ge=0)


@dataclass
class Anchors:
    dataset: str = MISSING
    k: int = _int(ge=1)
    seed: int = _int(ge=0)
    n_init: int = _int(ge=1)
    max_iterations: int = _int(ge=1)
    tolerance: float = _float(ge=0.0)
    out: str = MISSING
    overwrite: bool = MISSING
    eval_dataset: str | None = MISSING


@dataclass
class Features(StageBackend):
    """The top-level keys; the sensor blocks are typed by :class:`idol_rl.sensors.SensorConfig`."""

    dataset: str = MISSING
    overwrite: bool = MISSING
    progress: bool = MISSING
    shard_size: int = _int(ge=1)


@dataclass
class Export:
    dataset: str = MISSING
    out: str = MISSING
    split: str | None = MISSING
    location: str = MISSING
    map_version: str = MISSING
    sensor_blobs: bool = MISSING
    overwrite: bool = MISSING


@dataclass
class NavsimWorld:
    """configs/world/navsim.yaml without its ``scene`` block (typed by :class:`idol_rl.worlds.navsim.Sizes`)."""

    name: str = MISSING
    data_root: str | None = MISSING
    maps_root: str | None = MISSING
    log_folder: str | None = MISSING
    scene_filter: str | None = MISSING
    frame_interval: int | None = field(default=MISSING, metadata={"ge": 1})
    has_route: bool = MISSING
    on_error: str = _choice("raise", "skip")
    sensors: str = _choice("ignore", "require")


@dataclass
class Validate:
    dataset: str = MISSING


#: the pictures of ``idol-rl viz``
PICTURES = ("bev", "inputs", "episode", "curves", "submetrics")


@dataclass
class Viz:
    """``scenes`` (N, a list of indices, ``worst:N`` or ``regret:N``) is checked against the
    run's test split by :func:`idol_rl.viz.parse_scene_selector`."""

    checkpoint: str = MISSING
    out: str | None = MISSING
    scenes: Any = MISSING
    pictures: list[str] = field(default=MISSING, metadata={"choices": PICTURES})
    report: str | None = MISSING
    reward_candidates: str | None = field(default=MISSING, metadata={"choices": ("anchor", "candidate")})
    batch_size: int = _int(ge=1)
    dpi: int = _int(ge=10, le=1200)
    episode_steps: int = _int(ge=1)
    threads: int = _int(ge=0)


def check_config(cfg: DictConfig, schema: type, groups: tuple[str, ...] = ()) -> None:
    """Type (as the schema's fields convert) and range-check the keys of ``cfg`` that ``schema``
    names, the config groups ``groups`` left to their own readers. Raises ValueError naming the
    key, the value and what was expected (``idol-rl`` prints it as ``idol-rl COMMAND: error: ...``). Keys of ``cfg`` the schema lacks are left alone (the
    composer already refuses keys no configuration file has)."""
    own = {k: v for k, v in OmegaConf.to_container(cfg, resolve=True).items() if k not in groups}
    known = {f.name for f in dataclasses.fields(schema)}
    try:
        typed = OmegaConf.merge(OmegaConf.structured(schema), {k: v for k, v in own.items() if k in known})
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        raise ValueError(f"key '{key}': {str(err).splitlines()[0]}") from None
    missing = sorted(OmegaConf.missing_keys(typed))
    if missing:
        raise ValueError(f"keys {missing} have no value")
    _check_ranges(OmegaConf.to_object(typed), "")


def _check_ranges(node: Any, prefix: str) -> None:
    for f in dataclasses.fields(node):
        value, key = getattr(node, f.name), f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            _check_ranges(value, key + ".")
            continue
        meta = f.metadata
        if value is None or not meta:
            continue
        if isinstance(value, list) and meta.get("choices"):
            bad = [v for v in value if v not in meta["choices"]]
            if bad or not value:
                raise ValueError(f"key '{key}' must be a non-empty list of {list(meta['choices'])}, got {value!r}")
            continue
        if meta.get("choices") and not isinstance(value, str):
            raise ValueError(f"key '{key}' must be one of {list(meta['choices'])}, got {value!r}")
        bad = ((meta.get("ge") is not None and value < meta["ge"]) and f">= {meta['ge']}"
               or (meta.get("gt") is not None and value <= meta["gt"]) and f"> {meta['gt']}"
               or (meta.get("le") is not None and value > meta["le"]) and f"<= {meta['le']}"
               or (meta.get("choices") and value not in meta["choices"]) and f"one of {list(meta['choices'])}")
        if bad:
            raise ValueError(f"key '{key}' must be {bad}, got {value!r}")


def check_pretrain(cfg: DictConfig) -> None:
    """Every key of a pretraining run, before any work: its own keys here, the groups by their readers."""
    from idol_rl.modules import load_model_config
    from idol_rl.objectives import IDOLLoss
    from idol_rl.worlds.config import scene_config

    check_config(cfg, Pretrain, groups=("world", "model", "loss", "buffer"))
    resolve_device(cfg.device)
    if str(cfg.scorer_traffic) == "reactive" and str(cfg.scorer_version) != "v2":
        raise ValueError(f"scorer_traffic=reactive needs scorer_version=v2, got {cfg.scorer_version} "
                         "(NAVSIM v1 has no reactive traffic)")
    load_model_config(cfg.model)
    IDOLLoss.from_config(cfg.loss)
    scene_config(cfg.world)


def check_finetune(cfg: DictConfig) -> None:
    """Every key of a fine-tuning run, before any work (as :func:`check_pretrain`)."""
    from idol_rl.objectives import IDOLLoss

    check_config(cfg, Finetune, groups=("loss", "buffer"))
    resolve_device(cfg.device)
    IDOLLoss.from_config(cfg.loss)
