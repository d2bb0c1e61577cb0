"""Pieces shared by the training jobs: data preparation, batches, optimiser, logger, checkpoints."""

from __future__ import annotations

import json
import math
import os
import pickle
import random
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase

from idol_rl.collectors import INDEX_KEY
from idol_rl.data.dataset import atomic_write, folder_lock, load_manifest
from idol_rl.data.keys import Split
from idol_rl.device import cpu_state

CHECKPOINT = "checkpoint.pt"


class Distributed:
    """torch.distributed data parallelism when launched by ``torchrun`` (WORLD_SIZE > 1):
    gloo on CPU, nccl on GPU. Rank 0 prepares data, writes logs and checkpoints; every
    rank samples its own shard of the buffer (its own sampling seed) and the gradients are
    averaged over ranks before each optimiser step (DDP's all-reduce), so replicas stay equal.
    ``device``: the run's (:func:`idol_rl.device.resolve_device`, which gives rank r
    of a CUDA launch cuda:LOCAL_RANK); nccl when it is a GPU, which becomes the rank's current
    device, gloo on the CPU (None: the CPU)."""

    def __init__(self, device: torch.device | None = None):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.device = torch.device("cpu") if device is None else torch.device(device)
        if self.world > 1:
            import torch.distributed as dist

            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)  # nccl's collectives run on the rank's current device
            if not dist.is_initialized():
                dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            self.dist = dist

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            self.dist.barrier()

    def broadcast_parameters(self, model: torch.nn.Module) -> None:
        if self.world > 1:
            for t in model.state_dict().values():
                self.dist.broadcast(t, 0)

    def average_gradients(self, model: torch.nn.Module) -> None:
        if self.world > 1:
            for p in model.parameters():
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                self.dist.all_reduce(p.grad)
                p.grad /= self.world

    def replicas_equal(self, model: torch.nn.Module) -> bool:
        """All ranks hold bitwise-equal parameters (checked by all-gathering a digest)."""
        if self.world == 1:
            return True
        flat = torch.cat([p.detach().double().flatten() for p in model.parameters()])
        digest = torch.stack([flat.sum(), (flat * torch.arange(flat.numel(), dtype=torch.float64, device=flat.device)).sum()])
        got = [torch.zeros_like(digest) for _ in range(self.world)]
        self.dist.all_gather(got, digest)
        return all(torch.equal(g, got[0]) for g in got)

    def close(self) -> None:
        if self.world > 1 and self.dist.is_initialized():
            self.dist.destroy_process_group()


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU runs are then deterministic)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def sensor_overrides(model: DictConfig | dict) -> list[str]:
    """Feature-cache settings that give the image sizes a model config expects."""
    g, b = model["geometry"], model["backbone"]
    r = float(g["lidar_range_m"])
    bx, by, (h, w) = g["bev_x_range_m"], g["bev_y_range_m"], g["bev_size"]
    res = (float(bx[1]) - float(bx[0])) / int(h)
    if abs((float(by[1]) - float(by[0])) / int(w) - res) > 1e-9:
        raise ValueError(f"model.geometry: bev_size {list(g['bev_size'])} gives unequal x / y resolution")
    return [
        f"camera.size=[{int(b['camera_size'][0])},{int(b['camera_size'][1])}]",
        f"lidar.range_m={r}",
        f"lidar.center_x_m={float(g.get('lidar_center_x_m', 0.0))}",
        f"lidar.pixels_per_m={int(b['lidar_size'][0]) / (2 * r)}",
        f"bev.x_range_m=[{float(bx[0])},{float(bx[1])}]",
        f"bev.y_range_m=[{float(by[0])},{float(by[1])}]",
        f"bev.resolution_m={res}",
        f"bev.future_steps={int(model['world_model']['steps'])}",
    ]


def small_sensor_config(model: str = "idol_small"):
    """The SensorConfig (configs/features.yaml with the model's sizes) for a model name."""
    from idol_rl.paths import config_dir
    from idol_rl.sensors.features import configured_sensors

    return configured_sensors(sensor_overrides(OmegaConf.load(config_dir() / "model" / f"{model}.yaml")))


