"""Known answers for each scoring rule on hand-built scenes (SCORER.md section 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from idol_rl.data.keys import CURRENT_INDEX, EGO_REAR_AXLE_TO_CENTER, NUM_LOG, AreaKind, ObjectClass
from idol_rl.sim import PDMScorer
from idol_rl.sim.metrics import HC_PAST_TIMES_US, NUM_HISTORY_COMFORT, past_states
from tests.sim.builders import LANE_WIDTH, SceneBuilder, constant_plan, junction, polyline, stack_scenes, straight_road
from tests.sim.reference import score_reference, score_reference_human_filtered


def score(version, builders, plans, **kw):
    """Score plans [K, 8, 3] (same for every scene) on the scenes of ``builders``, without the
    human filter (the logged human drives most of these scenes' infractions too)."""
    scenes = stack_scenes(builders if isinstance(builders, list) else [builders])
    plans = torch.stack(plans) if isinstance(plans, list) else plans
    trajs = plans[None].expand(scenes.batch_size[0], -1, -1, -1).contiguous()
    return PDMScorer(version, human_filter=False)(scenes, trajs, **kw)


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


@pytest.mark.parametrize(("creep", "nc"), [(0.03, 0.0), (0.08, 1.0)])
def test_track_stopped_threshold_is_5_cm_per_s(creep, nc):
    """A car creeping forward at ``creep`` m/s overlaps the ego's rear at t = 0 (the ego at
    10 m/s drives away from it): a rear contact, not at fault, unless the car counts as
    stopped (<= 5e-2 m/s, nuPlan v1.2 is_track_stopped): then at fault."""
    bd = straight_road(10.0, lanes=1)
    bd.add_object(-3.0, 0.0, 0.0, creep)  # 4.5 m long: front at -0.75 m, ego rear at -1.127 m
    m = score_both("v1", bd, constant_plan(10.0))
    assert m["nc"] == (nc, nc)  # a 5e-3 threshold: 1 for both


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


def test_hc_past_has_zero_yaw_rate():
    """A logged yaw rate of 1.5 rad/s on a straight past (the poses do not turn) would move the
    past accelerations to the box centre by 1.461 x 1.5^2 = 3.3 m/s^2 (> 2.40): NAVSIM's past
    ego states carry no yaw rate, so HC stays 1."""
    bd = straight_road(10.0, lanes=1)
    bd.set_ego_log(bd.ego_pose, bd.ego_vel, bd.ego_acc, yaw_rate=np.full(NUM_LOG, 1.5))
    m = score_both("v2", bd, constant_plan(10.0))
    assert m["hc"] == (1.0, 1.0)  # with the logged yaw rate: 0


def test_hc_past_is_navsims_interpolated_2hz_log():
    """HC's past is NAVSIM's: the 2 Hz frames at t = -1.5, -1.0, -0.5 and 0 s (log indices 0,
    5, 10, 15; the current frame included) interpolated linearly (heading as an angle) and
    sampled at np.arange(-1.5, 0, 0.1)[:-1]: 14 samples, t = -1.5 .. -0.2 s. The 10 Hz log
    between the frames is not read; steering, yaw rate and yaw acceleration are 0."""
    assert HC_PAST_TIMES_US == tuple(range(-1_500_000, -100_000, 100_000)) and NUM_HISTORY_COMFORT == 14
    bd = straight_road(10.0, lanes=1)
    rng = np.random.default_rng(0)
    pose, vel, acc = bd.ego_pose.copy(), bd.ego_vel.copy(), rng.normal(0, 5, (NUM_LOG, 2))  # noise between frames
    acc[[0, 5, 10, 15], 0] = [1.0, 2.0, -1.0, 3.0]
    vel[[0, 5, 10, 15], 1] = [0.0, 0.5, 0.5, 0.0]
    pose[[0, 5, 10, 15], 2] = [3.0, -3.1, -3.0, -3.0]  # across +-pi: through pi, not through 0
    bd.set_ego_log(pose, vel, acc, yaw_rate=np.full(NUM_LOG, 0.7), steering=np.full(NUM_LOG, 0.2))
    past = past_states(stack_scenes([bd]))[0].numpy()  # [14, 11]
    assert past.shape == (14, 11)
    a_x = [1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 1.4, 0.8, 0.2, -0.4, -1.0, -0.2, 0.6, 1.4]  # -0.4 .. -0.2 s: toward frame t = 0
    np.testing.assert_allclose(past[:, 5], a_x, atol=1e-12)
    np.testing.assert_allclose(past[:, 4], [0.0, 0.1, 0.2, 0.3, 0.4] + [0.5] * 6 + [0.4, 0.3, 0.2], atol=1e-12)
    np.testing.assert_allclose(past[:, 0], pose[0, 0] + 10.0 * 0.1 * np.arange(14), atol=1e-5)  # constant 10 m/s
    step = (2 * math.pi - 6.1) / 5  # 3.0 -> 2 pi - 3.1 unwrapped
    heading = np.angle(np.exp(1j * (3.0 + step * np.arange(6))))
    np.testing.assert_allclose(past[:6, 2], heading, atol=1e-6)
    assert np.all(np.abs(past[1:5, 2]) > 3.0)
    assert np.all(past[:, 7:] == 0.0)  # steering angle and rate, yaw rate and acceleration


def test_hc_misses_a_brake_pulse_between_2hz_frames():
    """A -8 m/s^2 pulse in the 10 Hz log at t = -0.9 .. -0.6 s falls between NAVSIM's 2 Hz
    frames (-1.0 and -0.5 s): HC does not see it (it did when idol-rl read the 10 Hz log,
    scorer rules <= 3). The same pulse over the frame at -0.5 s makes HC 0."""
    for pulse, hc in ((slice(6, 10), 1.0), (slice(8, 13), 0.0)):
        bd = straight_road(10.0, lanes=1)
        acc = np.zeros((NUM_LOG, 2))
        acc[pulse, 0] = -8.0
        bd.set_ego_log(bd.ego_pose, bd.ego_vel, acc)
        assert score_both("v2", bd, constant_plan(10.0))["hc"] == (hc, hc)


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
    scorer = PDMScorer(version, human_filter=False)
    scenes = stack_scenes([bd])
    pdm = scorer.pdm_closed_states(scenes)  # [1, 41, 3]: NAVSIM's cached trajectory
    plans = torch.stack([pdm[0, 5::5], constant_plan(5.0), constant_plan(20.0)])[None]
    out = scorer(scenes, plans, pdm_closed=pdm)
    prog = out["progress"][0]
    pdm_prog = scorer.simulate(scenes, pdm[:, None])  # its states tracked as they are
    assert out["ep"][0, 0].item() == pytest.approx(min(1.0, prog[0].item() / _centre_progress(pdm_prog[0, 0])), rel=1e-5)
    assert out["ep"][0, 0].item() > 0.99  # its 8 poses, re-interpolated, drive nearly as far
    assert out["ep"][0, 1].item() == pytest.approx(prog[1].item() / _centre_progress(pdm_prog[0, 0]), rel=1e-5)
    assert out["ep"][0, 2].item() == 1.0  # faster than PDM-Closed: normalised by itself
    assert torch.equal(out["pdm_closed_trajectory"][0, 0], pdm[0, 5::5])


def _centre_progress(states: torch.Tensor) -> float:
    """Box-centre progress along +x (the straight route) of simulated states [41, 11]."""
    x = states[:, 0] + EGO_REAR_AXLE_TO_CENTER * torch.cos(states[:, 2])
    return float(x[-1] - x[0])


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


# --------------------------------------------------------------------------------------
# TTC's own ignore list (NAVSIM's _calculate_ttc: steps outer, offsets inner)
# --------------------------------------------------------------------------------------
def score_both(version, builder, plan):
    """The batched scorer and the shapely reference on one scene and plan, without the human
    filter: {metric: (ours, ref)}."""
    scenes = stack_scenes([builder])
    scorer = PDMScorer(version, human_filter=False)
    pdm = scorer.pdm_closed_states(scenes)
    ours = scorer(scenes, plan[None, None], pdm_closed=pdm)
    ref = score_reference(scenes[0], plan, pdm[0], version)
    return {k: (ours[k].item(), ref[k]) for k in scorer.metric_keys}


def _car_seen_at(builder, centres: dict, speed: float = 9.0) -> None:
    """A 2 m x 2 m car (heading 0, moving at ``speed``) seen only at the horizon steps of
    ``centres`` ({step: (x, y) box centre})."""
    pose, vel, valid = np.zeros((NUM_LOG, 3)), np.zeros((NUM_LOG, 2)), np.zeros(NUM_LOG, bool)
    for t, xy in centres.items():
        pose[CURRENT_INDEX + t, :2], vel[CURRENT_INDEX + t, 0], valid[CURRENT_INDEX + t] = xy, speed, True
    builder.add_object_log(pose, vel, size=(2.0, 2.0, 1.6), valid=valid)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_nc_ignore_list_does_not_reach_ttc(version):
    """A parked car overlapping the front of an ego crawling at 3 cm/s: NC finds it not at
    fault (ego <= 5 cm/s) at t = 0, TTC checks it all the same (ego >= 5 mm/s, car ahead)."""
    bd = straight_road(0.03, lanes=1)
    bd.add_object(6.0, 0.0, 0.0, 0.0)  # 4.5 m long: rear at 3.75 m, ego front at 4.05 m
    m = score_both(version, bd, constant_plan(0.03))
    assert m["nc"] == (1.0, 1.0)
    assert m["ttc"] == (0.0, 0.0)  # with NC's list reaching TTC: 1


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_ttc_lists_an_object_it_finds_not_at_fault_offsets_inner(version):
    """Ego at 1 m/s. Step 0, offset 0.6 s: the car (seen at t = 0.6 s) beside the ego box,
    34 deg off its heading, one lane: not at fault, on TTC's list. Offset 0.9 s of the same
    step: the car (t = 0.9 s) 19 deg off: would be at fault, but it is listed."""
    bd = straight_road(1.0, lanes=2)
    _car_seen_at(bd, {6: (3.0, 2.0), 9: (5.8, 2.0)})
    m = score_both(version, bd, constant_plan(1.0))
    assert m["nc"] == (1.0, 1.0)  # t = 0.6 s: lateral contact inside one lane
    assert m["ttc"] == (1.0, 1.0)  # without TTC's own list: 0


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_ttc_lists_an_object_it_finds_not_at_fault_steps_outer(version):
    """Step 0, offset 0.9 s: the car (seen at t = 0.9 s) beside the ego, not at fault, listed.
    Step 1, offset 0: the car (t = 0.1 s) ahead, overlapping: later in NAVSIM's order, so
    skipped (offsets outer, or no TTC list, would make TTC 0). NC meets it head-on at t = 0.1 s."""
    bd = straight_road(1.0, lanes=2)
    _car_seen_at(bd, {1: (4.5, 0.0), 9: (3.0, 2.0)})
    m = score_both(version, bd, constant_plan(1.0))
    assert m["nc"] == (0.0, 0.0)
    assert m["ttc"] == (1.0, 1.0)


@pytest.mark.parametrize(("x", "ttc"), [(3.0, 0.0), (2.0, 1.0)])
def test_ttc_ahead_cone_is_30_degrees(x, ttc):
    """A pedestrian walking at the ego's 2 m/s beside its front left, brushing its flank, its
    centre 25 deg (x = 3.0 m) or 35 deg (x = 2.0 m) off the heading from the rear axle: ahead
    within nuPlan v1.2's 30 deg cone, or beside (not at fault in one lane, then listed). NC: a
    lateral contact inside one lane, not at fault."""
    bd = straight_road(2.0, lanes=2)
    bd.add_object(x, 1.4, 0.0, 2.0, size=(0.6, 0.6, 1.8), cls=ObjectClass.PEDESTRIAN)
    m = score_both("v1", bd, constant_plan(2.0))
    assert math.degrees(math.atan2(1.4, x)) == pytest.approx({3.0: 25.0, 2.0: 35.0}[x], abs=0.1)
    assert m["nc"] == (1.0, 1.0)
    assert m["ttc"] == (ttc, ttc)  # a 20 deg cone: 1 for both


# --------------------------------------------------------------------------------------
# The human filter (v2): NAVSIM's default, the human scored without its past
# --------------------------------------------------------------------------------------
def test_human_filter_is_navsims_default_for_v2():
    assert PDMScorer("v2").human_filter and not PDMScorer("v2", human_filter=False).human_filter
    assert not PDMScorer("v1").human_filter


def test_human_filter_scores_the_human_without_its_past():
    """A logged past accelerating at 3 m/s^2 (> 2.40) makes HC 0 for every plan, the human's
    too if it were scored with its past. NAVSIM scores the human without it (HC 1), so the
    agent's HC is not lifted."""
    bd = straight_road(10.0, lanes=1)
    acc = np.zeros((NUM_LOG, 2))
    acc[:CURRENT_INDEX, 0] = 3.0
    bd.set_ego_log(bd.ego_pose, bd.ego_vel, acc)
    scenes, plan = stack_scenes([bd]), constant_plan(10.0)
    scorer = PDMScorer("v2")
    pdm = scorer.pdm_closed_states(scenes)
    out = scorer(scenes, plan[None, None], pdm_closed=pdm)
    ref = score_reference_human_filtered(scenes[0], plan, pdm[0])
    assert out["hc"].item() == ref["hc"] == 0.0  # the human scored with its past: lifted to 1
    assert out["epdms"].item() == pytest.approx(ref["epdms"], abs=1e-6)
    m = {k: out[k].item() for k in ("ep", "ttc", "lk")}
    assert out["epdms"].item() == pytest.approx((5 * m["ep"] + 5 * m["ttc"] + 2 * m["lk"]) / 14, abs=1e-6)  # HC 0, no EC
