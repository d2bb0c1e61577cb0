"""Sensor fixtures: one generated highway scene and a "known" scene edited from it."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data.keys import ObjectClass


@pytest.fixture(scope="session")
def scene():
    """A generated highway-dense scene (batch size []), read-only by convention."""
    from idol_rl.data.keys import Family
    from idol_rl.worlds.highway import generate_scene

    return generate_scene(0, seed=5, families=[Family.HIGHWAY_SPARSE])


def with_objects(scene, boxes: list[tuple[float, float, float, float, float, float, int]]):
    """A copy of ``scene`` whose objects are exactly ``boxes``: (x, y, heading, length, width,
    height, ObjectClass), static and valid at every log step; the other slots are padding."""
    s = scene.clone()
    m = s["world", "objects", "pose"].shape[0]
    assert len(boxes) <= m
    for key in (("world", "objects", "pose"), ("world", "objects", "velocity"), ("world", "objects", "size")):
        s[key] = torch.zeros_like(s[key])
    s["world", "objects", "valid"] = torch.zeros_like(s["world", "objects", "valid"])
    s["world", "objects", "class"] = torch.zeros_like(s["world", "objects", "class"])
    s["world", "objects", "is_agent"] = torch.zeros_like(s["world", "objects", "is_agent"])
    for i, (x, y, h, length, width, height, cls) in enumerate(boxes):
        s["world", "objects", "pose"][i] = torch.tensor([x, y, h])
        s["world", "objects", "size"][i] = torch.tensor([length, width, height])
        s["world", "objects", "class"][i] = int(cls)
        s["world", "objects", "is_agent"][i] = cls in (ObjectClass.VEHICLE, ObjectClass.PEDESTRIAN, ObjectClass.BICYCLE)
        s["world", "objects", "valid"][i] = True
    return s


#: a 4 m x 2 m x 1.6 m car whose rear face is 10 m ahead of the rear axle, on the ego's lane axis
CAR_10M = (12.0, 0.0, 0.0, 4.0, 2.0, 1.6, ObjectClass.VEHICLE)


@pytest.fixture(scope="session")
def known_scene(scene):
    return with_objects(scene, [CAR_10M])


@pytest.fixture(scope="session")
def empty_scene(scene):
    return with_objects(scene, [])
