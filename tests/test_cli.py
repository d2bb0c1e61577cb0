"""The idol-rl command: sub-commands, strict hydra overrides, generate end to end."""

from __future__ import annotations

import pytest

from idol_rl.cli import COMMANDS, compose, config_dir, main
from idol_rl.data import load_scenes


def test_help_lists_every_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)
    assert main([]) == 2


def test_unknown_subcommand_and_keys_are_errors(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown sub-command 'frobnicate'" in capsys.readouterr().err
    assert main(["generate", "num_scense=3"]) == 2
    assert "num_scense" in capsys.readouterr().err
    assert main(["generate", "+extra=1"]) == 2
    assert "unknown configuration key(s) ['extra']" in capsys.readouterr().err


def test_score_weight_maps_take_new_metric_names_and_nothing_else_does():
    """The fusion's metric -> weight maps (OPEN_MAPPINGS) may gain and lose keys by override, so
    a v2 metric set can be written on the command line; any other appended key is refused."""
    from idol_rl.cli import ConfigKeyError

    cfg = compose("pretrain", ["model.reward.metric_set=v2", "~model.reward.score.sum.comfort", "+model.reward.score.sum.lk=3.0",
                               "+model.reward.score.log.tlc=0.1"])
    assert dict(cfg.model.reward.score.sum) == {"ttc": 5.0, "ep": 5.0, "lk": 3.0} and cfg.model.reward.score.log.tlc == 0.1
    with pytest.raises(ConfigKeyError, match=r"unknown configuration key\(s\) \['model.reward.scores'\]"):
        compose("pretrain", ["+model.reward.scores=1"])
    with pytest.raises(ConfigKeyError, match=r"\['model.reward.score.sum_weights'\]"):
        compose("pretrain", ["+model.reward.score.sum_weights=1"])


def test_every_command_config_composes():
    for name in COMMANDS:
        assert (config_dir() / f"{name}.yaml").is_file(), f"configs/{name}.yaml missing"
        compose(name)


def test_world_scene_block_matches_scene_config():
    from idol_rl.worlds.config import scene_config
    from idol_rl.worlds.highway import SceneConfig

    assert scene_config(compose("generate").world) == SceneConfig()
    cfg = compose("generate", ["world.scene.max_objects=7"])
    assert scene_config(cfg.world).max_objects == 7


def test_generate_writes_a_valid_dataset_and_prints_a_table(tmp_path, capsys):
    out = tmp_path / "ds"
    code = main(["generate", "num_scenes=3", f"out={out}", "workers=1", "progress=false", "split=val",
                 "world.families=[intersection]", "world.scene.max_objects=12"])
    assert code == 0
    text = capsys.readouterr().out
    assert "| intersection | 3 |" in text and "expert off-road" in text and f"wrote {out}" in text
    scenes = load_scenes(out)
    assert scenes.shape == (3,) and scenes["world", "objects", "pose"].shape[1] == 12
    assert (scenes["meta", "split"] == 1).all() and (scenes["meta", "family"] == 3).all()
    assert main(["generate", "num_scenes=3", f"out={out}", "workers=1", "progress=false"]) == 1
    assert "exists; pass overwrite=true" in capsys.readouterr().err


def test_bad_values_name_the_key(capsys):
    assert main(["generate", "split=nope", "num_scenes=1", "progress=false"]) == 1
    assert "key 'split' must be one of ['train', 'val', 'test', 'hard'], got 'nope'" in capsys.readouterr().err
    assert main(["generate", "world.families=[swamp]", "num_scenes=1", "progress=false"]) == 1
    assert "world.families: 'swamp'" in capsys.readouterr().err


def test_each_command_has_help_listing_its_keys(capsys):
    """Issue 13 defect 8: `idol-rl <command> --help` was a hydra lexer error."""
    for name in COMMANDS:
        assert main([name, "--help"]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: idol-rl {name}") and (config_dir() / f"{name}.yaml").read_text() in out
    assert main(["pretrain", "train.nonsense=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown configuration key 'train.nonsense'" in err and "+train" not in err



@pytest.mark.parametrize(("command", "args", "named"), [
    ("pretrain", ["train.steps=-5"], "key 'train.steps' must be >= 1, got -5"),
    ("pretrain", ["train.steps=abc"], "key 'train.steps': Value 'abc'"),
    ("pretrain", ["data.test_scenes=0"], "key 'data.test_scenes' must be >= 1"),
    ("pretrain", ["logger=mlflow"], "key 'logger' must be one of ['wandb', 'csv', 'tensorboard', 'none']"),
    ("pretrain", ["report.gallery=-1"], "key 'report.gallery' must be >= 0, got -1"),
    ("pretrain", ["report.html=maybe"], "key 'report.html'"),
    ("finetune", ["checkpoint=nowhere", "report.dpi=5"], "key 'report.dpi' must be >= 10, got 5"),
    ("eval", ["checkpoint=nowhere", "report.gallery=abc"], "key 'report.gallery': Value 'abc'"),
    ("pretrain", ["train.min_lr_ratio=2"], "key 'train.min_lr_ratio' must be <= 1.0"),
    ("pretrain", ["model.d_model=abc"], "d_model"),
    ("finetune", ["checkpoint=nowhere", "collector.batch_size=0"], "key 'collector.batch_size' must be >= 1"),
    ("generate", ["num_scenes=0"], "key 'num_scenes' must be >= 1"),
    ("generate", ["split=dev"], "key 'split' must be one of"),
    ("pretrain", ["device=foo"], "key 'device' must be one of auto | cpu | cuda | cuda:N, got 'foo'"),
    ("finetune", ["checkpoint=nowhere", "device=gpu"], "key 'device' must be one of auto | cpu | cuda | cuda:N, got 'gpu'"),
    ("eval", ["checkpoint=nowhere", "device=cuda:x"], "key 'device' must be one of auto | cpu | cuda | cuda:N, got 'cuda:x'"),
    ("eval", ["checkpoint=nowhere", "backend=spark"], "key 'backend' must be one of ['local', 'ray'], got 'spark'"),
    ("eval", ["checkpoint=nowhere", "workers=0"], "key 'workers' must be >= 1, got 0"),
    ("eval", ["checkpoint=nowhere", "ray.max_retries=-1"], "key 'ray.max_retries' must be >= 0, got -1"),
    ("eval", ["checkpoint=nowhere", "shard_size=20"], "key 'shard_size' must be a multiple of batch_size=16 (a shard is whole scoring batches), got 20"),
])
def test_bad_values_are_refused_before_any_work_naming_the_key(tmp_path, capsys, command, args, named):
    """Issue 13 defect 7: train.steps=-5 was accepted, train.steps=abc failed after the data
    preparation and left a run folder that blocked the retry."""
    paths = {"pretrain": [f"run_dir={tmp_path / 'run'}", f"data.root={tmp_path / 'data'}"],
             "finetune": [f"run_dir={tmp_path / 'run'}"], "generate": [f"out={tmp_path / 'data'}"], "eval": [f"out={tmp_path / 'eval'}"]}[command]
    assert main([command, *args, *paths]) == 1
    assert named in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing written: the retry is not blocked