def run_scorer(run_cfg: DictConfig):
    """The scorer of a run: its ``scorer_version`` and ``scorer_traffic`` (log replay for a
    run configured before that key existed)."""
    from idol_rl.sim import PDMScorer

    return PDMScorer(str(run_cfg.scorer_version), traffic=scorer_traffic(run_cfg))


def check_sim_metrics(loss_cfg: DictConfig, metric_set: str) -> None:
    """Refuse, before any work, an L_sim (``loss.weights.sim`` > 0) over metrics the planner
    has no head for: ``loss.sim.metrics`` is its own key (v1 by default), so a v2 planner
    needs ``loss.sim.metrics=v2`` (or a list of its heads)."""
    from idol_rl.objectives.sim_reward import METRIC_SETS, resolve_metrics

    if float(loss_cfg.weights.sim) == 0.0:
        return
    metrics = loss_cfg.sim.metrics
    wanted = resolve_metrics(list(metrics) if OmegaConf.is_list(metrics) else str(metrics))
    missing = [m for m in wanted if m not in METRIC_SETS[metric_set]]
    if missing:
        raise ValueError(f"loss.sim.metrics={loss_cfg.sim.metrics} trains heads {missing} that model.reward.metric_set={metric_set} "
                         f"has none of: set loss.sim.metrics={metric_set} (or loss.weights.sim=0)")


def scorer_traffic(run_cfg: DictConfig) -> str:
    """``log`` or ``reactive``: what NC and TTC of a run's scores are measured against."""
    return str(run_cfg.get("scorer_traffic", "log"))


def scorer_label(run_cfg: DictConfig) -> str:
    """How a report names the scorer: ``v1 scorer`` / ``v2 scorer, reactive traffic``."""
    traffic = scorer_traffic(run_cfg)
    return f"{run_cfg.scorer_version} scorer" + (", reactive traffic" if traffic == "reactive" else "")


def split_dir(root: str | Path, world_name: str, split: Split, num_scenes: int, seed: int) -> Path:
    """Where :func:`prepare_split` keeps a split under a data root."""
    return Path(root) / f"{world_name}_{split.name.lower()}_n{int(num_scenes)}_s{int(seed)}"


#: split -> (the ``data`` key naming a given dataset for it, the ``data`` key of its scene count)
SPLIT_KEYS = {Split.TRAIN: ("train_dataset", "train_scenes"), Split.TEST: ("test_dataset", "test_scenes")}


def given_dataset(data: DictConfig, split: Split) -> Path | None:
    """The dataset folder a run names for ``split`` (``data.train_dataset`` / ``data.test_dataset``,
    absolute), or None when the run generates that split (and for runs from before the keys)."""
    value = data.get(SPLIT_KEYS[split][0]) if split in SPLIT_KEYS else None
    return None if value in (None, "") else Path(str(value)).resolve()


def run_split(data: DictConfig, world_name: str, split: Split) -> Path:
    """The folder of a run's train or test split: the dataset it names, else :func:`split_dir`."""
    given = given_dataset(data, split)
    return given if given is not None else split_dir(data.root, world_name, split, int(data[SPLIT_KEYS[split][1]]), int(data.seed))


def check_given_dataset(data: DictConfig, split: Split) -> Path:
    """The dataset a run names for ``split``, checked: it exists and holds the run's scene count."""
    key, count = SPLIT_KEYS[split]
    path, num_scenes = given_dataset(data, split), data[count]
    if not (path / "manifest.json").is_file():
        raise FileNotFoundError(f"data.{key}='{path}' is not a dataset folder (no manifest.json): write one with `idol-rl generate`")
    n = int(load_manifest(path)["num_scenes"])
    if n != int(num_scenes):
        raise ValueError(f"data.{key}='{path}' holds {n} scenes but data.{count}={num_scenes}: set data.{count}={n}")
    return path


