"""ego_status: the 8 numbers the highway world writes, rebuilt from the world keys."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data.keys import CURRENT_INDEX
from idol_rl.sensors import SensorInputError, ego_status


def test_equals_what_the_highway_world_writes(scene, known_scene):
    batch = torch.stack([scene, known_scene])
    for s in (scene, batch):
        assert torch.equal(ego_status(s), s["obs", "ego_status"])


def test_layout_command_velocity_acceleration(scene):
    s = scene.clone()
    s["world", "route", "command"] = torch.tensor(2)
    s["world", "ego", "velocity"][CURRENT_INDEX] = torch.tensor([7.0, -0.5])
    s["world", "ego", "acceleration"][CURRENT_INDEX] = torch.tensor([1.5, 0.25])
    assert ego_status(s).tolist() == [0.0, 0.0, 1.0, 0.0, 7.0, -0.5, 1.5, 0.25]


def test_bad_input_names_the_key(scene):
    with pytest.raises(SensorInputError, match="'world.route.command'"):
        ego_status(scene.exclude(("world", "route", "command")))
    s = scene.clone()
    s["world", "ego", "velocity"] = torch.zeros(66, 3)
    with pytest.raises(SensorInputError, match=r"'world.ego.velocity' expected shape \[66, 2\], got \[66, 3\]"):
        ego_status(s)
    s = scene.clone()
    s["world", "route", "command"] = torch.tensor(9)
    with pytest.raises(SensorInputError, match="DrivingCommand"):
        ego_status(s)
