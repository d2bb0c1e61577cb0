"""A tiny world for the pictures: two generated scenes (a dense highway and an intersection,
with its area polygons and traffic lights) with the features an idol_small planner reads,
that planner (untrained, arc anchors), and the v1 scorer."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data.keys import Family, Split


@pytest.fixture(scope="session")
def viz_world():
    from idol_rl.sensors.features import configured_sensors, render_features
    from idol_rl.sim import PDMScorer
    from idol_rl.trainers.common import sensor_overrides
    from idol_rl.worlds.highway import generate_scene
    from tests.modules.helpers import build

    planner = build("idol_small").eval()
    sensors = configured_sensors(sensor_overrides(planner.config_dict()))
    scenes = torch.stack([generate_scene(i, Split.TEST, seed=21, families=[f]) for i, f in enumerate((Family.HIGHWAY_DENSE, Family.INTERSECTION))])
    features = torch.stack([render_features(scenes[i], sensors) for i in range(2)])
    batch = scenes.clone()
    batch.update(features)
    return {"batch": batch, "planner": planner, "scorer": PDMScorer("v1"), "sensors": sensors}


def sideways(batch, metres: float = 40.0) -> torch.Tensor:
    """A plan [B, 8, 3] that slides ``metres`` to the left over 4 s: it leaves any road."""
    plan = torch.zeros(batch.shape[0], 8, 3)
    plan[..., 1] = torch.linspace(metres / 8, metres, 8)
    return plan