def prepare_split(world: DictConfig, split: Split, num_scenes: int, seed: int, root: Path, workers: int, progress: bool) -> Path:
    """Generate a split into ``root`` or reuse the dataset already there (scenes are a pure
    function of (seed, split, index), so a folder with the same name and count is the same)."""
    from idol_rl.worlds.config import families, scene_config
    from idol_rl.worlds.highway import generate_dataset

    out = split_dir(root, world.name, split, num_scenes, seed)
    with folder_lock(out):  # a run building it now finishes first; this one then reuses it
        if (out / "manifest.json").is_file() or out.is_dir():
            manifest = load_manifest(out)
            if manifest["num_scenes"] != num_scenes or manifest["seed"] != seed:
                raise ValueError(f"'{out}' holds another dataset ({manifest['num_scenes']} scenes, seed {manifest['seed']})")
            return out
        generate_dataset(out, num_scenes, split, seed, workers=workers, families=families(world.families),
                         config=scene_config(world), progress=progress)
    return out


def prepare_features(dataset: Path, sensors, workers: int, progress: bool):
    """The dataset's feature cache (built once, reused when its sensor settings match)."""
    from idol_rl.sensors import build_feature_cache, load_features
    from idol_rl.sensors.features import features_path

    with folder_lock(features_path(dataset)):
        if not features_path(dataset).exists():
            build_feature_cache(dataset, sensors, workers=workers, progress=progress)
    return load_features(dataset, sensors)


def pdm_closed_path(dataset: Path, version: str) -> Path:
    """Where :func:`prepare_pdm_closed` keeps a dataset's PDM-Closed: the file name carries
    the scorer version and its rules (``SCORER_RULES``), so a reference computed under older
    rules is never read as the current one."""
    from idol_rl.sim.scorer import SCORER_RULES

    return Path(dataset) / f"pdm_closed_{version}_rules{SCORER_RULES}.pt"


def prepare_pdm_closed(dataset: Path, version: str, batch_size: int = 16) -> torch.Tensor:
    """PDM-Closed's states [N, 41, 3] (x, y, heading at 0.1 s, t = 0 .. 4 s) of every scene of
    a dataset (the scorer's EP reference), computed once and kept next to the dataset
    (:func:`pdm_closed_path`, written atomically, with a manifest of its size and SHA-256 that
    every later read checks), so online scoring never recomputes it per collection."""
    from idol_rl.data import load_scenes
    from idol_rl.data.dataset import check_files, write_manifest
    from idol_rl.sim import PDMScorer

    path = pdm_closed_path(dataset, version)
    manifest_name = path.with_suffix(".json").name
    scenes = load_scenes(dataset)
    n = int(scenes.shape[0])
    if path.is_file() and (path.parent / manifest_name).is_file():
        manifest = json.loads((path.parent / manifest_name).read_text())
        check_files(path.parent, manifest, path.parent / manifest_name, checksums=True)
        pdm = torch.load(path, map_location="cpu", weights_only=True)
        if tuple(pdm.shape) != (n, 41, 3):
            raise ValueError(f"'{path}': expected shape [{n}, 41, 3], got {list(pdm.shape)}; delete it to recompute")
        return pdm
    # no manifest: this run's own file was cut short between its two writes, or none exists
    scorer = PDMScorer(version)
    pdm = torch.cat([scorer.pdm_closed_states(scenes[i : i + batch_size].to_tensordict()) for i in range(0, n, batch_size)])  # [N, 41, 3]
    atomic_write(path, lambda f: torch.save(pdm, f))
    write_manifest(path.parent, {"what": "PDM-Closed states [N, 41, 3] at 0.1 s", "version": version, "num_scenes": n,
                                 "rules": int(path.stem.rsplit("rules", 1)[1])}, [path.name], name=manifest_name)
    return pdm


def gather(scenes: TensorDictBase, features: TensorDictBase, rows: TensorDictBase, feature_keys, scene_keys) -> TensorDict:
    """A training batch: buffer rows [B] joined with the ``feature_keys`` of their
    feature-cache rows and the ``scene_keys`` of their scenes (both by ``scene_index``)."""
    idx = rows.get(INDEX_KEY)
    batch = rows.to_tensordict() if not isinstance(rows, TensorDict) else rows.clone()
    batch.update(features[idx].select(*feature_keys).to_tensordict())
    batch.update(scenes[idx].select(*scene_keys).to_tensordict())
    return batch


