"""The idol-rl command: sub-commands, strict hydra overrides, generate end to end."""

from __future__ import annotations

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


def test_every_command_config_composes():
    for name in COMMANDS:
        assert (config_dir() / f"{name}.yaml").is_file(), f"configs/{name}.yaml missing"
        compose(name)


def test_world_scene_block_matches_scene_config():
    from idol_rl.worlds.commands import scene_config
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
    assert "split='nope' is not one of" in capsys.readouterr().err
    assert main(["generate", "world.families=[swamp]", "num_scenes=1", "progress=false"]) == 1
    assert "world.families: 'swamp'" in capsys.readouterr().err
