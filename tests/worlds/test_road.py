"""FastRoad (idol_rl/worlds/highway/road.py) must drive exactly as highway-env's own Road:
the same scenes, bit for bit, in every family (its shortcuts only skip work)."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.road import Road

from idol_rl.data.keys import Family, Split
from idol_rl.worlds.highway import scene as scene_module
from idol_rl.worlds.highway.road import FastRoad, FastRoadNetwork


@pytest.mark.parametrize("family", list(Family), ids=lambda f: f.name.lower())
def test_fast_road_drives_exactly_as_highway_env(family, monkeypatch):
    seed = 1000 + int(family)
    fast = scene_module.simulate_scene(seed, family, Split.TRAIN)
    monkeypatch.setattr(scene_module, "FastRoad", Road)
    plain = scene_module.simulate_scene(seed, family, Split.TRAIN)
    assert fast.keys() == plain.keys()
    for key in fast:
        np.testing.assert_array_equal(fast[key], plain[key], err_msg=key, strict=True)


def test_fast_network_answers_as_highway_env_everywhere():
    """Closest-lane queries from points and headings all over a roundabout-and-straights
    network (straight and circular lanes): the same lane index as RoadNetwork's."""
    live = scene_module.LiveWorld(7, Family.ROUNDABOUT, Split.TRAIN)
    network = live.road.network
    assert isinstance(network, FastRoadNetwork) and isinstance(live.road, FastRoad)
    rng = np.random.default_rng(0)
    starts = np.array([lane.position(0.0, 0.0) for lane in (network.get_lane(i) for i in scene_module.lane_indices(network))])
    points = starts[rng.integers(len(starts), size=400)] + rng.normal(scale=15.0, size=(400, 2))
    for p, h in zip(points, rng.uniform(-4, 4, size=400), strict=True):
        for heading in (None, float(h)):
            expected = super(FastRoadNetwork, network).get_closest_lane_index(p, heading)
            assert network.get_closest_lane_index(p, heading) == expected, (p, heading)
