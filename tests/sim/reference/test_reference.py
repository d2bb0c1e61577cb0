"""Known answers of the reference PDM scorer on hand-made scenes (SCORER.md sections 0-3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.signal import savgol_filter

from idol_rl.data import keys, validate
from tests.sim.reference import aggregate, score_reference, score_reference_human_filtered, simulate_reference
from tests.sim.reference import scorer as ref
from tests.sim.reference.comfort import past_ego_series
from tests.sim.reference.geometry import build_geometry, ego_geometry, scene_arrays
from tests.sim.reference.scenes import (
    LOG_T,
    Area,
    Light,
    box,
    constant_speed_plan,
    make_scene,
    moving_object,
    polyline,
    static_object,
    straight_lane,
)
from tests.sim.reference.tracker import NUM_STATE_FIELDS, fit_speed_and_curvature, interpolate_reference

FRONT = keys.EGO_FRONT_LENGTH
REAR = keys.EGO_REAR_LENGTH
CAR_LENGTH = 4.5  # default object box length in scenes.py
TWO_LANES = [straight_lane(0.0, lane_id=0), straight_lane(3.5, lane_id=1)]


def straight_log(speed: float, y: float = 0.0) -> np.ndarray:
    """Ego log poses [66, 3] at constant ``speed`` along +x, lateral offset ``y``."""
    return np.stack([speed * LOG_T, np.full_like(LOG_T, y), np.zeros_like(LOG_T)], axis=-1)


def score(scene, plan, pdm=None, version="v1", **kw):
    validate(scene)
    pdm = constant_speed_plan(10.0) if pdm is None else pdm
    return score_reference(scene, plan, pdm, version, **kw)


# ----------------------------------------------------------------------------------------
# Scenes and API
# ----------------------------------------------------------------------------------------
def test_scene_builder_fills_every_scene_key():
    scene = make_scene(objects=[static_object(20, 0)], areas=[Area(box(0, -2, 5, 2))], lights=[Light(box(9, -2, 10, 2))])
    validate(scene)
    for spec in keys.SCENE_KEYS:
        assert spec.key in scene.keys(include_nested=True, leaves_only=True), spec.name


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_output_keys_and_ranges(version):
    out = score(make_scene(), constant_speed_plan(10.0), version=version, return_states=True)
    names = keys.METRICS_V1 if version == "v1" else keys.METRICS_V2
    agg = "pdms" if version == "v1" else "epdms"
    assert set(out) == set(names) | {agg, "states"}
    assert out["states"].shape == (41, NUM_STATE_FIELDS)
    for k in (*names, agg):
        assert 0.0 <= out[k] <= 1.0 and isinstance(out[k], float)
    assert out[agg] == pytest.approx(1.0)


def test_torch_and_numpy_inputs_agree():
    scene = make_scene(objects=[moving_object(25, 0, 0, 6)])
    plan = constant_speed_plan(9.0)
    a = score_reference(scene, plan, plan, "v2")
    b = score_reference(scene, torch.as_tensor(plan, dtype=torch.float32), torch.as_tensor(plan), "v2")
    assert a == pytest.approx(b, abs=1e-5)


@pytest.mark.parametrize(
    "bad, match",
    [(np.zeros((7, 3)), r"trajectory: expected shape \[8, 3\]"), (np.full((8, 3), np.nan), "non-finite")],
)
def test_bad_trajectory_is_a_clear_error(bad, match):
    with pytest.raises(ValueError, match=match):
        score_reference(make_scene(), bad, constant_speed_plan(10.0))


def test_bad_version_and_batched_scene_are_errors():
    plan = constant_speed_plan(10.0)
    with pytest.raises(ValueError, match="version"):
        score_reference(make_scene(), plan, plan, version="v3")
    batched = torch.stack([make_scene(), make_scene()])
    with pytest.raises(ValueError, match="batch size"):
        score_reference(batched, plan, plan)


# ----------------------------------------------------------------------------------------
# Tracker
# ----------------------------------------------------------------------------------------
def test_tracker_follows_straight_constant_speed_reference():
    scene = make_scene(ego_speed=12.0)
    states = simulate_reference(scene, constant_speed_plan(12.0))
    t = np.arange(41) * 0.1
    assert np.abs(states[:, 0] - 12.0 * t).max() < 0.01
    assert np.abs(states[:, 1]).max() < 0.01
    assert np.abs(states[:, 3] - 12.0).max() < 0.01


def test_tracker_follows_an_arc_from_straight_wheels():
    # The log drives the arc, but NAVSIM starts the tracker with steering angle and yaw rate
    # 0: the ego falls up to ~0.8 m outside the arc in the first 2 s, then closes in.
    radius, v = 50.0, 10.0
    t = np.arange(1, 9) * 0.5
    th = v * t / radius
    arc = np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), th], axis=-1)
    steer = np.arctan(keys.EGO_WHEELBASE / radius)
    scene = make_scene(ego_speed=v, ego_yaw_rate=np.full(keys.NUM_LOG, v / radius), ego_steering=np.full(keys.NUM_LOG, steer))
    states = simulate_reference(scene, arc)
    th41 = v * np.arange(41) * 0.1 / radius
    expect = np.stack([radius * np.sin(th41), radius * (1 - np.cos(th41))], axis=-1)
    err = np.linalg.norm(states[:, :2] - expect, axis=-1)
    assert states[0, 7] == 0.0 and states[0, 9] == 0.0
    assert err.max() < 0.8 and err[-1] < 0.4
    assert np.abs(states[20:, 7] - steer).max() < 0.03  # steering settles near the arc's


def test_tracker_brings_a_stopped_ego_to_rest_with_the_stopping_controller():
    states = simulate_reference(make_scene(ego_speed=0.0), np.zeros((8, 3)))
    assert np.abs(states[:, :3]).max() == 0.0 and np.abs(states[:, 3]).max() == 0.0


def test_tracker_state_fields_are_consistent():
    states = simulate_reference(make_scene(ego_speed=8.0), constant_speed_plan(11.0, heading=0.1))
    dt = 0.1
    # Euler integration of the rear axle with the speed and heading of the previous step.
    np.testing.assert_allclose(np.diff(states[:, 0]), states[:-1, 3] * np.cos(states[:-1, 2]) * dt, atol=1e-12)
    np.testing.assert_allclose(np.diff(states[:, 3]), states[1:, 5] * dt, atol=1e-12)
    np.testing.assert_allclose(states[1:, 9], states[1:, 3] * np.tan(states[1:, 7]) / keys.EGO_WHEELBASE, atol=1e-12)
    np.testing.assert_allclose(states[1:, 10], np.diff(states[:, 9]) / dt, atol=1e-9)
    assert np.all(states[1:, 4] == 0.0) and np.all(states[1:, 6] == 0.0)


def test_tracker_starts_from_the_logged_state():
    scene = make_scene(ego_speed=7.0)
    states = simulate_reference(scene, constant_speed_plan(7.0) - [3.5, 0, 0], start_index=keys.CURRENT_INDEX - 5)
    np.testing.assert_allclose(states[0, :4], [-3.5, 0.0, 0.0, 7.0], atol=1e-6)
    np.testing.assert_allclose(states[-1, 0], 7.0 * 3.5, atol=0.01)


def test_interpolation_unwraps_heading():
    plan = np.zeros((8, 3))
    plan[:, 2] = [3.0, -3.0, -2.9, -2.8, -2.7, -2.6, -2.5, -2.4]  # crosses +-pi between 0.5 and 1.0 s
    ref_poses = interpolate_reference(np.zeros(3), plan)
    assert np.all(np.abs(np.diff(ref_poses[5:, 2])) < 0.1)


def test_speed_curvature_fit_recovers_constant_motion():
    t = np.arange(41) * 0.1
    radius, v = 40.0, 8.0
    th = v * t / radius
    poses = np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), th], axis=-1)
    speeds, curvatures = fit_speed_and_curvature(poses)
    assert speeds.shape == (40,) and curvatures.shape == (40,)
    chord_speed = 2 * radius * np.sin(v * 0.1 / radius / 2) / 0.1
    np.testing.assert_allclose(speeds, chord_speed, rtol=1e-3)
    np.testing.assert_allclose(curvatures, 1 / radius * v / chord_speed, rtol=1e-3)


def test_speed_fit_follows_constant_acceleration():
    t = np.arange(41) * 0.1
    s = 3.0 * t + 0.5 * 1.5 * t**2  # 3 m/s, accelerating at 1.5 m/s^2
    poses = np.stack([s, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    speeds, curvatures = fit_speed_and_curvature(poses)
    # Step-average speeds in the middle; at the ends NAVSIM's regulariser, which penalises the
    # accelerations themselves (not their differences), trades accelerations for speed
    # offsets: +0.09 m/s at t = 0, -0.08 m/s at t = 3.7 s.
    err = speeds - np.diff(s) / 0.1
    assert np.abs(err[6:30]).max() < 1e-3
    assert 0.05 < err[0] < 0.15 and -0.15 < err[37] < -0.05
    np.testing.assert_allclose(curvatures, 0.0, atol=1e-9)


def test_tracker_changes_lane():
    # A smooth 3 s lane change to y = 3.5 m at 10 m/s: the one-shot LQR (1 s lookahead) follows
    # it with some overshoot, and the ego ends up in the target lane.
    t = np.arange(1, 9) * 0.5
    phase = np.pi * np.clip(t / 3.0, 0.0, 1.0)
    y = 3.5 * (1 - np.cos(phase)) / 2
    heading = np.arctan2(3.5 * np.pi / 6 * np.sin(phase), 10.0)
    plan = np.stack([10.0 * t, y, heading], axis=-1)
    states = simulate_reference(make_scene(ego_speed=10.0), plan)
    assert np.all(np.abs(states[30:, 1] - 3.5) < 1.0)
    assert abs(states[-1, 1] - 3.5) < 0.7 and abs(states[-1, 2]) < 0.1
    assert np.abs(states[:, 3] - 10.0).max() < 0.2


# ----------------------------------------------------------------------------------------
# Ego areas
# ----------------------------------------------------------------------------------------
def _areas_for(scene, states):
    geo = build_geometry(scene_arrays(scene))
    corners, centres = ego_geometry(states)
    return ref.ego_areas(geo, corners, centres, states[:, :2])


def _static_states(x, y, heading, n=2):
    s = np.zeros((n, NUM_STATE_FIELDS))
    s[:, 0], s[:, 1], s[:, 2] = x, y, heading
    return s


def test_one_corner_off_road_is_non_drivable():
    # Rotated ego whose front-left corner alone pokes out of a 3.5 m lane.
    scene = make_scene()
    states = _static_states(0.0, 0.0, 0.2)
    corners, _ = ego_geometry(states)
    assert (np.abs(corners[0, :, 1]) > 1.75).sum() == 1
    assert _areas_for(scene, states).non_drivable.all()
    assert not _areas_for(scene, _static_states(0.0, 0.0, 0.0)).non_drivable.any()


def test_connector_alone_is_not_drivable_but_areas_are():
    connector = straight_lane(4.0, lane_id=1, kind=keys.LaneKind.CONNECTOR)
    states = _static_states(10.0, 4.0, 0.0)
    assert _areas_for(make_scene(lanes=[straight_lane(0.0), connector]), states).non_drivable.all()
    carpark = Area(box(-60, 2.0, 120, 6.0), keys.AreaKind.CARPARK)
    areas = _areas_for(make_scene(lanes=[straight_lane(0.0), connector], areas=[carpark]), states)
    assert not areas.non_drivable.any()
    assert not areas.centre_in_intersection.any()  # a car park is not an intersection


def test_multiple_lanes_flag():
    scene = make_scene(lanes=TWO_LANES)
    assert not _areas_for(scene, _static_states(0.0, 0.0, 0.0)).multiple_lanes.any()
    assert _areas_for(scene, _static_states(0.0, 1.75, 0.0)).multiple_lanes.all()
    # A connector corridor is a lane polygon too (of either kind).
    connector = straight_lane(2.5, lane_id=7, kind=keys.LaneKind.CONNECTOR)
    assert _areas_for(make_scene(lanes=[straight_lane(0.0), connector]), _static_states(0.0, 1.0, 0.0)).multiple_lanes.all()
    # Two segments of one lane id count as one lane polygon.
    same_lane = [straight_lane(0.0, x1=10.5, lane_id=3), straight_lane(0.0, x0=10.0, lane_id=3)]
    assert not _areas_for(make_scene(lanes=same_lane), _static_states(8.0, 0.0, 0.0)).multiple_lanes.any()


# ----------------------------------------------------------------------------------------
# NC
# ----------------------------------------------------------------------------------------
def test_head_on_collision_is_at_fault():
    out = score(make_scene(objects=[moving_object(30.0, 0.0, np.pi, 10.0)]), constant_speed_plan(10.0))
    assert out["nc"] == 0.0 and out["pdms"] == 0.0


def test_cone_hit_costs_half():
    out = score(make_scene(objects=[static_object(20.0, 0.0)]), constant_speed_plan(10.0))
    assert out["nc"] == 0.5
    assert out["pdms"] == pytest.approx(0.5 * (5 * out["ep"] + 5 * out["ttc"] + 2 * out["comfort"]) / 12)


def test_stopped_vehicle_hit_is_at_fault_with_nc_zero():
    parked = moving_object(20.0, 0.0, 0.0, 0.0)  # an agent with zero speed: "static" by rule 2
    assert score(make_scene(objects=[parked]), constant_speed_plan(10.0))["nc"] == 0.0


def test_rear_ended_while_stopped_is_not_at_fault():
    scene = make_scene(ego_speed=0.0, objects=[moving_object(-15.0, 0.0, 0.0, 10.0)])
    out = score(scene, np.zeros((8, 3)), pdm=np.zeros((8, 3)))
    assert out["nc"] == 1.0
    assert out["ttc"] == 1.0  # a stopped ego is never at fault in TTC either


def test_rear_ended_while_driving_is_not_at_fault():
    follower = moving_object(-REAR - 3.0 - CAR_LENGTH / 2, 0.0, 0.0, 15.0)
    assert score(make_scene(ego_speed=5.0, objects=[follower]), constant_speed_plan(5.0))["nc"] == 1.0


def test_lateral_contact_inside_one_lane_is_not_at_fault():
    # A neighbour overlapping the ego's left side by 5 cm, level with it, at the same speed.
    y = keys.EGO_WIDTH / 2 + 1.0 - 0.05
    scene = make_scene(lanes=TWO_LANES, objects=[moving_object(keys.EGO_REAR_AXLE_TO_CENTER, y, 0.0, 10.0)])
    out = score(scene, constant_speed_plan(10.0))
    assert out["nc"] == 1.0
    assert out["ttc"] == 1.0  # TTC finds it beside the ego (one lane): not at fault, on TTC's own list


def test_lateral_contact_while_straddling_lanes_is_at_fault():
    y_ego = 1.75  # on the boundary between the two lanes
    y = y_ego + keys.EGO_WIDTH / 2 + 1.0 - 0.05
    scene = make_scene(
        lanes=TWO_LANES, ego_pose=straight_log(10.0, y_ego), objects=[moving_object(keys.EGO_REAR_AXLE_TO_CENTER, y, 0.0, 10.0)]
    )
    assert score(scene, constant_speed_plan(10.0, y=y_ego))["nc"] == 0.0


def test_pedestrian_and_barrier_classes():
    # Crossing from the right, in the ego's path when the ego arrives (t = 1.6 s).
    ped = moving_object(20.0, -1.6, np.pi / 2, 1.0, cls=keys.ObjectClass.PEDESTRIAN, size=(0.6, 0.6, 1.8))
    assert score(make_scene(objects=[ped]), constant_speed_plan(10.0))["nc"] == 0.0
    barrier = static_object(20.0, 0.0, cls=keys.ObjectClass.BARRIER, size=(1.0, 3.0, 1.0))
    assert score(make_scene(objects=[barrier]), constant_speed_plan(10.0))["nc"] == 0.5


def test_invalid_objects_are_ignored():
    valid = np.zeros(keys.NUM_LOG, dtype=bool)
    cone = static_object(20.0, 0.0)
    cone.valid = valid
    out = score(make_scene(objects=[cone]), constant_speed_plan(10.0))
    assert out["nc"] == 1.0 and out["ttc"] == 1.0


# ----------------------------------------------------------------------------------------
# DAC, DDC, TLC
# ----------------------------------------------------------------------------------------
def test_off_road_is_dac_zero_unless_an_area_covers_it():
    plan = constant_speed_plan(10.0, y=0.8)  # left corners 1.95 m from the lane centre
    assert score(make_scene(), plan)["dac"] == 0.0
    carpark = Area(box(-60, 1.0, 120, 4.0), keys.AreaKind.CARPARK)
    assert score(make_scene(areas=[carpark]), plan)["dac"] == 1.0


@pytest.mark.parametrize("speed, ddc", [(3.0, 0.5), (7.0, 0.0), (1.5, 1.0)])
def test_wrong_way_driving(speed, ddc):
    lanes = [straight_lane(0.0, lane_id=0), straight_lane(3.5, lane_id=1, reverse=True, on_route=False)]
    scene = make_scene(lanes=lanes, ego_pose=straight_log(speed, 3.5), ego_speed=speed)
    out = score(scene, constant_speed_plan(speed, y=3.5), version="v2")
    assert out["ddc"] == ddc  # 1 s of oncoming progress: speed x 1 s metres
    # Inside an intersection oncoming progress does not count (v2).
    inter = Area(box(-60, -1.75, 120, 5.25), keys.AreaKind.INTERSECTION)
    scene = make_scene(lanes=lanes, ego_pose=straight_log(speed, 3.5), ego_speed=speed, areas=[inter])
    assert score(scene, constant_speed_plan(speed, y=3.5), version="v2")["ddc"] == 1.0


def test_red_light_crossing():
    light = box(20.0, -1.75, 25.0, 1.75)
    plan = constant_speed_plan(10.0)
    assert score(make_scene(lights=[Light(light)]), plan, version="v2")["tlc"] == 0.0
    assert score(make_scene(lights=[Light(light)]), plan, version="v2")["epdms"] == 0.0
    # Red only from t = 3.0 s: the ego (front at 4.05 + 10 t, rear at -1.13 + 10 t) left by 2.7 s.
    late = Light(light, red=[False] * 6 + [True] * 5)
    assert score(make_scene(lights=[late]), plan, version="v2")["tlc"] == 1.0
    # Red only at t = 2.0 s: held for 5 steps (2.0 .. 2.4 s), the ego is still on it.
    short = Light(light, red=[False] * 4 + [True] + [False] * 6)
    assert score(make_scene(lights=[short]), plan, version="v2")["tlc"] == 0.0
    assert score(make_scene(lights=[Light(light, on_route=False)]), plan, version="v2")["tlc"] == 1.0


# ----------------------------------------------------------------------------------------
# EP
# ----------------------------------------------------------------------------------------
def _centre_progress(scene, plan):
    states = simulate_reference(scene, plan)
    _, centres = ego_geometry(states)
    return centres[-1, 0] - centres[0, 0]  # the route is the x axis


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_ep_against_pdm_closed(version):
    scene = make_scene(ego_speed=8.0)
    slow, fast = constant_speed_plan(5.0), constant_speed_plan(10.0)
    expect = _centre_progress(scene, slow) / _centre_progress(scene, fast)
    assert 0.5 < expect < 0.8
    assert score(scene, slow, pdm=fast, version=version)["ep"] == pytest.approx(expect, rel=1e-9)
    # Faster than PDM-Closed: the agent's own progress is the normaliser.
    assert score(scene, fast, pdm=slow, version=version)["ep"] == pytest.approx(1.0)


def test_ep_below_the_progress_threshold_is_one():
    scene = make_scene(ego_speed=0.5)
    crawl = constant_speed_plan(0.5)  # 2 m in 4 s
    assert score(scene, crawl, pdm=crawl, version="v2")["ep"] == 1.0
    assert score(scene, crawl, pdm=crawl, version="v1")["ep"] == 1.0
    # v1.1: 0 when the proposal's product is 0 (here: an ego crawling off road).
    off_scene = make_scene(ego_speed=0.5, ego_pose=straight_log(0.5, 1.5))
    off = constant_speed_plan(0.5, y=1.5)
    assert score(off_scene, off, pdm=crawl, version="v1")["dac"] == 0.0
    assert score(off_scene, off, pdm=crawl, version="v1")["ep"] == 0.0
    assert score(off_scene, off, pdm=crawl, version="v2")["ep"] == 1.0


def test_ep_v1_uses_the_product_v2_does_not():
    scene = make_scene(ego_speed=10.0, objects=[static_object(38.0, 0.0)])
    plan, pdm = constant_speed_plan(10.0), constant_speed_plan(5.0)  # PDM-Closed stops short of the cone
    assert score(scene, pdm, pdm=pdm)["nc"] == 1.0
    v1, v2 = score(scene, plan, pdm=pdm, version="v1"), score(scene, plan, pdm=pdm, version="v2")
    assert v1["nc"] == 0.5 and v2["nc"] == 0.5
    raw, raw_pdm = _centre_progress(scene, plan), _centre_progress(scene, pdm)
    assert 0.5 * raw < raw_pdm < raw  # the normaliser is PDM-Closed's progress
    assert v1["ep"] == pytest.approx(0.5 * raw / raw_pdm, rel=1e-9)
    assert v2["ep"] == 1.0  # clip(raw / normaliser, 0, 1)


# ----------------------------------------------------------------------------------------
# TTC
# ----------------------------------------------------------------------------------------
def test_ttc_slower_vehicle_ahead_vs_faster_vehicle_behind():
    # 22 m gap closing at 5 m/s: no contact within 4 s, but within the 0.9 s projection.
    ahead = moving_object(FRONT + CAR_LENGTH / 2 + 22.0, 0.0, 0.0, 5.0)
    out = score(make_scene(objects=[ahead]), constant_speed_plan(10.0))
    assert out["nc"] == 1.0 and out["ttc"] == 0.0
    # v2 checks t <= 3.1 s only: the projection first reaches it later.
    assert score(make_scene(objects=[ahead]), constant_speed_plan(10.0), version="v2")["ttc"] == 1.0
    # 25 m behind, closing at 5 m/s: projected contact, but from behind.
    behind = moving_object(-REAR - 25.0 - CAR_LENGTH / 2, 0.0, 0.0, 15.0)
    out = score(make_scene(objects=[behind]), constant_speed_plan(10.0))
    assert out["nc"] == 1.0 and out["ttc"] == 1.0


def test_ttc_side_object_counts_only_in_a_risky_area():
    # An ego at 3 m/s; a vehicle crossing from the left at 3 m/s brushes its front left at
    # t = 2.3 s (lateral, one lane: NC 1). TTC meets it first at step 1.4 s, offset 0.9 s,
    # 39 deg off the heading (beside: not within the 30 deg cone, not behind): at fault only
    # when the ego's rear axle is in an intersection (or it straddles lanes / leaves the road).
    wide = [straight_lane(0.0, width=30.0)]
    crossing = moving_object(8.0, 10.0, -np.pi / 2, 3.0)
    open_road = score(make_scene(lanes=wide, objects=[crossing], ego_speed=3.0), constant_speed_plan(3.0))
    junction = make_scene(lanes=wide, objects=[crossing], ego_speed=3.0, areas=[Area(box(-60, -15, 120, 15), keys.AreaKind.INTERSECTION)])
    in_junction = score(junction, constant_speed_plan(3.0))
    assert open_road["nc"] == 1.0 and in_junction["nc"] == 1.0
    assert open_road["ttc"] == 1.0 and in_junction["ttc"] == 0.0


def test_ttc_skips_objects_it_found_not_at_fault():
    # Side contact inside one lane: not at fault for NC and, on its own list, for TTC;
    # straddling: both fail.
    y = keys.EGO_WIDTH / 2 + 1.0 - 0.05
    for y_ego, expect in ((0.0, 1.0), (1.75, 0.0)):
        neighbour = moving_object(keys.EGO_REAR_AXLE_TO_CENTER, y_ego + y, 0.0, 10.0)
        scene = make_scene(lanes=TWO_LANES, ego_pose=straight_log(10.0, y_ego), objects=[neighbour])
        out = score(scene, constant_speed_plan(10.0, y=y_ego))
        assert out["nc"] == expect and out["ttc"] == expect


def test_ttc_static_objects_count():
    cone = static_object(FRONT + 12.0, 2.0)  # beside the path: neither the box nor its projection reach it
    out = score(make_scene(lanes=[straight_lane(0.0, width=8.0)], objects=[cone]), constant_speed_plan(10.0))
    assert out["ttc"] == 1.0 and out["nc"] == 1.0
    cone = static_object(FRONT + 42.0, 0.0)  # ahead, 0.9 s projection reaches it at t >= 3.3 s
    out = score(make_scene(objects=[cone]), constant_speed_plan(10.0))
    assert out["nc"] == 1.0 and out["ttc"] == 0.0


# ----------------------------------------------------------------------------------------
# Comfort, LK, HC, EC
# ----------------------------------------------------------------------------------------
def _brake_plan(v0: float, decel: float) -> np.ndarray:
    t = np.arange(1, 9) * 0.5
    t_stop = v0 / decel
    x = np.where(t < t_stop, v0 * t - 0.5 * decel * t**2, v0**2 / (2 * decel))
    return np.stack([x, np.zeros_like(t), np.zeros_like(t)], axis=-1)


def test_comfort_hard_brake_vs_constant_speed():
    scene = make_scene(ego_speed=15.0)
    hard = score(scene, _brake_plan(15.0, 7.5), pdm=constant_speed_plan(15.0), version="v1")
    assert hard["comfort"] == 0.0
    assert score(scene, constant_speed_plan(15.0), version="v1")["comfort"] == 1.0
    v2 = score(scene, _brake_plan(15.0, 7.5), pdm=constant_speed_plan(15.0), version="v2")
    assert v2["hc"] == 0.0
    assert score(scene, constant_speed_plan(15.0), version="v2")["hc"] == 1.0


def test_comfort_uses_scipy_savgol():
    # The v1 longitudinal acceleration series equals scipy's filter on the simulated states.
    states = simulate_reference(make_scene(ego_speed=15.0), _brake_plan(15.0, 3.0))
    from tests.sim.reference.comfort import comfort_features

    f = comfort_features(states[:, 5], states[:, 6], states[:, 2], accel_window=41, jerk_window=41)
    np.testing.assert_allclose(f["lon_accel"], savgol_filter(states[:, 5], 41, 2, mode="interp"), atol=1e-8)
    assert f["lon_accel"].min() > -4.05  # a gentle 3 m/s^2 brake is comfortable
    assert score(make_scene(ego_speed=15.0), _brake_plan(15.0, 3.0))["comfort"] == 1.0


def test_hc_sees_the_logged_past():
    # A hard brake in the log just before t = 0 makes HC fail even for a smooth plan.
    accel = np.zeros((keys.NUM_LOG, 2))
    accel[keys.CURRENT_INDEX - 8 : keys.CURRENT_INDEX - 3, 0] = -8.0
    scene = make_scene(ego_acceleration=accel)
    assert score(scene, constant_speed_plan(10.0), version="v2")["hc"] == 0.0
    assert score(make_scene(), constant_speed_plan(10.0), version="v2")["hc"] == 1.0


def test_hc_past_reads_only_the_2hz_frames():
    # NAVSIM's past: the frames at -1.5, -1.0, -0.5, 0 s interpolated to -1.5 .. -0.2 s; a pulse
    # between two frames is not seen, the frame at t = 0 is (it pulls -0.4 .. -0.2 s).
    accel = np.zeros((keys.NUM_LOG, 2))
    accel[keys.CURRENT_INDEX - 9 : keys.CURRENT_INDEX - 5, 0] = -8.0
    accel[keys.CURRENT_INDEX, 0] = 1.0
    ego = scene_arrays(make_scene(ego_acceleration=accel))["world"]["ego"]
    heading, ax, ay, w, alpha = past_ego_series(ego)
    assert len(ax) == 14
    np.testing.assert_allclose(ax, [0.0] * 11 + [0.2, 0.4, 0.6], atol=1e-6)
    assert not (w.any() or alpha.any() or ay.any())


def test_hc_shifts_accelerations_to_the_box_centre():
    # HC moves a_x to the box centre with the states' yaw-rate field (the logged past carries
    # none: 0): where it reads 1.4 rad/s, a_x = 1.461 * 1.4^2 = 2.86 m/s^2 > 2.40, so HC
    # fails; v1 comfort (rear axle) does not see it. 1.0 rad/s: 1.46 m/s^2, within bounds.
    scene = make_scene()
    ego = scene_arrays(scene)["world"]["ego"]
    states = simulate_reference(scene, constant_speed_plan(10.0))
    states[5:20, 9] = 1.4
    assert ref.history_comfort(states, ego) == 0.0
    assert ref.comfort_v1(states) == 1.0
    states[5:20, 9] = 1.0
    assert ref.history_comfort(states, ego) == 1.0


def test_lane_offset_held_fails_lane_keeping():
    lanes = [straight_lane(0.0, width=5.0)]
    held = make_scene(lanes=lanes, ego_pose=straight_log(10.0, 1.0))
    t = np.arange(1, 9) * 0.5
    plan = np.stack([10.0 * t, np.where(t <= 2.5, 1.0, 0.0), np.zeros_like(t)], axis=-1)
    out = score(held, plan, version="v2")
    assert out["lk"] == 0.0
    assert out["epdms"] == pytest.approx((5 * out["ep"] + 5 * out["ttc"] + 2 * out["hc"]) / 14)
    small = make_scene(lanes=lanes, ego_pose=straight_log(10.0, 0.4))
    assert score(small, constant_speed_plan(10.0, y=0.4), version="v2")["lk"] == 1.0
    inter = Area(box(-60, -2.5, 120, 2.5), keys.AreaKind.INTERSECTION)
    in_junction = make_scene(lanes=lanes, ego_pose=straight_log(10.0, 1.0), areas=[inter])
    assert score(in_junction, constant_speed_plan(10.0, y=1.0), version="v2")["lk"] == 1.0


def test_extended_comfort_between_consecutive_plans():
    scene = make_scene(ego_speed=10.0)
    plan = constant_speed_plan(10.0)
    consistent_previous = plan - [5.0, 0.0, 0.0]  # same motion, planned 0.5 s earlier
    out = score(scene, plan, version="v2", previous_trajectory=consistent_previous)
    assert out["ec"] == 1.0 and out["epdms"] == pytest.approx(1.0)
    braking_previous = _brake_plan(10.0, 6.0) - [5.0, 0.0, 0.0]
    out = score(scene, plan, version="v2", previous_trajectory=braking_previous)
    assert out["ec"] == 0.0
    assert out["epdms"] == pytest.approx((5 * out["ep"] + 5 * out["ttc"] + 2 * out["lk"] + 2 * out["hc"]) / 16)
    with pytest.raises(ValueError, match="only used by v2"):
        score(scene, plan, version="v1", previous_trajectory=consistent_previous)


# ----------------------------------------------------------------------------------------
# Aggregation and the human filter
# ----------------------------------------------------------------------------------------
def test_aggregate_formulas():
    m1 = {"nc": 0.5, "dac": 1.0, "ep": 0.4, "ttc": 1.0, "comfort": 0.0}
    assert aggregate(m1, "v1") == pytest.approx(0.5 * (5 * 0.4 + 5) / 12)
    m2 = {"nc": 1.0, "dac": 1.0, "ddc": 0.5, "tlc": 1.0, "ep": 0.4, "ttc": 0.0, "lk": 1.0, "hc": 1.0, "ec": 0.0}
    assert aggregate(m2, "v2") == pytest.approx(0.5 * (5 * 0.4 + 2 + 2) / 16)
    assert aggregate(m2, "v2", has_previous=False) == pytest.approx(0.5 * (5 * 0.4 + 2 + 2) / 14)


def test_human_filter_forgives_what_the_human_also_fails():
    # The road is too narrow for the ego: every plan, the human's too, leaves the drivable area.
    narrow = [straight_lane(0.0, width=2.0)]
    expert = constant_speed_plan(10.0)
    scene = make_scene(lanes=narrow, expert=expert)
    plan = constant_speed_plan(10.0)
    plain = score(scene, plan, version="v2")
    assert plain["dac"] == 0.0 and plain["epdms"] == 0.0
    filtered = score_reference_human_filtered(scene, plan, constant_speed_plan(10.0))
    assert filtered["dac"] == 1.0
    assert filtered["epdms"] == pytest.approx(1.0)
    # NC = 0.5 of the human (it hits the same cone) is not filtered.
    cone_scene = make_scene(objects=[static_object(20.0, 0.0)], expert=constant_speed_plan(10.0, y=0.0))
    filtered = score_reference_human_filtered(cone_scene, plan, constant_speed_plan(3.0))
    assert filtered["nc"] == 0.5


def test_scoring_is_deterministic():
    scene = make_scene(objects=[moving_object(25.0, 0.5, 0.05, 6.0), static_object(40.0, -1.0)])
    plan = constant_speed_plan(9.0, heading=0.02)
    a = score_reference(scene, plan, constant_speed_plan(10.0), "v2", return_states=True)
    b = score_reference(scene, plan, constant_speed_plan(10.0), "v2", return_states=True)
    np.testing.assert_array_equal(a.pop("states"), b.pop("states"))
    assert a == b


def test_route_is_required():
    scene = make_scene(route=polyline(0.0, 0.0, 0.0, 0.0)[:1])
    with pytest.raises(ValueError, match="world.route.centerline"):
        score_reference(scene, constant_speed_plan(10.0), constant_speed_plan(10.0))