def split_parameters(model: torch.nn.Module, parts: dict[str, torch.nn.Module | None]
                     ) -> tuple[list[torch.nn.Parameter], dict[str, list[torch.nn.Parameter]]]:
    """The parameters of ``model`` cut into the optimiser groups the trainers give their own lr:
    (the rest, {name: the parameters of ``parts[name]``}) for the parts that exist (not None),
    in ``parts``' order; every parameter is in exactly one of them."""
    owned = {name: list(m.parameters()) for name, m in parts.items() if m is not None}
    taken = {id(p) for params in owned.values() for p in params}
    return [p for p in model.parameters() if id(p) not in taken], owned


def freeze_batchnorm(module: torch.nn.Module) -> int:
    """Put every BatchNorm of ``module`` in eval mode: it normalises with its running statistics
    and no longer updates them (its affine weights still train). Call after each ``train()``.
    Returns the number of BatchNorm modules. Why: a fine-tuning batch of a few scenes moves the
    running statistics of the pretrained backbone further than the weights move (issue 11).
    The reward stage of pretraining freezes them too."""
    norms = [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.eval()
    return len(norms)


def make_optimizer(model: torch.nn.Module | list[dict], cfg: DictConfig, steps: int):
    """AdamW (the paper's lr 2e-4, weight decay 1e-4 by default) with linear warm-up and a
    cosine decay to ``min_lr_ratio`` x lr over ``steps``. ``model``: a module (every parameter
    at ``cfg.lr``) or AdamW parameter groups (each at its own lr, the schedule applied to each)."""
    params = model.parameters() if isinstance(model, torch.nn.Module) else model
    opt = torch.optim.AdamW(params, lr=float(cfg.lr), weight_decay=float(cfg.weight_decay))
    warm, floor = int(cfg.warmup_steps), float(cfg.min_lr_ratio)

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        t = min(1.0, (step - warm) / max(1, steps - warm))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))  # a Python float: checkpoints hold plain data

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def make_logger(kind: str, run_dir: Path, name: str):
    """A :mod:`torchrl.record.loggers` logger: ``wandb`` (offline unless WANDB_MODE says
    otherwise: no network needed), ``csv`` (run_dir/csv), ``tensorboard``
    (run_dir/tensorboard/<name>: ``tensorboard --logdir run_dir/tensorboard``) or ``none``."""
    if kind == "none":
        return None
    from torchrl.record.loggers import CSVLogger, TensorboardLogger, WandbLogger

    if kind == "csv":
        return CSVLogger(exp_name=name, log_dir=str(run_dir / "csv"))
    if kind == "tensorboard":
        return TensorboardLogger(exp_name=name, log_dir=str(run_dir / "tensorboard"))
    if kind == "wandb":
        os.environ.setdefault("WANDB_MODE", "offline")
        return WandbLogger(exp_name=name, save_dir=str(run_dir), project="idol-rl", offline=os.environ["WANDB_MODE"] != "online",
                           mode=os.environ["WANDB_MODE"])
    raise ValueError(f"logger must be wandb, csv, tensorboard or none, got {kind!r}")


def close_logger(logger) -> None:
    """Flush and close a logger (wandb prints its sync hint here, before the run's last line;
    TensorBoard's writer flushes its event file)."""
    if logger is None:
        return
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "finish"):
        experiment.finish()
    elif hasattr(experiment, "add_image") and hasattr(experiment, "close"):
        experiment.close()


def log_images(logger, images: Mapping[str, np.ndarray], step: int) -> list[str]:
    """Log RGB images [H, W, 3] uint8 (name -> image) with the loggers that show images:
    TensorBoard (``add_image``) and wandb (``wandb.Image``); the csv logger keeps scalars only,
    so nothing is logged there (report.html holds the same pictures). Returns the names logged."""
    if logger is None or not images:
        return []
    from torchrl.record.loggers import TensorboardLogger, WandbLogger

    if isinstance(logger, TensorboardLogger):
        for name, image in images.items():
            logger.experiment.add_image(name, np.asarray(image), global_step=step, dataformats="HWC")
        return list(images)
    if isinstance(logger, WandbLogger):
        import wandb

        logger.log_metrics({name: wandb.Image(np.asarray(image)) for name, image in images.items()}, step=step)
        return list(images)
    return []


