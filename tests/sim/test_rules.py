"""Known answers for each scoring rule on hand-built scenes (SCORER.md section 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from idol_rl.data.keys import AreaKind, ObjectClass
from idol_rl.sim import PDMScorer
from tests.sim.builders import LANE_WIDTH, SceneBuilder, constant_plan, junction, polyline, stack_scenes, straight_road


def score(version, builders, plans, **kw):
    """Score plans [K, 8, 3] (same for every scene) on the scenes of ``builders``."""
    scenes = stack_scenes(builders if isinstance(builders, list) else [builders])
    plans = torch.stack(plans) if isinstance(plans, list) else plans
    trajs = plans[None].expand(scenes.batch_size[0], -1, -1, -1).contiguous()
    return PDMScorer(version)(scenes, trajs, **kw)


# --------------------------------------------------------------------------------------
# NC
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", ["v1", "v2"])
def test_head_on_collision_is_nc_zero(version):
    bd = straight_road(10.0, lanes=1)
    bd.add_object(45.0, 0.0, math.pi, 10.0)  # oncoming car in the ego lane
    out = score(version, bd, [constant_plan(10.0)])
    assert out["nc"].item() == 0.0
    assert out[{"v1": "pdms", "v2": "epdms"}[version]].item() == 0.0


def test_cone_hit_is_half():
    bd = straight_road(10.0, lanes=1)
    bd.add_object(30.0, 0.0, 0.0, 0.0, size=(0.5, 0.5, 0.8), cls=ObjectClass.TRAFFIC_CONE, is_agent=False)
    out = score("v1", bd, [constant_plan(10.0), constant_plan(10.0, -3.0)])
    assert out["nc"][0, 0].item() == 0.5  # drives through the cone
    assert out["nc"][0, 1].item() == 1.0  # brakes to a stop ~17 m ahead, front bumper at ~21 m


def test_rear_ended_while_stopped_is_not_at_fault():
    bd = straight_road(0.0, lanes=1)
    bd.add_object(-25.0, 0.0, 0.0, 10.0)  # a car from behind runs into the standing ego
    out = score("v1", bd, [constant_plan(0.0)])
    assert out["nc"].item() == 1.0
    assert out["ttc"].item() == 1.0  # a standing ego is never TTC-at-fault


def _side_swipe(builder: SceneBuilder) -> None:
    """A car alongside the ego (same speed) drifting from the left into its flank."""
    t = (np.arange(66) - 15) * 0.1
    x = 10.0 * t + 1.461  # beside the ego box centre
    y = np.clip(4.5 - 1.5 * np.maximum(t, 0), 1.9, None)
    pose = np.stack([x, y, np.zeros_like(t)], -1)
    vel = np.stack([np.full_like(t, 10.0), np.where((t > 0) & (y > 1.9), -1.5, 0.0)], -1)
    builder.add_object_log(pose, vel, size=(4.5, 2.0, 1.6))


def test_lateral_contact_inside_one_lane_is_not_at_fault():
    bd = straight_road(10.0, lanes=2)  # ego lane y in [-1.75, 1.75]
    _side_swipe(bd)
    out = score("v1", bd, [constant_plan(10.0)])
    assert out["nc"].item() == 1.0


def test_lateral_contact_while_straddling_lanes_is_at_fault():
    bd = SceneBuilder(10.0)
    for y in (-LANE_WIDTH / 2, LANE_WIDTH / 2, 3 * LANE_WIDTH / 2):  # ego straddles two lanes
        bd.add_lane(polyline((-40.0, y), (160.0, y)), LANE_WIDTH)
    bd.set_route(polyline((-40.0, -LANE_WIDTH / 2), (160.0, -LANE_WIDTH / 2)))
    _side_swipe(bd)
    out = score("v1", bd, [constant_plan(10.0)])
    assert out["nc"].item() == 0.0


# --------------------------------------------------------------------------------------
# DAC, DDC, TLC
# --------------------------------------------------------------------------------------
def test_corner_off_road_is_dac_zero():
    bd = straight_road(10.0, lanes=1)
    # heading 3 deg to the left: the front-left corner leaves the 3.5 m lane after ~1 s
    out = score("v1", bd, [constant_plan(10.0), constant_plan(10.0, heading=0.03)])
    assert out["dac"][0].tolist() == [1.0, 0.0]


@pytest.mark.parametrize(("speed", "expected"), [(1.5, 1.0), (2.7, 0.5), (6.4, 0.0)])
def test_wrong_way_driving(speed, expected):
    """Ego in a lane of the opposite direction (not on route): oncoming progress within the
    1 s window is ~1.1 x speed: 1.65 m -> 1, ~3 m -> 0.5, ~7 m -> 0."""
    bd = SceneBuilder(speed)
    bd.add_lane(polyline((120.0, 0.0), (-40.0, 0.0)), LANE_WIDTH, on_route=False)
    bd.add_lane(polyline((-40.0, -LANE_WIDTH), (120.0, -LANE_WIDTH)), LANE_WIDTH, on_route=True)
    bd.set_route(polyline((-40.0, -LANE_WIDTH), (120.0, -LANE_WIDTH)))
    out = score("v2", bd, [constant_plan(speed)])
    assert out["ddc"].item() == expected


def test_wrong_way_inside_an_intersection_is_not_counted():
    bd = SceneBuilder(6.4)
    bd.add_lane(polyline((120.0, 0.0), (-40.0, 0.0)), LANE_WIDTH, on_route=False)
    bd.add_area([(-40.0, -3.0), (120.0, -3.0), (120.0, 3.0), (-40.0, 3.0)], AreaKind.INTERSECTION)
    bd.set_route(polyline((-40.0, -LANE_WIDTH), (120.0, -LANE_WIDTH)))
    out = score("v2", bd, [constant_plan(6.4)])
    assert out["ddc"].item() == 1.0


def test_red_light_crossing_is_tlc_zero():
    plans = [constant_plan(8.0), constant_plan(3.0, -1.5)]  # through the junction / stop before it
    red = score("v2", junction(8.0, red=True), plans)
    green = score("v2", junction(8.0, red=False), plans)
    assert red["tlc"][0].tolist() == [0.0, 1.0]
    assert green["tlc"][0].tolist() == [1.0, 1.0]
    assert red["dac"][0].tolist() == [1.0, 1.0]  # the intersection polygon is drivable


# --------------------------------------------------------------------------------------
# Comfort, LK, EP, TTC
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("version,key", [("v1", "comfort"), ("v2", "hc")])
def test_hard_brake_is_uncomfortable(version, key):
    bd = straight_road(10.0, lanes=1)
    out = score(version, bd, [constant_plan(10.0), constant_plan(10.0, -1.0), constant_plan(10.0, -7.0)])
    assert out[key][0].tolist() == [1.0, 1.0, 0.0]


def test_lane_offset_held_is_lk_zero():
    bd = straight_road(10.0, lanes=2)
    out = score("v2", bd, [constant_plan(10.0), constant_plan(10.0, y=0.3), constant_plan(10.0, y=0.9)])
    assert out["lk"][0].tolist() == [1.0, 1.0, 0.0]


def test_lane_offset_inside_an_intersection_is_skipped():
    bd = straight_road(10.0, lanes=2)
    bd.add_area([(-40.0, -1.75), (160.0, -1.75), (160.0, 5.25), (-40.0, 5.25)], AreaKind.INTERSECTION)
    out = score("v2", bd, [constant_plan(10.0, y=0.9)])
    assert out["lk"].item() == 1.0


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_ep_against_pdm_closed(version):
    bd = straight_road(10.0, lanes=1)
    scorer = PDMScorer(version)
    scenes = stack_scenes([bd])
    pdm = scorer.pdm_closed(scenes)  # [1, 8, 3]
    plans = torch.stack([pdm[0], constant_plan(5.0), constant_plan(20.0)])[None]
    out = scorer(scenes, plans, pdm_closed=pdm)
    prog = out["progress"][0]
    assert out["ep"][0, 0].item() == pytest.approx(1.0)
    assert out["ep"][0, 1].item() == pytest.approx(prog[1].item() / prog[0].item(), rel=1e-5)
    assert out["ep"][0, 2].item() == 1.0  # faster than PDM-Closed: normalised by itself
    assert torch.equal(out["pdm_closed_trajectory"][0, 0], pdm[0])


def test_ep_is_one_when_nobody_progresses():
    bd = straight_road(0.0, lanes=1)
    out = score("v2", bd, [constant_plan(0.0)], pdm_closed=constant_plan(0.0)[None])
    assert out["progress"].item() < 5.0
    assert out["ep"].item() == 1.0


def test_v1_ep_zero_when_multiplier_zero():
    bd = straight_road(10.0, lanes=1)
    bd.add_object(25.0, 0.0, 0.0, 0.0)  # parked car ahead in the lane
    out = score("v1", bd, [constant_plan(10.0)])
    assert out["nc"].item() == 0.0
    assert out["ep"].item() == 0.0


def test_ttc_ahead_vs_behind():
    # Gaps of 9.4 m closing at 2 m/s: no contact within 4 s (NC 1), but boxes projected
    # 0.9 s ahead overlap from t = 3.8 s (v1 looks at objects up to t = 4.9 s). The ego is slow (3 m/s)
    # so that the car behind stays behind its rear axle in every projection: NAVSIM measures
    # the angle from the unprojected rear axle to the object at t + dt.
    ahead = straight_road(3.0, lanes=1)
    ahead.add_object(4.049 + 9.4 + 2.25, 0.0, 0.0, 1.0)  # slower car ahead
    behind = straight_road(3.0, lanes=1)
    behind.add_object(-1.127 - 9.4 - 2.25, 0.0, 0.0, 5.0)  # faster car behind
    out = score("v1", [ahead, behind], [constant_plan(3.0)])
    assert out["nc"][:, 0].tolist() == [1.0, 1.0]
    assert out["ttc"][:, 0].tolist() == [0.0, 1.0]
