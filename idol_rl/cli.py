"""The ``idol-rl`` command: ``idol-rl SUBCOMMAND [key=value ...]`` (the entry of the command
layer, :mod:`idol_rl.commands`; the library never imports it).

Each sub-command has a hydra configuration ``configs/<name>.yaml``; overrides are strict
(an unknown key is an error, as hydra's struct mode makes it). Sub-commands are looked up
in :data:`COMMANDS`, which maps a name to ``"module:function"``; the function takes the
composed ``DictConfig`` and returns an exit code (or None).
"""

from __future__ import annotations

import contextlib
import importlib
import sys

from omegaconf import DictConfig, OmegaConf

from idol_rl.paths import config_dir  # noqa: F401 - re-exported for callers of idol_rl.cli

#: sub-command -> (implementation, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("idol_rl.commands.data:generate", "generate scenes of a world into an on-disk dataset"),
    "export": ("idol_rl.commands.navsim:export", "write a dataset's scenes in NAVSIM's layout: 2 Hz log pickles and a nuPlan GeoPackage map"),
    "validate": ("idol_rl.commands.data:validate_command", "check a dataset and its caches: sizes, SHA-256, key contract, finite values"),
    "features": ("idol_rl.commands.data:features", "render camera, LiDAR and BEV targets of a dataset into its feature cache"),
    "anchors": ("idol_rl.commands.data:anchors", "k-means anchor vocabulary over a train split's expert trajectories, with coverage"),
    "cache": ("idol_rl.commands.data:cache", "score the anchor vocabulary on every scene (metric cache)"),
    "pretrain": ("idol_rl.commands.train:pretrain", "imitation pretraining end to end (data, anchors, caches, training, PDMS table)"),
    "finetune": ("idol_rl.commands.train:finetune", "reward fine-tuning: collector runs the planner, online scores feed the objective"),
    "eval": ("idol_rl.commands.evaluate:eval_command", "PDMS table of a trained planner and the baselines on its test split"),
    "sweep": ("idol_rl.commands.sweep:sweep", "N seeds of pretrain (and finetune) on the same data: means, 95% intervals, paired differences"),
    "viz": ("idol_rl.commands.viz:viz", "pictures of a trained run: BEV scenes with candidates, planner internals, training curves, sub-metrics"),
    "ablate": ("idol_rl.commands.ablate:ablate", "the paper's ablations as model switches, N seeds each, one table with 95% intervals"),
}


#: mappings whose keys are data, not configuration: metric -> weight of the score fusion (the
#: model config checks that each names a head of its metric set). ``+KEY.name=value`` may add a
#: key under them (and ``~KEY.name`` drop one), so a v2 metric set can be written as overrides:
#: ``model.reward.metric_set=v2 ~model.reward.score.sum.comfort +model.reward.score.sum.lk=3.0 ...``
OPEN_MAPPINGS = ("model.reward.score.log", "model.reward.score.sum")


def compose(name: str, overrides: list[str] | None = None) -> DictConfig:
    """Compose ``configs/<name>.yaml`` with hydra ``key=value`` overrides (strict: an appended
    ``+key`` is refused unless it lies under one of :data:`OPEN_MAPPINGS`)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        cfg = hydra_compose(config_name=name, overrides=list(overrides or []))
        if any(o.lstrip().startswith("+") for o in overrides or []):
            # hydra's `+key=value` appends keys; nothing would read them, so refuse them too
            base = hydra_compose(config_name=name, overrides=[o for o in overrides if "/" in o.split("=")[0] and not o.startswith("+")])
            extra = sorted(k for k in _leaf_keys(cfg) - _leaf_keys(base) if not k.startswith(tuple(m + "." for m in OPEN_MAPPINGS)))
            if extra:
                raise ConfigKeyError(f"unknown configuration key(s) {extra} for `idol-rl {name}`")
    OmegaConf.set_struct(cfg, True)
    return cfg


class ConfigKeyError(KeyError):
    """A configuration names a key that no code reads."""


def _leaf_keys(cfg, prefix: str = "") -> set[str]:
    out = set()
    for k, v in cfg.items():
        name = f"{prefix}{k}"
        out |= _leaf_keys(v, name + ".") if isinstance(v, DictConfig) else {name}
    return out


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: idol-rl SUBCOMMAND [key=value ...]", "", "sub-commands:"]
    lines += [f"  {n.ljust(width)}  {h}" for n, (_, h) in COMMANDS.items()]
    lines += ["", "`idol-rl SUBCOMMAND --help` lists its keys; `idol-rl SUBCOMMAND --cfg` prints the configuration that would run."]
    return "\n".join(lines)


def command_help(name: str) -> str:
    """``idol-rl NAME --help``: the command's line, then its configuration file, whose comments
    document every key (and the config groups it composes)."""
    text = (config_dir() / f"{name}.yaml").read_text()
    return (f"usage: idol-rl {name} [key=value ...] [--cfg]\n\n{COMMANDS[name][1]}.\n\n"
            f"Keys, defaults and what they do (configs/{name}.yaml; set any with key=value, nested as a.b=value):\n\n{text}")


def _explain(err: Exception, name: str) -> str:
    """Hydra's error, with its hint to append a key with ``+key`` (which idol-rl refuses: no
    code would read it) replaced by the plain fact."""
    import re

    found = re.match(r"Could not override '([^']+)'", str(err))
    if found and "To append to your config use +" in str(err):
        return f"unknown configuration key '{found.group(1)}' for `idol-rl {name}` (every key: `idol-rl {name} --help`)"
    return str(err)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    name, overrides = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"idol-rl: unknown sub-command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    if any(o in ("-h", "--help") for o in overrides):
        with contextlib.suppress(BrokenPipeError):  # `idol-rl NAME --help | head`
            print(command_help(name))
        return 0
    show = "--cfg" in overrides
    overrides = [o for o in overrides if o != "--cfg"]
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        cfg = compose(name, overrides)
    except (HydraException, OmegaConfBaseException, ConfigKeyError) as err:
        print(f"idol-rl {name}: bad configuration: {_explain(err, name)}", file=sys.stderr)
        return 2
    if show:
        print(OmegaConf.to_yaml(cfg))
        return 0
    target, _ = COMMANDS[name]
    module, func = target.split(":")
    previous = _terminate_as_exit()
    try:
        code = getattr(importlib.import_module(module), func)(cfg)
    except (ValueError, FileExistsError, FileNotFoundError) as err:
        # bad input from the user: one clear line, no traceback
        print(f"idol-rl {name}: error: {err}", file=sys.stderr)
        return 1
    finally:
        _restore(previous)
    return int(code or 0)


def _terminate_as_exit() -> dict:
    """SIGTERM (``kill``, a scheduler's timeout) and SIGHUP raise SystemExit in the main thread
    instead of ending the process on the spot, so every ``finally`` runs: temporary folders
    are removed and worker pools terminated, as on Ctrl-C. Returns the handlers replaced."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    return {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGHUP)}


def _restore(handlers: dict) -> None:
    import signal

    for sig, handler in handlers.items():
        signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