def write_report_html(report: DictConfig, out_dir: Path, evaluation, title: str, *, logger=None, step: int = 0, **gallery):
    """report.html beside report.md when ``report.html`` (configs ``report`` group;
    :func:`idol_rl.viz.report.write_html_report` with ``report.gallery`` scenes per gallery row
    at ``report.dpi``, ``gallery``: its other arguments), its pictures logged as images at
    ``step`` (:func:`log_images`). Prints the added seconds; returns the
    :class:`idol_rl.viz.report.HTMLReport`, or None when off."""
    if not bool(report.html):
        return None
    from idol_rl.viz.report import write_html_report

    written = write_html_report(out_dir, evaluation, title, gallery=int(report.gallery), dpi=int(report.dpi), **gallery)
    logged = log_images(logger, written.images, step)
    notes = "".join(f"; {n}" for n in written.notes)
    print(f"wrote {written.path} in {written.seconds:.1f} s ({len(written.images)} pictures{', logged as images' if logged else ''}{notes})",
          flush=True)
    return written


def log_scalars(logger, values: dict[str, float], step: int) -> None:
    if logger is None:
        return
    for k, v in values.items():
        logger.log_scalar(k, float(v), step=step)


def flat_config(tree: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b.c": value}`` of a nested configuration (mappings only; lists are values)."""
    if isinstance(tree, Mapping):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(flat_config(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: tree}


def config_differences(stored: Mapping[str, Any], wanted: Mapping[str, Any] | DictConfig,
                       ignore: Iterable[str] = ()) -> tuple[list[str], list[str]]:
    """How a stored run configuration differs from ``wanted``: ``key: stored -> wanted`` lines
    for the keys both hold with different values, and the keys only one of them holds.
    ``ignore`` names keys not compared (a name ending in ``.`` stands for every key under it);
    ``data.root`` is compared as an absolute path (runs store it absolute)."""
    if isinstance(wanted, DictConfig):
        wanted = OmegaConf.to_container(wanted, resolve=True)
    have, want = flat_config(json.loads(json.dumps(stored, default=str))), flat_config(json.loads(json.dumps(wanted, default=str)))
    for flat in (have, want):
        if isinstance(flat.get("data.root"), str):
            flat["data.root"] = str(Path(flat["data.root"]).resolve())
    skip = tuple(ignore)

    def compared(key: str) -> bool:
        return not any(key == i or (i.endswith(".") and key.startswith(i)) for i in skip)

    both = sorted(k for k in set(have) & set(want) if compared(k))
    changed = [f"{k}: {have[k]!r} -> {want[k]!r}" for k in both if have[k] != want[k]]
    return changed, sorted(k for k in set(have) ^ set(want) if compared(k))


#: keys a resume may change: how the run is watched and where it runs, not what it computes
#: (the evaluation after training reads ``eval.*`` afresh; the collector's transport gives the same
#: batches on either backend, tests/collectors/test_ray.py)
RESUME_FREE = ("resume", "resume_changes", "progress", "logger", "threads", "device", "data.workers", "train.log_every",
               "train.checkpoint_every", "eval.", "report.", "collector.backend", "collector.ray.")


def check_resume(saved: Mapping[str, Any] | None, cfg: DictConfig, run_dir: Path, step: int, *, record: bool = True) -> list[str]:
    """Refuse (ValueError, naming the keys) a resume whose training configuration differs from
    the checkpoint's ``saved`` one, unless ``cfg.resume_changes``: then the changes are
    returned (the caller applies the new values from the resumed step on) and, with
    ``record`` (the main process), appended to ``run_dir/resumes.json``. Every process of a
    distributed run calls it, so all of them refuse together."""
    if saved is None:
        print(f"note: the checkpoint in '{run_dir}' stores no run configuration (an older idol-rl); resuming unchecked", flush=True)
        return []
    changed, unmatched = config_differences(saved, cfg, RESUME_FREE)
    changes = changed + [f"{k}: only in {'the checkpoint' if k in flat_config(saved) else 'this command'}" for k in unmatched]
    if changes and not bool(cfg.resume_changes):
        shown = "; ".join(changes[:6]) + ("; ..." if len(changes) > 6 else "")
        raise ValueError(f"resume=true: the configuration differs from the checkpoint's in '{run_dir}' ({shown}); resume "
                         "with the checkpoint's values, or pass resume_changes=true to continue with the new ones "
                         "(recorded in resumes.json)")
    if changes and record:
        log = run_dir / "resumes.json"
        records = json.loads(log.read_text()) if log.is_file() else []
        dump_json(log, [*records, {"step": int(step), "changes": changes}])
        print(f"resuming at step {step} with changed configuration (recorded in {log}): {changes}", flush=True)
    return changes


def reapply_hyperparameters(opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LambdaLR,
                            fresh: list[dict[str, Any]]) -> None:
    """After loading a checkpoint's optimizer and scheduler states, put back the hyperparameters
    the current configuration built (``fresh``: each param group's options, taken before the
    load): its lr, weight decay and schedule (whose length the scheduler's factor closes over)
    apply from the resumed step on."""
    for group, new in zip(opt.param_groups, fresh, strict=True):
        group.update({k: v for k, v in new.items() if k not in ("params", "lr")})
    sched.base_lrs = [g["initial_lr"] for g in fresh]
    for group, base, factor in zip(opt.param_groups, sched.base_lrs, sched.lr_lambdas, strict=True):
        group["lr"] = base * factor(sched.last_epoch)
    sched._last_lr = [g["lr"] for g in opt.param_groups]


def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> Path:
    """Write run_dir/checkpoint.pt atomically (a killed run leaves the previous one whole), every
    tensor on the CPU (:func:`idol_rl.device.cpu_state`): a GPU run's checkpoint loads
    on a machine without one."""
    state = cpu_state(state)
    return atomic_write(run_dir / CHECKPOINT, lambda f: torch.save(state, f))


def checkpoint_file(path: str | os.PathLike) -> Path:
    """The checkpoint file of a run folder (``RUN/checkpoint.pt``) or of a checkpoint path."""
    path = Path(path)
    return path / CHECKPOINT if path.is_dir() else path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    path = checkpoint_file(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at '{path}'")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "unsupported global" in str(err).lower():  # a pickle of objects the weights-only loader refuses
            raise ValueError(f"checkpoint '{path}' holds objects other than tensors and plain data, so it is not loaded "
                             f"(torch.load(weights_only=True) only). A checkpoint of idol-rl before 2026-12-16 pickled numpy's "
                             f"RNG state; continue such a run with the version that wrote it, or retrain. ({err})".replace("\n", " ")) from None
        damage = err
    except Exception as err:  # truncated or damaged bytes fail in many ways inside torch.load (RuntimeError, EOFError, IndexError, ...)
        damage = err
    raise ValueError(f"checkpoint '{path}' is not a readable torch checkpoint: truncated or corrupted ({type(damage).__name__})")


def rng_state() -> dict[str, Any]:
    """Every RNG's state as tensors and plain data (a checkpoint must load with weights_only=True);
    the CUDA generators' too once CUDA is in use (a GPU run's dropout draws from them)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"name": str(name), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "python": {"version": int(version), "internal": list(internal), "gauss": gauss}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])  # a GPU run resumed on as many GPUs (a CPU resume has no CUDA draws)


class Throughput:
    """Scenes per second over the steps since the last reading."""

    def __init__(self):
        self.t, self.n = time.perf_counter(), 0

    def add(self, n: int) -> None:
        self.n += n

    def read(self) -> float:
        now = time.perf_counter()
        rate = self.n / max(now - self.t, 1e-9)
        self.t, self.n = now, 0
        return rate


def dump_json(path: Path, data: Any) -> None:
    from idol_rl.data.dataset import atomic_write_text

    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
