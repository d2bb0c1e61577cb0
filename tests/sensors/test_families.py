"""Every sensor on a scene of every family of the highway world (the session's family_scenes)."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data.keys import Family
from idol_rl.sensors import (
    BEVConfig,
    CameraConfig,
    LidarConfig,
    SensorConfig,
    ego_status,
    render_features,
    simulate_lidar,
)
from idol_rl.sensors.bev import CENTERLINE, EGO, ROAD
from idol_rl.sensors.lidar import HIT_KERB, HIT_OBJECT

SMALL = SensorConfig(
    lidar=LidarConfig(azimuth_resolution_deg=1.0, num_beams=24),
    camera=CameraConfig(size=(48, 192), map_resolution_m=0.25),
    bev=BEVConfig(resolution_m=0.5),
)


@pytest.mark.parametrize("family", list(Family), ids=lambda f: f.name.lower())
def test_sensors_on_every_family(family_scenes, family):
    scene = family_scenes[family_scenes["meta", "family"] == int(family)][0]
    out = render_features(scene, SMALL)
    cam, lidar, bev = out["obs", "camera"], out["obs", "lidar"], out["target", "bev_semantic"]
    assert cam.shape == (3, 48, 192) and cam.float().std() > 10  # a picture, not a flat colour
    assert lidar.shape == (1, 256, 256) and 0 <= lidar.min() and lidar.max() <= 1
    # the expert drives on the road: the ego box, with road just ahead of its bumper (x ~ 4.3 m)
    assert bev[4, 64] == EGO
    assert torch.isin(bev[8:10, 62:66], torch.tensor([ROAD, CENTERLINE])).all(), f"{family.name}: no road ahead of the ego"
    assert torch.equal(ego_status(scene), scene["obs", "ego_status"])
    scan = simulate_lidar(scene, SMALL.lidar)
    near = scene["world", "objects", "valid"][:, 15] & (scene["world", "objects", "pose"][:, 15, :2].norm(dim=-1) < 30)
    if near.any():
        assert (scan.kind == HIT_OBJECT).any()
    assert (scan.kind == HIT_KERB).any()
