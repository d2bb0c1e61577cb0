"""PDM-Closed's proposals against NAVSIM's PDMGenerator as its code runs (issue 12 item 8)
and its 0.1 s trajectory as the EP normaliser (item 7).

The IDM quirks are pinned two ways: by known answers on hand-built straight roads (each test
fails if its quirk is removed: ``IDMConfig(navsim_lead_quirks=False)`` is the corrected IDM)
and by exact agreement with ``tests/sim/reference/pdm_closed.py``, a per-path shapely
transcription of NAVSIM's generator, on straight roads and curves: the batched code builds
the same paths (each offset path a polyline of its own), gaps (box distances) and corridors
(buffered polylines), so the two must agree to rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from idol_rl.data.keys import (
    CURRENT_INDEX,
    EGO_FRONT_LENGTH,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    NUM_LOG,
    ObjectClass,
)
from idol_rl.sim import IDMConfig, PDMScorer, pdm_closed_proposals
from tests.sim.builders import LANE_WIDTH, LOG_T, constant_plan, curve_point, curved_road, stack_scenes, straight_road
from tests.sim.reference import score_reference
from tests.sim.reference.pdm_closed import pdm_closed_proposals_reference

CORRECTED = IDMConfig(navsim_lead_quirks=False)
LOGGED = IDMConfig(leads_from_logged_future=True)  # privileged: the objects' logged future
DT, DECEL_MAX = 0.1, 3.0


def proposals(builder, cfg: IDMConfig | None = None) -> torch.Tensor:
    """[15, 41, 3] proposals of one hand-built scene."""
    return pdm_closed_proposals(stack_scenes([builder]), cfg)[0]


def _appearing_car(bd, x0: float, speed: float, *, y: float = 0.0, first_step: int = 0) -> None:
    """A car along +x, box centre at x0 when it first appears (horizon step ``first_step``)."""
    valid = np.arange(NUM_LOG) >= CURRENT_INDEX + first_step
    t = LOG_T - first_step * DT
    pose = np.stack([x0 + speed * t, np.full_like(t, y), np.zeros_like(t)], -1)
    vel = np.stack([np.full_like(t, speed), np.zeros_like(t)], -1)
    bd.add_object_log(pose, vel, valid=valid)


# --------------------------------------------------------------------------------------
# The scene measured with NAVSIM's own code (issue 12 item 8)
# --------------------------------------------------------------------------------------
def test_straight_road_at_10_m_s_reaches_the_navsim_figure():
    """Straight road, ego at 10 m/s, speed limit 15 m/s, nothing on it: NAVSIM's PDM-Closed
    reaches x = 48.49 m at 4 s, the IDM without its quirks 50.14 m (the issue's figures, both
    measured with NAVSIM's code). The issue does not record the path's length; its end 300 m
    ahead of the ego reproduces the figure (200 m: 48.09, 400 m: 48.61).

    Tolerance 0.01 m: the figures are given to 2 decimals, and ours (48.4849, 50.1349) sit
    0.005 below both of them, as a 3-decimal print (48.485, 50.135) rounded again gives. The
    effect of either quirk alone is at least 28x larger (48.92 with the lead refreshed every
    step, 48.77 without the path end's lead)."""
    bd = straight_road(10.0, lanes=1, x1=300.0)
    scenes = stack_scenes([bd])
    navsim = PDMScorer("v1").pdm_closed_states(scenes)[0]  # [41, 3]
    corrected = PDMScorer("v1", idm=CORRECTED).pdm_closed_states(scenes)[0]
    assert navsim[-1, 0].item() == pytest.approx(48.49, abs=0.01)
    assert corrected[-1, 0].item() == pytest.approx(50.14, abs=0.01)
    assert navsim[:, 1].abs().max().item() == 0.0  # the centreline is chosen: the first best
    # every path's fastest proposal drives the same distance on this road
    x_end = proposals(bd)[4::5, -1, 0]
    torch.testing.assert_close(x_end, torch.full_like(x_end, x_end[0].item()))
    # and NAVSIM's generator, transcribed, agrees to rounding
    ref = pdm_closed_proposals_reference(scenes[0])
    assert ref[4, -1, 0] == pytest.approx(48.4849, abs=1e-4)


# --------------------------------------------------------------------------------------
# Quirk (a): the lead row is refreshed at even steps; step 1 reads the row never filled
# --------------------------------------------------------------------------------------
def test_a_moving_ego_brakes_for_the_first_step():
    """Step 1 reads the zero lead row (a stopped lead at progress 0, gap clamped to the
    minimum gap): a moving ego brakes at decel_max for 0.1 s, whatever its target."""
    v0 = 10.0
    navsim, corrected = proposals(straight_road(v0, lanes=1, x1=300.0)), proposals(straight_road(v0, lanes=1, x1=300.0), CORRECTED)
    step = torch.diff(navsim[..., 0], dim=-1)  # [15, 40] distance driven in each 0.1 s
    torch.testing.assert_close(step[:, 0], torch.full((15,), v0 * DT, dtype=step.dtype))  # x1 = x0 + dt v0
    torch.testing.assert_close(step[:, 1], torch.full((15,), (v0 - DECEL_MAX * DT) * DT, dtype=step.dtype))  # v1 = v0 - 0.3
    fastest = torch.diff(corrected[..., 0], dim=-1)[4]
    assert fastest[1] > v0 * DT  # corrected: the 15 m/s target accelerates from the start
    # a standing ego does not move in the first step either way (IDM acceleration 0 there)
    still = proposals(straight_road(0.0, lanes=1, x1=300.0))
    assert torch.diff(still[:, :3, 0], dim=-1).abs().max().item() == 0.0


def test_a_lead_appearing_at_an_odd_step_is_seen_one_step_later():
    """A stopped car appears ahead at step 21 (read from the logged future: NAVSIM's
    PDM-Closed, seeing t = 0 only, never sees it): step 21 holds the lead of step 20 (none),
    so the ego's speed first reacts at step 22 and its poses up to step 22 equal those of the
    empty road; refreshed every step (corrected), the pose at step 22 already differs."""
    empty = straight_road(10.0, lanes=1, x1=300.0)
    car = straight_road(10.0, lanes=1, x1=300.0)
    _appearing_car(car, 42.0, 0.0, first_step=21)
    fastest = slice(4, None, 5)  # the slow targets brake at decel_max with or without the car
    torch.testing.assert_close(proposals(car)[fastest], proposals(empty)[fastest], rtol=0, atol=0)
    a, b = proposals(empty, LOGGED)[fastest], proposals(car, LOGGED)[fastest]
    torch.testing.assert_close(b[:, :23], a[:, :23], rtol=0, atol=0)
    assert (b[:, 23, 0] < a[:, 23, 0] - 1e-3).all()
    corrected_logged = IDMConfig(navsim_lead_quirks=False, leads_from_logged_future=True)
    ca, cb = proposals(empty, corrected_logged)[fastest], proposals(car, corrected_logged)[fastest]
    torch.testing.assert_close(cb[:, :22], ca[:, :22], rtol=0, atol=0)
    assert (cb[:, 22, 0] < ca[:, 22, 0] - 1e-3).all()


# --------------------------------------------------------------------------------------
# Quirk (b): with nothing ahead, the end of the path is a stopped lead
# --------------------------------------------------------------------------------------
def test_the_end_of_the_path_is_a_stopped_lead():
    """The route ends 40 m ahead: NAVSIM's IDM stops the rear axle short of the end (gap =
    path length - progress - half the ego's length, >= the minimum gap), the corrected IDM
    drives on to the end of the path (where its poses stop)."""
    bd = straight_road(10.0, lanes=1, x0=-40.0, x1=40.0)
    navsim, corrected = proposals(bd), proposals(bd, CORRECTED)
    assert navsim[:, -1, 0].max().item() <= 40.0 - EGO_LENGTH / 2 - 1.0 + 1e-6
    assert corrected[4, -1, 0].item() == pytest.approx(40.0)


def test_a_far_path_end_still_slows_the_free_road():
    """300 m of free road ahead: the path's end is a lead far away, and costs the fastest
    proposal 0.28 m in 4 s against an endless road (the quirk's share in the NAVSIM figure)."""
    near, far = straight_road(10.0, lanes=1, x1=300.0), straight_road(10.0, lanes=1, x1=3000.0)
    d = proposals(far)[4, -1, 0] - proposals(near)[4, -1, 0]
    assert d.item() == pytest.approx(0.28, abs=0.01)


# --------------------------------------------------------------------------------------
# The other readings of NAVSIM's generator
# --------------------------------------------------------------------------------------
def _carry_over_scene():
    """A car moving at 5 m/s appears at step 20 along the right edge of the ego lane (inside
    the centreline's corridor) between the slow and the fast proposals: ahead of the first,
    behind the rear axle of the others, which then see nothing ahead but keep the car's
    velocity in the lead row (NAVSIM reuses one row per path); the path ends 80 m ahead."""
    bd = straight_road(10.0, lanes=2, x1=80.0)
    _appearing_car(bd, 16.0, 5.0, y=-2.0, first_step=20)
    return bd


def _oncoming_scene():
    """A crawling ego with a car coming at it in its lane: the lead's projected velocity is
    negative, the IDM brakes past zero (NAVSIM does not clamp the speed)."""
    bd = straight_road(1.0, lanes=2)
    bd.add_object(30.0, 0.0, math.pi, 8.0)
    return bd


def test_the_lead_row_carries_over_between_proposals(monkeypatch):
    """NAVSIM's generator (transcribed) and ours agree on the scene; with a fresh lead row per
    proposal the fast proposals would drive more than 0.5 m off NAVSIM's. The car appears at
    step 20, so the scene is read from the logged future (a forecast from t = 0 never sees it)."""
    import idol_rl.sim.pdm_closed as module

    bd = _carry_over_scene()
    ref = pdm_closed_proposals_reference(stack_scenes([bd])[0], logged_future=True)
    np.testing.assert_allclose(proposals(bd, LOGGED).numpy(), ref, rtol=0, atol=1e-6)
    monkeypatch.setattr(module, "_carry_over", lambda values: torch.nan_to_num(values, nan=0.0))
    assert np.abs(proposals(bd, LOGGED).numpy() - ref).max() > 0.5


def test_the_idm_speed_is_not_clamped():
    bd = _oncoming_scene()
    navsim, corrected = proposals(bd), proposals(bd, CORRECTED)
    assert torch.diff(navsim[..., 0], dim=-1).min().item() < -1e-3  # it backs up
    assert torch.diff(corrected[..., 0], dim=-1).min().item() >= 0.0


def test_objects_beyond_the_driving_corridor_are_not_leads():
    """The corridor reaches 5 s at the highest target (15 m/s: 75 m) past the ego: a stopped
    car 85 m ahead is not a lead, one 70 m ahead is."""
    empty = proposals(straight_road(10.0, lanes=1))
    far, near = straight_road(10.0, lanes=1), straight_road(10.0, lanes=1)
    far.add_object(85.0, 0.0, 0.0, 0.0)
    near.add_object(70.0, 0.0, 0.0, 0.0)
    torch.testing.assert_close(proposals(far), empty, rtol=0, atol=0)
    assert (proposals(near)[:, -1, 0] < empty[:, -1, 0] - 1e-3).any()


LEAD_X = 60.0  # a stopped lead in the ego's lane, its centre 58.5 m from the ego's centre
STATIC_CLASSES = (ObjectClass.BARRIER, ObjectClass.CZONE_SIGN, ObjectClass.GENERIC_OBJECT, ObjectClass.TRAFFIC_CONE)
SIZES = {ObjectClass.VEHICLE: (4.5, 2.0, 1.6), ObjectClass.PEDESTRIAN: (0.8, 0.8, 1.8), ObjectClass.BICYCLE: (1.8, 0.8, 1.6)}


def _side_objects(bd, cls, n: int) -> None:
    """``n`` standing objects of class ``cls`` (static classes: a mix of all four) 20 m to
    either side of the road, every one nearer to the ego than the lead and outside every
    path's corridor."""
    for k in range(n):
        c = STATIC_CLASSES[k % 4] if cls == ObjectClass.TRAFFIC_CONE else cls
        bd.add_object(-48.0 + 4.0 * (k // 2), 20.0 if k % 2 else -20.0, 0.0, 0.0, size=SIZES.get(c, (0.5, 0.5, 0.8)), cls=c)


def _capped_scene(lead_cls, side_cls, n_side: int, *, lead: bool = True):
    """A straight road at 10 m/s with a standing lead of class ``lead_cls`` in the lane at
    ``LEAD_X``, first in the scene's order (arrival order would keep it), then ``n_side``
    nearer objects of class ``side_cls`` beside the road."""
    bd = straight_road(10.0, lanes=1, x1=300.0)
    if lead:
        bd.add_object(LEAD_X, 0.0, 0.0, 0.0, size=SIZES.get(lead_cls, (0.5, 0.5, 0.8)), cls=lead_cls)
    _side_objects(bd, side_cls, n_side)
    return bd


def _front_car(gap: float, *, speed: float = 0.0):
    """A car standing in the lane with ``gap`` m between the ego's front bumper and its rear
    at t = 0 (negative: the boxes overlap; its centre stays outside the ego's box)."""
    bd = straight_road(10.0, lanes=1, x1=300.0)
    bd.add_object(EGO_FRONT_LENGTH + 2.25 + gap, 0.0, 0.0, speed)
    return bd


def _overlap_then_cap_scene():
    """The over-the-cap scene with the nearest of its 50 vehicles overlapping the ego: the
    car beside the ego, its box 0.2 m over the ego's left side."""
    bd = straight_road(10.0, lanes=1, x1=300.0)
    bd.add_object(LEAD_X, 0.0, 0.0, 0.0)
    bd.add_object(EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH / 2 + 1.0 - 0.2, 0.0, 10.0)
    _side_objects(bd, ObjectClass.VEHICLE, 49)
    return bd


RED = np.ones(11, dtype=bool)
RED_THEN_GREEN = np.arange(11) < 4  # red at t = 0 .. 1.5 s, green from 2.0 s


def _rect(x_a: float, x_b: float, y_lo: float = -LANE_WIDTH / 2, y_hi: float = LANE_WIDTH / 2) -> list:
    """A straight connector's polygon: x in [x_a, x_b], y in [y_lo, y_hi]."""
    return [[x_a, y_lo], [x_b, y_lo], [x_b, y_hi], [x_a, y_hi]]


def _right_turn(x_a: float, radius: float = 12.0) -> list:
    """A connector turning right from the ego's lane at x = ``x_a``: a quarter ring about
    (x_a, -radius), one lane wide (a curved, non-convex polygon)."""
    a = np.linspace(0.0, math.pi / 2, 17)
    outer = np.stack([x_a + (radius + LANE_WIDTH / 2) * np.sin(a), -radius + (radius + LANE_WIDTH / 2) * np.cos(a)], -1)
    inner = np.stack([x_a + (radius - LANE_WIDTH / 2) * np.sin(a), -radius + (radius - LANE_WIDTH / 2) * np.cos(a)], -1)
    return np.concatenate([inner, outer[::-1]]).tolist()


def _light_road(polygon, red=RED, *, speed: float = 10.0, on_route: bool = True):
    """A straight one-lane road (300 m) with one light over ``polygon``."""
    bd = straight_road(speed, lanes=1, x1=300.0)
    bd.add_light(polygon, red, on_route=on_route)
    return bd


def _agreement_scenes() -> dict:
    out = {"free road": straight_road(10.0, lanes=2, x1=300.0), "short road": straight_road(10.0, lanes=2, x1=40.0)}
    bd = straight_road(10.0, lanes=2)
    bd.add_object(30.0, 0.0, 0.0, 6.0)
    out["slower car"] = bd
    bd = straight_road(10.0, lanes=2)
    bd.add_object(40.0, 0.0, 0.0, 0.0)
    out["stopped car"] = bd
    bd = straight_road(10.0, lanes=2)  # a car cutting in from the left lane between 0.5 and 2 s
    x = 6.5 + 9.0 * (LOG_T + 1.5)
    y = np.clip(3.5 - 3.5 * (LOG_T - 0.5) / 1.5, 0.0, 3.5)
    bd.add_object_log(np.stack([x, y, np.zeros_like(x)], -1), np.stack([np.full_like(x, 9.0), np.zeros_like(x)], -1))
    out["cut in"] = bd
    bd = straight_road(10.0, lanes=2)
    bd.add_object(4.0, 2.6, 0.0, 8.0)  # alongside, inside the +1 m path's corridor
    out["alongside"] = bd
    bd = straight_road(10.0, lanes=2)
    bd.add_object(35.0, 0.3, 0.0, 0.0, size=(0.5, 0.5, 0.8), cls=ObjectClass.TRAFFIC_CONE, is_agent=False)
    out["cone"] = bd
    out["crawl"] = straight_road(0.2, lanes=2)
    out["carry-over"] = _carry_over_scene()
    out["oncoming"] = _oncoming_scene()
    out["over the cap"] = _capped_scene(ObjectClass.VEHICLE, ObjectClass.VEHICLE, 50)
    out["overlap at t = 0"] = _front_car(-0.3)
    out["overlap, then the cap"] = _overlap_then_cap_scene()
    out.update(_curve_scenes())
    out.update(_light_scenes())
    return out


RADIUS = 30.0  # curved_road's: the ego enters a 30 m left curve


def _curve_scenes() -> dict:
    """A 30 m left curve, where each path is a polyline of its own, the lead gap a distance
    between boxes and the corridor a polygon (the old path-coordinate code missed each)."""
    out = {"curve": curved_road(10.0, radius=RADIUS)}
    bd = curved_road(10.0, radius=RADIUS)
    bd.add_object(*curve_point(RADIUS, 1.3), 0.0)
    out["curve, stopped car"] = bd
    bd = curved_road(10.0, radius=RADIUS)
    bd.add_object(*curve_point(RADIUS, 0.5), 5.0)
    out["curve, slower car"] = bd
    bd = curved_road(10.0, radius=RADIUS)
    # a car standing in the lane to the left: its box reaches into the +1 m path's corridor
    # on the inside of the curve, not in path coordinates at its centre's projection
    bd.add_object(*curve_point(RADIUS, 0.9, lateral=3.2), 0.0)
    out["curve, car beside the corridor"] = bd
    return out


def _light_scenes() -> dict:
    """Red connectors (SCORER_RULES 8): ahead, under the ego's front, holding the ego, beside
    the route, curved, on a curve, red for 1.5 s only, red from 0.5 s while it holds the ego
    (with the logged lights it is no collided track: NAVSIM's come from the observation of
    t = 0), and behind a car whose velocity the lead row carries over to the light."""
    out = {"red connector ahead": _light_road(_rect(40.0, 52.0)),
           "red connector under the front": _light_road(_rect(3.0, 15.0), speed=5.0),
           "red connector holding the ego": _light_road(_rect(-3.0, 20.0)),
           "red connector almost holding the ego": _light_road(_rect(-1.0, 20.0)),
           "red connector of the next lane": _light_road(_rect(40.0, 52.0, 2.0, 5.5)),
           "red connector turning right": _light_road(_right_turn(30.0)),
           "red for 1.5 s": _light_road(_rect(25.0, 37.0), RED_THEN_GREEN),
           "red from 0.5 s, holding the ego": _light_road(_rect(-3.0, 20.0), ~(np.arange(11) < 1), speed=3.0)}
    bd = curved_road(10.0, radius=RADIUS)
    inner = [curve_point(RADIUS, a, lateral=-LANE_WIDTH / 2)[:2] for a in np.linspace(0.6, 1.0, 9)]
    outer = [curve_point(RADIUS, a, lateral=LANE_WIDTH / 2)[:2] for a in np.linspace(1.0, 0.6, 9)]
    bd.add_light(inner + outer, RED)
    out["curve, red connector"] = bd
    bd = _carry_over_scene()
    bd.add_light(_rect(60.0, 72.0), RED)
    out["carry-over to a red connector"] = bd
    return out


@pytest.mark.parametrize("logged_future", [False, True], ids=["forecast", "logged"])
@pytest.mark.parametrize("name", list(_agreement_scenes()))
def test_proposals_agree_with_navsims_generator_transcribed(name, logged_future):
    """Poses and headings, every path, every step; on the curves too (the path-coordinate
    geometry before SCORER_RULES 7 missed them by 0.1 to 1.6 m)."""
    bd = _agreement_scenes()[name]
    ref = pdm_closed_proposals_reference(stack_scenes([bd])[0], logged_future=logged_future)
    cfg = IDMConfig(leads_from_logged_future=logged_future)
    np.testing.assert_allclose(proposals(bd, cfg).numpy(), ref, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_proposals_agree_at_the_highway_worlds_red_lights():
    """16 intersection scenes of the embedded world (seed 7; 14 with an on-route light red at
    some 2 Hz state): every proposal as NAVSIM's generator transcribed, red lights included
    (rules 7 missed the red-light scenes of the test split by up to 19.9 m)."""
    from idol_rl.data.keys import Family
    from idol_rl.worlds.highway import generate_scenes

    scenes, _ = generate_scenes(16, seed=7, families=[Family.INTERSECTION])
    lights = scenes["world", "lights"]
    red = (lights["valid"] & lights["on_route"] & lights["red"].any(-1)).any(-1)
    assert int(red.sum()) >= 10
    scenes = scenes[red]
    fast = pdm_closed_proposals(scenes).numpy()
    for i in range(scenes.batch_size[0]):
        np.testing.assert_allclose(fast[i], pdm_closed_proposals_reference(scenes[i]), rtol=0, atol=1e-6, err_msg=f"scene {i}")


# --------------------------------------------------------------------------------------
# Red lights (SCORER_RULES 8): a red on-route connector is an obstacle polygon, as NAVSIM's
# PDMObservation puts it in the occupancy map and PDMGenerator finds it as a lead
# --------------------------------------------------------------------------------------
def _empty_road(speed: float = 10.0) -> torch.Tensor:
    return proposals(straight_road(speed, lanes=1, x1=300.0))


def test_a_red_connector_on_the_route_stops_the_ego_before_it():
    """A red connector 40 m ahead: every proposal stops with its front short of the polygon
    (the gap is the ego box's distance to it), as NAVSIM's generator transcribed does."""
    bd = _light_road(_rect(40.0, 52.0))
    props = proposals(bd)
    front = props[..., 0] + EGO_FRONT_LENGTH * torch.cos(props[..., 2])
    assert front.max().item() < 40.0
    assert props[4::5, -1, 0].min().item() > 25.0  # it drives up to the light, not stops at once
    np.testing.assert_allclose(props.numpy(), pdm_closed_proposals_reference(stack_scenes([bd])[0]), rtol=0, atol=1e-6)


def test_a_red_connector_under_the_ego_front_stops_it_hard():
    """The ego's front already 1 m over a red connector whose centroid is ahead: the polygon
    stays a lead at distance 0 (NAVSIM's ``ego_polygon.distance``), so PDM-Closed brakes at
    ``decel_max`` from 5 m/s and stands within 5 m, short of the centroid (9 m); rules 7 (a
    light led only while its entry was ahead of the ego's front) drove on as on the empty
    road."""
    props, empty = proposals(_light_road(_rect(3.0, 15.0), speed=5.0)), _empty_road(5.0)
    assert props[:, -1, 0].max().item() < 5.0
    assert empty[4::5, -1, 0].min().item() > 15.0
    step = torch.diff(props[..., 0], dim=-1)  # [15, 40] m per 0.1 s
    torch.testing.assert_close(step[:, 2] - step[:, 1], torch.full((15,), -DECEL_MAX * DT * DT, dtype=step.dtype))


def test_a_red_connector_holding_the_ego_is_ignored_one_it_only_overlaps_is_not():
    """NAVSIM puts a red light on ``collided_track_ids`` only when the ego's box at t = 0 lies
    within its polygon (pdm_observation.py:206-216, shapely ``within``): a connector holding
    the whole box is ignored (the empty road's proposals); with the rear bumper 0.13 m outside
    it, the polygon is a lead at distance 0 and the ego, at 5 m/s, stands within 5 m."""
    held, overlapped = proposals(_light_road(_rect(-3.0, 20.0), speed=5.0)), proposals(_light_road(_rect(-1.0, 20.0), speed=5.0))
    empty = _empty_road(5.0)
    torch.testing.assert_close(held, empty, rtol=0, atol=0)
    assert overlapped[:, -1, 0].max().item() < 5.0 < empty[4::5, -1, 0].min().item()


def test_a_red_connector_leads_by_its_centroid():
    """Under the ego, the light leads only while its polygon's centroid projects ahead of the
    ego's rear axle (pdm_generator.py:264-278): a connector 2 m wide (it cannot hold the ego)
    from 30 m behind to 8 m ahead is ignored, one from 2 m behind to 30 m ahead stops the ego
    (at 5 m/s: within 5 m). At 10 m/s it would brake only until its rear axle passes the
    centroid (14 m), then drive on."""
    empty = _empty_road(5.0)
    behind = proposals(_light_road(_rect(-30.0, 8.0, -1.0, 1.0), speed=5.0))
    ahead = proposals(_light_road(_rect(-2.0, 30.0, -1.0, 1.0), speed=5.0))
    torch.testing.assert_close(behind, empty, rtol=0, atol=0)
    assert ahead[:, -1, 0].max().item() < 5.0


def test_red_connectors_off_the_route_green_or_beside_the_corridor_are_ignored():
    """Only red lights on on-route connectors are obstacles (pdm_observation.py:385-395), and
    only where the polygon meets a path's driving corridor (pdm_generator.py:333-342): a red
    connector off the route, a green one, and an on-route red one in the next lane (y from
    2.5 m: beyond the +1 m path's corridor, which reaches y = 2.15 m) leave the proposals
    those of the empty road; moved to y from 2.0 m it reaches into the +1 m path's corridor
    only, which stops for it. Rules 7 stopped every path for the next lane's light."""
    empty = _empty_road()
    for bd in (_light_road(_rect(40.0, 52.0), on_route=False), _light_road(_rect(40.0, 52.0), np.zeros(11, dtype=bool)),
               _light_road(_rect(40.0, 52.0, 2.5, 6.0))):
        torch.testing.assert_close(proposals(bd), empty, rtol=0, atol=0)
    edge = proposals(_light_road(_rect(40.0, 52.0, 2.0, 5.5)))
    torch.testing.assert_close(edge[:10], empty[:10], rtol=0, atol=0)  # centreline, -1 m
    assert (edge[14, -1, 0] < empty[14, -1, 0] - 5.0).item()  # +1 m, fastest


def test_the_red_state_is_read_at_the_right_time():
    """A light red for t = 0 .. 1.5 s and green from 2.0 s: NAVSIM's PDM-Closed holds the red
    of t = 0 (the proposals of a light red throughout); reading each step's 2 Hz state
    (``leads_from_logged_future``), the lead row of step 20 (t = 2.0 s, state 4) is the first
    to see green, so the poses agree with the always-red ones through step 20 and part at
    step 21."""
    polygon = _rect(25.0, 37.0)
    changing, always = _light_road(polygon, RED_THEN_GREEN), _light_road(polygon)
    torch.testing.assert_close(proposals(changing), proposals(always), rtol=0, atol=0)
    a, b = proposals(always, LOGGED), proposals(changing, LOGGED)
    torch.testing.assert_close(b[:, :21], a[:, :21], rtol=0, atol=0)
    assert (b[:, 21, 0] > a[:, 21, 0] + 1e-6).any()
    assert (b[4::5, -1, 0] > 25.0).all()  # it drives into the connector once it is green


# --------------------------------------------------------------------------------------
# What PDM-Closed sees: the objects of t = 0 forecast at constant velocity (SCORER_RULES 5)
# --------------------------------------------------------------------------------------
def _braking_lead(speed: float = 10.0, brake_at: float = 1.0, decel: float = 8.0):
    """A car 20 m ahead at ``speed`` on a straight road that brakes hard (``decel`` m/s^2)
    from ``brake_at`` s in the log until it stands."""
    bd = straight_road(speed, lanes=1, x1=300.0)
    t = np.clip(LOG_T, 0.0, None)
    tb = np.clip(t - brake_at, 0.0, speed / decel)
    x = 20.0 + speed * np.minimum(LOG_T, brake_at) + speed * tb - 0.5 * decel * tb**2
    v = np.where(t < brake_at, speed, speed - decel * tb)
    bd.add_object_log(np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1), np.stack([v, np.zeros_like(v)], -1))
    return bd


def test_a_lead_braking_in_the_log_is_not_seen_braking():
    """A lead 20 m ahead at 10 m/s brakes at 8 m/s^2 from t = 1 s in the log. NAVSIM's
    PDM-Closed sees the lead of t = 0 only and forecasts it at 10 m/s: its proposals are
    those of a lead driving on at 10 m/s for the whole horizon, exactly; reading the logged
    future (privileged), PDM-Closed brakes for it and ends at least 3 m shorter at 4 s."""
    braking = _braking_lead()
    steady = _braking_lead(brake_at=100.0)  # the same lead, never braking
    default, logged = proposals(braking), proposals(braking, LOGGED)
    torch.testing.assert_close(default, proposals(steady), rtol=0, atol=0)
    torch.testing.assert_close(proposals(steady, LOGGED), proposals(steady), rtol=0, atol=1e-9)
    # the trajectories agree until the braking lead's gap first counts, then part
    gap = default[:, -1, 0] - logged[:, -1, 0]  # [15] metres more driven by 4 s
    assert gap[4::5].min().item() > 3.0
    assert (gap >= -1e-9).all()
    # and the EP normaliser, PDM-Closed's chosen trajectory, moves with it
    scenes = stack_scenes([braking])
    x_cv = PDMScorer("v1").pdm_closed_states(scenes)[0, -1, 0].item()
    x_log = PDMScorer("v1", idm=LOGGED).pdm_closed_states(scenes)[0, -1, 0].item()
    assert x_cv > x_log + 3.0
    np.testing.assert_allclose(default.numpy(), pdm_closed_proposals_reference(scenes[0]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(logged.numpy(), pdm_closed_proposals_reference(scenes[0], logged_future=True), rtol=0, atol=1e-6)


def test_the_forecast_moves_along_the_heading_at_0_2_s_samples():
    """A car at rest heading +x with a velocity pointing 30 deg off its heading is moved along
    its heading at its full speed (NAVSIM's dxy), sampled every 0.2 s; a car whose velocity
    points backwards is moved backwards; an object absent at t = 0 or beyond 100 m from the
    ego's centre is not seen."""
    from idol_rl.sim.pdm_closed import _constant_velocity_forecast

    bd = straight_road(10.0, lanes=1, x1=300.0)
    a = math.radians(30.0)
    bd.add_object(30.0, 0.0, 0.0, 0.0)
    bd.add_object_log(np.stack([np.full_like(LOG_T, 30.0), np.zeros_like(LOG_T), np.zeros_like(LOG_T)], -1),
                      np.stack([np.full_like(LOG_T, 5.0 * math.cos(a)), np.full_like(LOG_T, 5.0 * math.sin(a))], -1))
    bd.add_object_log(np.stack([np.full_like(LOG_T, 30.0), np.zeros_like(LOG_T), np.zeros_like(LOG_T)], -1),
                      np.stack([np.full_like(LOG_T, -4.0), np.zeros_like(LOG_T)], -1))
    _appearing_car(bd, 50.0, 5.0, first_step=1)
    bd.add_object(102.0, 0.0, 0.0, 5.0)  # centre 100.5 m from the ego's centre
    scenes = stack_scenes([bd])
    pose0 = scenes["world", "ego", "pose"][:, CURRENT_INDEX].double()
    pose, valid, vel = _constant_velocity_forecast(scenes, pose0, 40, IDMConfig(), torch.float64)
    t = torch.arange(41) // 2 * 2 * 0.1
    torch.testing.assert_close(pose[0, 1, :, 0], 30.0 + 5.0 * t.double())
    torch.testing.assert_close(pose[0, 1, :, 1], torch.zeros(41, dtype=torch.float64))
    torch.testing.assert_close(pose[0, 2, :, 0], 30.0 - 4.0 * t.double())
    torch.testing.assert_close(pose[0, 1:3, :, 2], torch.zeros(2, 41, dtype=torch.float64))
    assert valid[0, 1:3].all() and not valid[0, 3].any() and not valid[0, 4].any()
    torch.testing.assert_close(vel[0, 2, :, 0], torch.full((41,), 4.0, dtype=torch.float64))  # its speed, its heading


def test_the_lights_of_t_0_hold():
    """A light turning red at 1 s in the log: NAVSIM's PDM-Closed holds the green of t = 0
    (its proposals are those of the empty road); reading each step's lights, it stops."""
    empty = straight_road(10.0, lanes=1, x1=300.0)
    light = straight_road(10.0, lanes=1, x1=300.0)
    red = np.zeros(11, dtype=bool)
    red[2:] = True  # 1.0 s on
    light.add_light([[40.0, -2.0], [46.0, -2.0], [46.0, 2.0], [40.0, 2.0]], red)
    torch.testing.assert_close(proposals(light), proposals(empty), rtol=0, atol=0)
    assert (proposals(light, LOGGED)[4::5, -1, 0] < proposals(empty)[4::5, -1, 0] - 1.0).all()


# --------------------------------------------------------------------------------------
# Item 7: PDM-Closed's 41 states are the EP normaliser's reference
# --------------------------------------------------------------------------------------
def test_the_normaliser_tracks_pdm_closeds_states():
    """By default the scorer tracks PDM-Closed's 41 states as they are (pose 0 included): the
    same numbers as passing ``pdm_closed_states``, and as the reference scorer given them.
    Its 8 poses, passed instead, are re-interpolated from the ego's pose: another normaliser."""
    bd = straight_road(10.0, lanes=2)
    bd.add_object(30.0, 0.0, 0.0, 6.0)  # PDM-Closed follows a slower car
    scenes = stack_scenes([bd])
    scorer = PDMScorer("v1")
    states = scorer.pdm_closed_states(scenes)  # [1, 41, 3]
    assert states.shape == (1, 41, 3)
    torch.testing.assert_close(scorer.pdm_closed(scenes), states[:, 5::5])
    plans = torch.stack([constant_plan(5.0), constant_plan(6.0)])[None]
    default = scorer(scenes, plans)
    given = scorer(scenes, plans, pdm_closed=states)
    for key in (*scorer.metric_keys, "pdms"):
        assert torch.equal(default[key], given[key]), key
    torch.testing.assert_close(default["pdm_closed_reference"][0, 0], states[0].double().float())
    torch.testing.assert_close(default["pdm_closed_trajectory"][0, 0], states[0, 5::5])
    for k in range(2):
        ref = score_reference(scenes[0], plans[0, k], states[0], "v1")
        assert default["ep"][0, k].item() == pytest.approx(ref["ep"], abs=1e-6)
    # the normaliser is the progress of the states tracked as they are
    tracked = scorer.simulate(scenes, states[:, None])  # [1, 1, 41, 11]
    assert default["ep"][0, 0].item() == pytest.approx(default["progress"][0, 0].item() / _centre_progress(tracked[0, 0]), rel=1e-5)
    eight = scorer(scenes, plans, pdm_closed=scorer.pdm_closed(scenes))
    assert not torch.equal(eight["ep"], default["ep"])


def _centre_progress(states: torch.Tensor) -> float:
    """Progress of the box centre along +x (the straight route) over the 41 states."""
    centre_x = states[:, 0] + EGO_REAR_AXLE_TO_CENTER * torch.cos(states[:, 2])
    return float(centre_x[-1] - centre_x[0])


def test_pose_zero_is_the_ego_on_the_chosen_path():
    """NAVSIM's proposals start at the ego's projection on their path, not at the ego: a
    proposal on the +1 m path starts 1 m to the ego's left."""
    props = proposals(straight_road(10.0, lanes=2))
    torch.testing.assert_close(props[:5, 0], torch.zeros(5, 3, dtype=props.dtype))
    torch.testing.assert_close(props[10:, 0, 1], torch.ones(5, dtype=props.dtype))
    torch.testing.assert_close(props[5:10, 0, 1], -torch.ones(5, dtype=props.dtype))


def test_the_observation_leaves_the_scenes_unchanged():
    """pdm_closed_observation forecasts into a copy: the scenes keep their logged future, and
    the privileged option returns them as they are."""
    from idol_rl.sim.pdm_closed import pdm_closed_observation

    scenes = stack_scenes([_braking_lead()])
    before = scenes["world", "objects", "pose"].clone()
    seen = pdm_closed_observation(scenes)
    assert torch.equal(scenes["world", "objects", "pose"], before)
    assert not torch.equal(seen["world", "objects", "pose"], before)
    torch.testing.assert_close(seen["world", "objects", "pose"][:, :, :CURRENT_INDEX + 1], before[:, :, :CURRENT_INDEX + 1])
    assert pdm_closed_observation(scenes, LOGGED) is scenes


# --------------------------------------------------------------------------------------
# What PDM-Closed sees: the nearest objects of each type (SCORER_RULES 6)
# --------------------------------------------------------------------------------------
UNCAPPED = IDMConfig(max_vehicles=None, max_pedestrians=None, max_bicycles=None, max_static_objects=None)


@pytest.mark.parametrize(("lead_cls", "side_cls", "n_side", "seen"), [
    (ObjectClass.VEHICLE, ObjectClass.VEHICLE, 50, False),
    (ObjectClass.VEHICLE, ObjectClass.VEHICLE, 49, True),
    (ObjectClass.PEDESTRIAN, ObjectClass.PEDESTRIAN, 25, False),
    (ObjectClass.PEDESTRIAN, ObjectClass.PEDESTRIAN, 24, True),
    (ObjectClass.BICYCLE, ObjectClass.BICYCLE, 10, False),
    (ObjectClass.BICYCLE, ObjectClass.BICYCLE, 9, True),
    (ObjectClass.TRAFFIC_CONE, ObjectClass.TRAFFIC_CONE, 50, False),  # cones, barriers, signs, generic: one list
    (ObjectClass.TRAFFIC_CONE, ObjectClass.TRAFFIC_CONE, 49, True),
    (ObjectClass.PEDESTRIAN, ObjectClass.VEHICLE, 50, True),  # each type has its own cap
    (ObjectClass.TRAFFIC_CONE, ObjectClass.VEHICLE, 50, True),
    (ObjectClass.VEHICLE, ObjectClass.BICYCLE, 10, True),
], ids=lambda v: v.name.lower() if isinstance(v, ObjectClass) else str(v))
def test_pdm_closed_sees_the_nearest_of_each_type(lead_cls, side_cls, n_side, seen):
    """NAVSIM's object manager keeps the 50 vehicles, 25 pedestrians, 10 bicycles and 50 static
    objects nearest to the ego's centre (pdm_object_manager.py:13-18, :178-186, :207-214). A
    lead standing 58.5 m ahead, first in the scene's order, behind ``n_side`` nearer objects
    beside the road: past its type's cap it is unseen (PDM-Closed drives as on the empty road),
    under it PDM-Closed stops for it as for the lead alone; uncapped it is always seen."""
    scene, alone = _capped_scene(lead_cls, side_cls, n_side), _capped_scene(lead_cls, side_cls, 0)
    empty = proposals(straight_road(10.0, lanes=1, x1=300.0))
    stops = proposals(alone)
    assert (stops[4::5, -1, 0] < empty[4::5, -1, 0] - 1.0).all()  # the lead alone stops PDM-Closed
    torch.testing.assert_close(proposals(scene), stops if seen else empty, rtol=0, atol=1e-9)
    torch.testing.assert_close(proposals(scene, UNCAPPED), stops, rtol=0, atol=1e-9)


def test_the_cap_moves_the_ep_normaliser():
    """51 vehicles, the lead the farthest: PDM-Closed's chosen trajectory (the EP normaliser) is
    the empty road's, 10 m and more ahead of the one that stops for the lead (uncapped); both
    agree with NAVSIM's generator, transcribed with its caps."""
    bd = _capped_scene(ObjectClass.VEHICLE, ObjectClass.VEHICLE, 50)
    scenes = stack_scenes([bd])
    capped = PDMScorer("v1").pdm_closed_states(scenes)[0]
    uncapped = PDMScorer("v1", idm=UNCAPPED).pdm_closed_states(scenes)[0]
    empty = PDMScorer("v1").pdm_closed_states(stack_scenes([straight_road(10.0, lanes=1, x1=300.0)]))[0]
    torch.testing.assert_close(capped, empty, rtol=0, atol=1e-6)
    assert capped[-1, 0].item() > uncapped[-1, 0].item() + 10.0
    np.testing.assert_allclose(proposals(bd).numpy(), pdm_closed_proposals_reference(scenes[0]), rtol=0, atol=1e-6)


def test_the_caps_rank_by_distance_ties_in_scene_order():
    """The caps keep the nearest, not the first in the scene's order; of equally distant objects
    the earlier ones (a stable sort)."""
    from idol_rl.sim.pdm_closed import _nearest_per_type

    cfg = IDMConfig(max_vehicles=2, max_static_objects=1)
    veh, cone = int(ObjectClass.VEHICLE), int(ObjectClass.TRAFFIC_CONE)
    cls = torch.tensor([[veh, veh, cone, veh, veh, int(ObjectClass.BARRIER)]])
    distance = torch.tensor([[30.0, 10.0, 50.0, 10.0, 10.0, 5.0]])
    candidates = torch.tensor([[True, True, True, True, False, True]])
    keep = _nearest_per_type(candidates, distance, cls, cfg)
    assert keep.tolist() == [[False, True, False, True, False, True]]


# --------------------------------------------------------------------------------------
# What PDM-Closed sees: objects the ego overlaps at t = 0 are ignored (SCORER_RULES 6)
# --------------------------------------------------------------------------------------
KEEP_OVERLAPS = IDMConfig(ignore_initial_overlaps=False)


def test_an_object_the_ego_overlaps_at_t_0_is_ignored():
    """A car standing 0.3 m into the ego's front at t = 0 (its centre outside the ego's box):
    NAVSIM puts it on ``collided_track_ids`` (pdm_observation.py:206-220, shapely
    ``intersects`` of the boxes of t = 0) and PDM-Closed ignores it as a lead
    (pdm_generator.py:263) and when it ranks its proposals (NC, TTC): PDM-Closed drives as on
    the empty road. Kept (opt-out), PDM-Closed brakes for it at ``decel_max`` from the start
    (and, unable to stop in time, drives through it: its fastest proposals end 8.4 m short of the
    empty road's at 4 s);
    0.3 m clear of the ego it is seen either way. The candidates' own NC still counts it (NAVSIM's scoring observation has
    no ``collided_track_ids``)."""
    empty_bd, overlap_bd, clear_bd = straight_road(10.0, lanes=1, x1=300.0), _front_car(-0.3), _front_car(0.3)
    empty = proposals(empty_bd)
    torch.testing.assert_close(proposals(overlap_bd), empty, rtol=0, atol=1e-9)
    fastest = slice(4, None, 5)  # the slower targets brake to their speed anyway
    assert (proposals(overlap_bd, KEEP_OVERLAPS)[fastest, -1, 0] < empty[fastest, -1, 0] - 5.0).all()
    assert (proposals(clear_bd)[fastest, -1, 0] < empty[fastest, -1, 0] - 5.0).all()
    torch.testing.assert_close(proposals(clear_bd), proposals(clear_bd, KEEP_OVERLAPS), rtol=0, atol=0)
    # the EP normaliser: PDM-Closed's chosen trajectory
    scorer = PDMScorer("v1")
    overlap, empty_scenes = stack_scenes([overlap_bd]), stack_scenes([empty_bd])
    torch.testing.assert_close(scorer.pdm_closed_states(overlap), scorer.pdm_closed_states(empty_scenes), rtol=0, atol=1e-6)
    kept = PDMScorer("v1", idm=KEEP_OVERLAPS).pdm_closed_states(overlap)
    assert kept[0, -1, 0].item() < scorer.pdm_closed_states(overlap)[0, -1, 0].item() - 5.0
    assert scorer(overlap, constant_plan(10.0)[None, None])["nc"].item() == 0.0


def test_the_overlap_test_is_box_intersection():
    """"Overlap" is the boxes of t = 0 intersecting (touching counts, as shapely's
    ``intersects``), not the object's centre in the ego's box: a car 0.2 m over the ego's
    side, centre outside, is ignored; 1 mm clear it is not. The ego's box is its footprint
    about the box centre (rear axle + 1.461 m): a car 5 cm behind the rear bumper is clear,
    though a box about the rear axle would hold it; the object's box turns with its heading."""
    from idol_rl.sim.pdm_closed import _overlapping_ego

    bd = straight_road(10.0, lanes=1, x1=300.0)
    half_w = EGO_WIDTH / 2 + 1.0  # ego's half width + the car's
    bd.add_object(EGO_REAR_AXLE_TO_CENTER, half_w - 0.2, 0.0, 0.0)  # 0.2 m over the left side
    bd.add_object(EGO_REAR_AXLE_TO_CENTER, -(half_w + 1e-3), 0.0, 0.0)  # 1 mm clear of the right side
    bd.add_object(EGO_FRONT_LENGTH + 2.25 - 0.05, 0.0, 0.0, 0.0)  # 5 cm into the front bumper
    bd.add_object(-(EGO_LENGTH - EGO_FRONT_LENGTH) - 2.25 - 0.05, 0.0, 0.0, 0.0)  # 5 cm behind the rear bumper
    bd.add_object(EGO_FRONT_LENGTH + 1.5, 0.0, 0.0, 0.0)  # along the road: 0.75 m into the front bumper
    bd.add_object(EGO_FRONT_LENGTH + 1.5, 0.0, math.pi / 2, 0.0)  # across it, same centre: 0.5 m clear
    scenes = stack_scenes([bd])
    pose0 = scenes["world", "ego", "pose"][:, CURRENT_INDEX].double()
    assert _overlapping_ego(scenes, pose0, torch.float64)[0].tolist() == [True, False, True, False, True, False]


def test_an_overlapped_object_takes_its_place_under_the_cap():
    """NAVSIM caps the objects first (``get_nearest_objects``) and finds the overlapped ones in
    what it kept: with a car overlapping the ego, 49 beside the road and the lead, the lead is
    the 51st vehicle and unseen although the overlapped car is ignored; overlaps kept or not,
    the same. Uncapped, PDM-Closed stops for the lead."""
    bd = _overlap_then_cap_scene()
    empty = proposals(straight_road(10.0, lanes=1, x1=300.0))
    torch.testing.assert_close(proposals(bd), empty, rtol=0, atol=1e-9)
    uncapped = proposals(bd, UNCAPPED)
    assert (uncapped[4::5, -1, 0] < empty[4::5, -1, 0] - 1.0).all()
    torch.testing.assert_close(uncapped, proposals(_capped_scene(ObjectClass.VEHICLE, ObjectClass.VEHICLE, 0)), rtol=0, atol=1e-9)
