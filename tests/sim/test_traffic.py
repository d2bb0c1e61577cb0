"""Reactive IDM traffic (idol_rl.sim.traffic): hand-built straight-road scenes, each pinning
one of NAVSIM v2's behaviours, and a 1-D reference of NAVSIM's per-agent rule on one lane
(straight rails: the path-coordinate geometry is exact there)."""

from __future__ import annotations

import math

import pytest
import torch

from idol_rl.data.keys import CURRENT_INDEX, EGO_LENGTH, EGO_WIDTH, ObjectClass
from idol_rl.sim.tracker import NUM_STATES, StateIndex
from idol_rl.sim.traffic import ReactiveTrafficConfig, lane_rails, reactive_traffic
from tests.sim.builders import LANE_WIDTH, SceneBuilder, arc, junction, polyline, stack_scenes, straight_road

CFG = ReactiveTrafficConfig()
X0, X1 = -40.0, 210.0  # the road of every scene: beyond the 200 m crop, so it continues


def ego_states(speed: float, y=None, x0: float = 0.0) -> torch.Tensor:
    """[41, 11] ego states at constant speed along +x; y(t) an optional lateral path."""
    t = torch.arange(NUM_STATES, dtype=torch.float64) * 0.1
    s = torch.zeros(NUM_STATES, 11, dtype=torch.float64)
    s[:, StateIndex.X] = x0 + speed * t
    if y is not None:
        s[:, StateIndex.Y] = y(t)
        dy = torch.gradient(s[:, StateIndex.Y], spacing=0.1)[0]
        s[:, StateIndex.HEADING] = torch.atan2(dy, torch.full_like(dy, max(speed, 1e-3)))
    s[:, StateIndex.VELOCITY_X] = speed
    return s


def lane_change(t: torch.Tensor) -> torch.Tensor:
    """Into the left lane (y = 3.5 m) over the first 2 s."""
    r = (t / 2.0).clamp(0, 1)
    return LANE_WIDTH * r * r * (3 - 2 * r)


def reference_single_file(agents, lane_end: float, ego=None, cfg: ReactiveTrafficConfig = CFG, v0: float = 15.0, steps: int = 40, sequential: bool = False,
                          curvature: float = 0.0):
    """NAVSIM's rule for IDM agents on one straight lane (1-D), in NAVSIM's order
    (``sequential``: agents in list order, each seeing those before it moved) or all at once.

    agents: list of (progress of the box centre, speed, length); ego: optional [41, 2] of
    (progress of the rear axle, speed), the box NAVSIM sees centred on the rear axle.
    On a lane of constant ``curvature`` the lead's speed is projected by the cosine of the
    agents' heading difference (navsim_idm_agent_manager.py:103-114); gaps stay arc lengths.
    Returns [steps + 1, n] progress and speed."""
    s = [a[0] for a in agents]
    v = [a[1] for a in agents]
    lengths = [a[2] for a in agents]
    moved = [False] * len(s)
    hist_s, hist_v = [list(s)], [list(v)]

    def interval(j, s, v):
        hi = s[j] + lengths[j] / 2
        if moved[j]:  # the projected footprint: box + v T ahead, clamped to the path
            hi = max(hi, min(s[j] + lengths[j] / 2 + v[j] * cfg.headway_time, lane_end))
        return s[j] - lengths[j] / 2, hi

    for k in range(1, steps + 1):
        cur_s, cur_v = list(s), list(v)  # what the agents see (Jacobi: the previous step)
        for i in range(len(s)):
            obstacles = [(*interval(j, cur_s, cur_v), cur_v[j] * math.cos(curvature * (cur_s[j] - cur_s[i])), j) for j in range(len(s))]
            if ego is not None:
                xe, ve = ego[k - 1]
                obstacles.append((xe - EGO_LENGTH / 2, xe + EGO_LENGTH / 2, ve, -1))
            lo_i, hi_i = interval(i, cur_s, cur_v)
            best = None
            for o_lo, o_hi, o_v, j in obstacles:
                if j == i or o_hi < min(cur_s[i], lane_end) or o_lo > lane_end:
                    continue  # not on the path to go
                gap = max(o_lo - hi_i, lo_i - o_hi, 0.0)
                if best is None or gap < best[0]:
                    best = (gap, o_v)
            if best is None:
                rel, lead_v, l_rear = lane_end - cur_s[i], 0.0, lengths[i] / 2
            else:
                rel, lead_v, l_rear = best[0], best[1], 0.0
            vi = cur_v[i]
            s_alpha = max(rel - l_rear, cfg.min_gap_to_lead_agent)
            s_star = cfg.min_gap_to_lead_agent + vi * cfg.headway_time + vi * (vi - lead_v) / (2 * math.sqrt(cfg.accel_max * cfg.decel_max))
            acc = cfg.accel_max * (1 - (vi / v0) ** 4 - (s_star / s_alpha) ** 2)
            acc = min(max(acc, -cfg.decel_max), cfg.accel_max)
            s[i], v[i] = cur_s[i] + 0.1 * vi, max(vi + 0.1 * acc, 0.0)
            if sequential:
                cur_s[i], cur_v[i] = s[i], v[i]
                moved[i] = True
        moved = [True] * len(s)
        hist_s.append(list(s))
        hist_v.append(list(v))
    return torch.tensor(hist_s, dtype=torch.float64), torch.tensor(hist_v, dtype=torch.float64)


def road(**kw):
    return straight_road(10.0, lanes=2, x0=X0, x1=X1, **kw)


END = (X1 - X0) + CFG.crop_extension  # the lanes run past the crop: continued by 1 km


def test_free_road_vehicle_approaches_target_speed_at_most_accel_max():
    bd = road()
    bd.add_object(30.0, LANE_WIDTH, 0.0, 5.0)  # left lane, speed limit 15 m/s
    out = reactive_traffic(stack_scenes([bd]), ego_states(10.0)[None, None])
    v = out["velocity"][0, 0, 0].double().norm(dim=-1)  # [41]
    assert bool(out["idm"][0, 0, 0, 1:].all()) and not bool(out["idm"][0, 0, 0, 0])
    dv = torch.diff(v)
    assert bool((dv > 0).all()) and bool((dv <= CFG.accel_max * CFG.dt + 1e-5).all())
    ref_s, ref_v = reference_single_file([(30.0 - X0, 5.0, 4.5)], END)
    torch.testing.assert_close(v, ref_v[:, 0], atol=1e-4, rtol=0)
    torch.testing.assert_close(out["pose"][0, 0, 0, :, 0].double() - X0, ref_s[:, 0], atol=2e-3, rtol=0)
    assert float(out["pose"][0, 0, 0, 1:, 1].sub(LANE_WIDTH).abs().max()) < 1e-4  # on its lane's centreline
    assert 5.0 < float(v[-1]) < 15.0


def test_follower_keeps_the_idm_gap_behind_a_slower_vehicle():
    bd = road()
    bd.add_object(20.0, LANE_WIDTH, 0.0, 4.0)  # slower leader
    bd.add_object(-10.0, LANE_WIDTH, 0.0, 10.0)  # follower, 25.5 m bumper to bumper
    out = reactive_traffic(stack_scenes([bd]), ego_states(10.0)[None, None])
    ref_s, ref_v = reference_single_file([(20.0 - X0, 4.0, 4.5), (-10.0 - X0, 10.0, 4.5)], END)
    x = out["pose"][0, 0, :, :, 0].double() - X0  # [2, 41]
    torch.testing.assert_close(x.T, ref_s, atol=5e-3, rtol=0)
    torch.testing.assert_close(out["velocity"][0, 0, :, :, 0].double().T, ref_v, atol=1e-3, rtol=0)
    gap = (x[0] - x[1]) - 4.5  # bumper to bumper
    assert float(gap.min()) > CFG.min_gap_to_lead_agent
    v_f = out["velocity"][0, 0, 1, :, 0]
    assert float(v_f.min()) < 10.0 - 3.0  # it braked for the leader
    # NAVSIM's gap excludes v T ahead of the follower: it settles near s0 + 2 v T, not s0 + v T.
    assert abs(float(gap[-1]) - (CFG.min_gap_to_lead_agent + 2 * CFG.headway_time * float(v_f[-1]))) < 1.5
    # The first step measures the gap from the box, later ones from the projected footprint
    # (box + v T): the follower brakes harder from step 2 on than the bumper gap alone asks.
    a = torch.diff(v_f.double()) / 0.1
    assert float(a[1]) < float(a[0])


def test_sequential_update_is_navsims_order():
    # NAVSIM updates agents one after the other in track order; the default updates them
    # at once (Jacobi). Both against the 1-D reference of the same order; in single file the
    # two differ by the one-step delay only.
    bd = road()
    bd.add_object(20.0, LANE_WIDTH, 0.0, 4.0)  # the leader first in the track list: the
    bd.add_object(-10.0, LANE_WIDTH, 0.0, 10.0)  # follower sees it moved (sequential)
    scenes = stack_scenes([bd])
    ego = ego_states(10.0)[None, None]
    agents = [(20.0 - X0, 4.0, 4.5), (-10.0 - X0, 10.0, 4.5)]
    seq = reactive_traffic(scenes, ego, ReactiveTrafficConfig(sequential=True))
    jac = reactive_traffic(scenes, ego)
    ref_seq = reference_single_file(agents, END, sequential=True)[0]
    ref_jac = reference_single_file(agents, END)[0]
    torch.testing.assert_close(seq["pose"][0, 0, :, :, 0].double().T - X0, ref_seq, atol=5e-3, rtol=0)
    torch.testing.assert_close(jac["pose"][0, 0, :, :, 0].double().T - X0, ref_jac, atol=5e-3, rtol=0)
    assert float((ref_seq - ref_jac).abs().max()) > 1e-3  # the orders do differ here
    assert float((seq["pose"][0, 0, :, -1, 0] - jac["pose"][0, 0, :, -1, 0]).abs().max()) < 0.5


def test_vehicle_brakes_for_the_ego_entering_its_lane_and_proposals_are_independent():
    bd = road()
    bd.add_object(-16.0, LANE_WIDTH, 0.0, 10.0)  # left lane, behind the ego
    scenes = stack_scenes([bd])
    stay = ego_states(10.0)
    cut_in = ego_states(10.0, lane_change)
    both = reactive_traffic(scenes, torch.stack([stay, cut_in])[None])
    v_stay = both["velocity"][0, 0, 0, :, 0]
    v_cut = both["velocity"][0, 1, 0, :, 0]
    assert float(v_cut[-1]) < float(v_stay[-1]) - 1.0
    assert float(torch.diff(v_cut).min()) < -0.1  # decelerating at some step
    # The proposal that stays in its lane leaves the vehicle on its free-road course.
    _, ref_v = reference_single_file([(-16.0 - X0, 10.0, 4.5)], END)
    torch.testing.assert_close(v_stay.double(), ref_v[:, 0], atol=1e-4, rtol=0)
    # Each proposal alone gives the same tracks as in the batch.
    for i, st in enumerate((stay, cut_in)):
        alone = reactive_traffic(scenes, st[None, None])
        for key in ("pose", "velocity", "valid", "idm"):
            assert torch.equal(alone[key][0, 0], both[key][0, i]), key


def test_ego_box_is_centred_on_the_rear_axle_as_navsim_builds_it():
    # A vehicle stopped 6 m ahead of the ego's rear axle in the ego's lane: NAVSIM's ego box
    # (rear axle +- 2.588 m) and the true box (-1.127 .. +4.049 m) give different gaps.
    bd = road()
    bd.add_object(-12.0, 0.0, 0.0, 8.0)  # behind the ego in its lane
    scenes = stack_scenes([bd])
    ego = ego_states(8.0)[None, None]
    navsim = reactive_traffic(scenes, ego)
    true_box = reactive_traffic(scenes, ego, ReactiveTrafficConfig(navsim_ego_box=False))
    ego_track = torch.stack([ego[0, 0, :, 0] - X0, ego[0, 0, :, 3]], -1).tolist()
    _, ref_v = reference_single_file([(-12.0 - X0, 8.0, 4.5)], END, ego=ego_track)
    torch.testing.assert_close(navsim["velocity"][0, 0, 0, :, 0].double(), ref_v[:, 0], atol=1e-3, rtol=0)
    # The true box sits 1.46 m further ahead: the follower brakes less.
    assert float(true_box["velocity"][0, 0, 0, -1, 0]) > float(navsim["velocity"][0, 0, 0, -1, 0]) + 0.05


def test_vehicles_beyond_the_radius_leave_the_rollout():
    bd = road()
    bd.add_object(150.0, LANE_WIDTH, 0.0, 10.0)  # > 100 m from the ego: removed at step 1
    bd.add_object(95.0, LANE_WIDTH, 0.0, 12.0)  # leaves the radius during the rollout
    scenes = stack_scenes([bd])
    ego = ego_states(0.0)[None, None]
    out = reactive_traffic(scenes, ego)
    valid = out["valid"][0, 0]
    assert bool(valid[:, 0].all())  # t = 0 is the log for every object
    assert not bool(valid[0, 1:].any())  # NAVSIM drops it (vehicles are not log-replayed)
    x1 = out["pose"][0, 0, 1, :, 0]
    inside = valid[1, 1:]
    assert bool(inside[0]) and not bool(inside[-1])
    last_in = int(inside.long().argmin())  # first step it is gone
    assert float(x1[last_in]) <= CFG.radius + 12.0 * 0.1 and float(x1[last_in]) > CFG.radius - 1.5  # left at ~100 m
    assert not bool(inside[last_in:].any())  # for good
    # Opt-in: vehicles that are not, or no longer, IDM agents follow their log.
    replay = reactive_traffic(scenes, ego, ReactiveTrafficConfig(log_replay_non_idm=True))
    log = scenes["world", "objects", "pose"][0, 0, CURRENT_INDEX : CURRENT_INDEX + NUM_STATES]
    assert torch.equal(replay["pose"][0, 0, 0], log) and bool(replay["valid"][0, 0, 0].all())
    assert not bool(replay["idm"][0, 0, 0].any())


def test_pedestrians_bicycles_and_static_objects_are_copied_from_the_log():
    bd = road()
    bd.add_object(15.0, -3.0, math.pi / 2, 1.2, cls=ObjectClass.PEDESTRIAN, size=(0.6, 0.6, 1.7))
    bd.add_object(40.0, 0.0, 0.0, 4.0, cls=ObjectClass.BICYCLE, size=(1.8, 0.6, 1.5))
    bd.add_object(25.0, 0.0, 0.0, 0.0, cls=ObjectClass.TRAFFIC_CONE, size=(0.4, 0.4, 0.7))
    bd.add_object(30.0, LANE_WIDTH, 0.0, 0.0, cls=ObjectClass.BARRIER, size=(2.0, 0.5, 1.0))
    bd.add_object(-10.0, LANE_WIDTH, 0.0, 10.0)  # a vehicle among them
    scenes = stack_scenes([bd])
    out = reactive_traffic(scenes, torch.stack([ego_states(10.0), ego_states(10.0, lane_change)])[None])
    obj = scenes["world", "objects"]
    sl = slice(CURRENT_INDEX, CURRENT_INDEX + NUM_STATES)
    for p in range(2):
        assert torch.equal(out["pose"][0, p, :4], obj["pose"][0, :4, sl])
        assert torch.equal(out["velocity"][0, p, :4], obj["velocity"][0, :4, sl])
        assert torch.equal(out["valid"][0, p, :4], obj["valid"][0, :4, sl])
    assert not bool(out["idm"][0, :, :4].any()) and bool(out["idm"][0, :, 4, 1:].all())
    # The vehicle drives through the barrier: NAVSIM's agents see only the ego and each other.
    assert float(out["pose"][0, 0, 4, -1, 0]) > 30.0
    seen = reactive_traffic(scenes, ego_states(10.0)[None, None], ReactiveTrafficConfig(open_loop_classes=(int(ObjectClass.BARRIER),)))
    assert float(seen["pose"][0, 0, 4, -1, 0]) < 30.0 - 1.0 - 2.25  # stops behind it (opt-in)


def test_parked_off_lane_and_unsnappable_vehicles():
    bd = road()
    bd.add_object(20.0, -6.0, 0.0, 0.0)  # parked off the lanes: frozen at t = 0
    bd.add_object(60.0, -6.0, 0.0, 5.0)  # moving off the lanes: no rail, not parked: gone
    bd.add_object(1.5, 0.3, 0.0, 10.0)  # in the ego's lane, overlapping the ego box at t = 0: gone
    bd.add_object(45.0, 0.0, 0.0, 0.0)  # stopped in a lane: an IDM agent that drives off
    scenes = stack_scenes([bd])
    out = reactive_traffic(scenes, ego_states(0.0)[None, None])
    obj = scenes["world", "objects"]
    valid, idm = out["valid"][0, 0], out["idm"][0, 0]
    assert bool(valid[0].all()) and not bool(idm[0].any())
    assert torch.equal(out["pose"][0, 0, 0], obj["pose"][0, 0, CURRENT_INDEX].expand(NUM_STATES, 3))
    assert not bool(valid[1, 1:].any()) and not bool(valid[2, 1:].any())
    assert bool(idm[3, 1:].all()) and float(out["velocity"][0, 0, 3, -1, 0]) > 1.0
    off = reactive_traffic(scenes, ego_states(0.0)[None, None], ReactiveTrafficConfig(add_open_loop_parked_vehicles=False))
    assert not bool(off["valid"][0, 0, 0, 1:].any())


def test_vehicles_beyond_the_map_crop_follow_their_logged_path():
    # 70 m behind the ego the exported map has no lanes (crop: 60 m behind), NAVSIM's has:
    # the vehicle drives IDM along its log, at the speed limit of the lane ahead of it.
    bd = road()
    bd.add_object(-70.0, LANE_WIDTH, 0.0, 10.0)
    scenes = stack_scenes([bd])
    out = reactive_traffic(scenes, ego_states(10.0)[None, None])
    assert bool(out["idm"][0, 0, 0, 1:].all())
    _, ref_v = reference_single_file([(0.0, 10.0, 4.5)], 5.0 * 10.0 + CFG.crop_extension)
    torch.testing.assert_close(out["velocity"][0, 0, 0, :, 0].double(), ref_v[:, 0], atol=1e-4, rtol=0)
    assert float(out["pose"][0, 0, 0, 1:, 1].sub(LANE_WIDTH).abs().max()) < 1e-4
    off = reactive_traffic(scenes, ego_states(10.0)[None, None], ReactiveTrafficConfig(off_map_log_rails=False))
    assert not bool(off["valid"][0, 0, 0, 1:].any())


def test_a_map_without_lanes_has_no_idm_agents():
    bd = SceneBuilder(10.0)
    bd.add_object(20.0, 5.0, 0.0, 0.0)  # parked: frozen
    bd.add_object(40.0, 0.0, 0.0, 8.0)  # moving, no lane: gone
    out = reactive_traffic(stack_scenes([bd]), ego_states(10.0)[None, None])
    assert not bool(out["idm"].any())
    assert bool(out["valid"][0, 0, 0].all()) and not bool(out["valid"][0, 0, 1, 1:].any())


def test_a_lane_that_ends_inside_the_map_is_a_stopped_lead():
    bd = straight_road(10.0, lanes=1, x0=X0, x1=X1)
    bd.add_lane(polyline((X0, LANE_WIDTH), (60.0, LANE_WIDTH)), LANE_WIDTH)  # ends at x = 60 m
    bd.add_object(20.0, LANE_WIDTH, 0.0, 10.0)
    scenes = stack_scenes([bd])
    out = reactive_traffic(scenes, ego_states(10.0)[None, None])
    _, ref_v = reference_single_file([(20.0 - X0, 10.0, 4.5)], 60.0 - X0)
    torch.testing.assert_close(out["velocity"][0, 0, 0, :, 0].double(), ref_v[:, 0], atol=1e-4, rtol=0)
    assert float(out["velocity"][0, 0, 0, -1, 0]) < 7.0
    assert float(out["pose"][0, 0, 0, :, 0].max()) <= 60.0 + 1e-4  # clamped to its path


def test_junction_agents_stop_at_their_lane_end_and_ignore_red_lights():
    # NAVSIM never extends an agent's path (no traffic-light status reaches plan_route): the
    # vehicle approaching the junction stops before its lane's end at x = 20.5 m; the one on
    # the connector (inside the intersection) drives to the connector's end under a red light.
    bd = junction(8.0, red=True)
    bd.add_object(-10.0, 0.0, 0.0, 8.0)
    bd.add_object(26.0, 0.0, 0.0, 3.0)
    scenes = stack_scenes([bd])
    ego = ego_states(0.0, x0=-35.0)[None, None]
    out = reactive_traffic(scenes, ego)
    assert bool(out["idm"][0, 0, :, 1:].all())
    x = out["pose"][0, 0, :, :, 0]
    assert float(x[0, -1]) + 2.25 < 20.5 and float(out["velocity"][0, 0, 0, -1, 0]) < 3.0
    assert float(x[1, -1]) > 30.0 and float(x[1].max()) <= 34.0 + 1e-4


def test_follower_on_a_curve_stays_on_its_arc_and_behind_its_leader():
    bd = SceneBuilder(10.0)
    centre, radius = (0.0, 70.0), 60.0  # the arc starts at (0, 10), clear of the ego
    bd.add_lane(arc(centre, radius, -math.pi / 2, math.pi / 2), LANE_WIDTH, speed_limit=15.0)  # ends beyond the crop
    bd.set_route(arc(centre, radius, -math.pi / 2, math.pi / 2))
    a0, a1 = -math.pi / 2 + 30.0 / radius, -math.pi / 2 + 5.0 / radius
    for ang, v in ((a0, 4.0), (a1, 10.0)):
        bd.add_object(radius * math.cos(ang), centre[1] + radius * math.sin(ang), ang + math.pi / 2, v)
    scenes = stack_scenes([bd])
    out = reactive_traffic(scenes, ego_states(0.0)[None, None])
    assert bool(out["idm"][0, 0, :, 1:].all())
    xy = out["pose"][0, 0, :, :, :2].double()
    r = (xy - torch.tensor(centre, dtype=torch.float64)).norm(dim=-1)
    assert float((r - radius).abs().max()) < 0.02  # on the arc (chord sagitta of 0.5 m points)
    ang = torch.atan2(xy[..., 1] - centre[1], xy[..., 0])
    gap = (ang[0] - ang[1]) * radius - 4.5
    assert float(gap.min()) > CFG.min_gap_to_lead_agent
    assert float(out["velocity"][0, 0, 1].norm(dim=-1).min()) < 8.0  # braked for the leader
    # The 1-D rule on the arc: arc-length gaps, lead speeds projected by cos(heading difference).
    _, ref_v = reference_single_file([(30.0, 4.0, 4.5), (5.0, 10.0, 4.5)], math.pi * radius + CFG.crop_extension, curvature=1 / radius)
    torch.testing.assert_close(out["velocity"][0, 0].norm(dim=-1).double().T, ref_v, atol=0.03, rtol=0)


def test_corrected_variants():
    # navsim_lead_quirks=False: gaps from the agent's box and only obstacles ahead lead, so a
    # closely followed leader no longer brakes for its follower.
    bd = road()
    for x in (40.0, 28.0, 16.0):
        bd.add_object(x, LANE_WIDTH, 0.0, 12.0)
    scenes = stack_scenes([bd])
    ego = ego_states(12.0)[None, None]
    navsim = reactive_traffic(scenes, ego)
    fixed = reactive_traffic(scenes, ego, ReactiveTrafficConfig(navsim_lead_quirks=False))
    assert float(navsim["velocity"][0, 0, 0, 30, 0]) < 9.0 < 12.0 < float(fixed["velocity"][0, 0, 0, 30, 0])
    # extend_path_ends=True: a lane that ends inside the map no longer stops its agents.
    bd = straight_road(10.0, lanes=1, x0=X0, x1=X1)
    bd.add_lane(polyline((X0, LANE_WIDTH), (60.0, LANE_WIDTH)), LANE_WIDTH)
    bd.add_object(20.0, LANE_WIDTH, 0.0, 10.0)
    scenes = stack_scenes([bd])
    out = reactive_traffic(scenes, ego_states(10.0)[None, None], ReactiveTrafficConfig(extend_path_ends=True))
    assert float(out["velocity"][0, 0, 0, -1, 0]) > 9.0


def test_inputs_are_not_modified():
    bd = road()
    bd.add_object(30.0, LANE_WIDTH, 0.0, 5.0)
    bd.add_object(-16.0, LANE_WIDTH, 0.0, 10.0)
    bd.add_object(20.0, -6.0, 0.0, 0.0)
    scenes = stack_scenes([bd])
    states = torch.stack([ego_states(10.0), ego_states(10.0, lane_change)])[None]
    before_s, before_x = scenes.clone(), states.clone()
    out = reactive_traffic(scenes, states)
    out["pose"].add_(1.0)  # the result owns its tensors
    assert torch.equal(states, before_x)
    for key in before_s.keys(include_nested=True, leaves_only=True):
        assert torch.equal(scenes[key], before_s[key]), key


def test_rails_chain_the_segments_of_a_lane():
    bd = road()
    pts = polyline((X0, 7.0), (X1, 7.0))
    bd.add_lane(pts[:41], LANE_WIDTH, lane_id=5)
    bd.add_lane(pts[39:81], LANE_WIDTH, lane_id=5)  # shares two points with the piece before
    bd.add_lane(pts[79:], LANE_WIDTH, lane_id=5)
    rails = lane_rails(stack_scenes([bd]), CFG)
    assert int(rails.exists.sum()) == 3
    lengths = rails.map_length[0][rails.exists[0]]
    torch.testing.assert_close(lengths, torch.full_like(lengths, X1 - X0), atol=1e-3, rtol=0)
    assert int(rails.valid[0, 2].sum()) == len(pts) + 1  # + the crop extension


def test_deterministic_shapes_and_dtypes():
    bd = road()
    bd.add_object(30.0, LANE_WIDTH, 0.0, 5.0)
    bd.add_object(-15.0, LANE_WIDTH, 0.0, 10.0)
    bd.add_object(15.0, -3.0, 1.0, 1.0, cls=ObjectClass.PEDESTRIAN, size=(0.6, 0.6, 1.7))
    bd2 = road(seed=1)
    bd2.add_object(10.0, 0.0, 0.0, 9.0)
    scenes = stack_scenes([bd, bd2])
    states = torch.stack([ego_states(10.0), ego_states(8.0, lane_change), ego_states(0.0)])[None].expand(2, 3, -1, -1)
    a = reactive_traffic(scenes, states)
    b = reactive_traffic(scenes, states.clone())
    assert a.batch_size == torch.Size([2, 3])
    m = scenes["world", "objects", "pose"].shape[1]
    assert a["pose"].shape == (2, 3, m, NUM_STATES, 3) and a["pose"].dtype == torch.float32
    assert a["velocity"].shape == (2, 3, m, NUM_STATES, 2) and a["velocity"].dtype == torch.float32
    assert a["valid"].shape == (2, 3, m, NUM_STATES) and a["valid"].dtype == torch.bool
    assert a["idm"].shape == (2, 3, m, NUM_STATES) and a["class"].shape == (2, 3, m) and a["size"].shape == (2, 3, m, 3)
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key
    assert bool(torch.isfinite(a["pose"]).all())
    # Padded objects stay invalid; a float64 rollout agrees with float32.
    assert not bool(a["valid"][1, :, 1:].any())
    c = reactive_traffic(scenes, states, dtype=torch.float64)
    torch.testing.assert_close(c["pose"].float(), a["pose"], atol=5e-3, rtol=0)


def test_a_scene_does_not_depend_on_the_other_scenes_of_the_batch():
    # Scene b: agents on the lanes y = 7 and y = 3.5 and a vehicle left out (its snapped box
    # meets the first one's); scene a: three agents on two lanes, so that b's rollout has
    # a padding slot naming a used rail.
    a = straight_road(10.0, lanes=3, x0=X0, x1=X1)
    a.add_object(20.0, 0.0, 0.0, 9.0)
    a.add_object(-15.0, 0.0, 0.0, 11.0)
    a.add_object(30.0, LANE_WIDTH, 0.0, 8.0)
    b = straight_road(10.0, lanes=3, x0=X0, x1=X1, seed=1)
    b.add_object(25.0, 2 * LANE_WIDTH, 0.0, 6.0)
    b.add_object(10.0, LANE_WIDTH, 0.0, 12.0)
    b.add_object(27.0, 2 * LANE_WIDTH, 0.0, 6.0)
    states = torch.stack([ego_states(10.0), ego_states(10.0, lane_change)])
    both = reactive_traffic(stack_scenes([a, b]), states[None].expand(2, -1, -1, -1))
    alone = reactive_traffic(stack_scenes([b]), states[None])
    assert bool(alone["idm"][0, :, :2, 1:].all()) and not bool(alone["valid"][0, :, 2, 1:].any())
    for key in ("pose", "velocity", "valid", "idm"):
        torch.testing.assert_close(both[key][1], alone[key][0], atol=1e-5, rtol=0, msg=key)


def test_bad_inputs_name_the_key_and_shape():
    bd = road()
    bd.add_object(30.0, LANE_WIDTH, 0.0, 5.0)
    scenes = stack_scenes([bd])
    good = ego_states(10.0)[None, None]
    with pytest.raises(ValueError, match=r"states has shape \[1, 1, 40, 11\], expected \[1, P, 41, 11\]"):
        reactive_traffic(scenes, good[:, :, :40])
    with pytest.raises(ValueError, match="states has shape"):
        reactive_traffic(scenes, good[0])
    bad = scenes.clone()
    bad["world", "objects", "pose"] = bad["world", "objects", "pose"][..., :2]
    with pytest.raises(ValueError, match=r"world\.objects\.pose has shape \[1, 1, 66, 2\], expected \[1, \?, 66, 3\]"):
        reactive_traffic(bad, good)
    missing = scenes.clone()
    del missing["world", "map", "lane_kind"]
    with pytest.raises(KeyError, match=r"world\.map\.lane_kind"):
        reactive_traffic(missing, good)
    wrong = scenes.clone()
    wrong["world", "objects", "class"] = wrong["world", "objects", "class"].int()
    with pytest.raises(ValueError, match=r"world\.objects\.class has dtype torch\.int32"):
        reactive_traffic(wrong, good)
    with pytest.raises(ValueError, match="finite"):
        reactive_traffic(scenes, torch.full_like(good, float("nan")))


def test_ego_width_matters_for_the_corridor():
    # An ego beside the vehicle's lane, overlapping the corridor by a few cm only through
    # its width, counts as a lead (touching counts, as shapely's intersects).
    bd = road()
    bd.add_object(-16.0, LANE_WIDTH, 0.0, 10.0)
    scenes = stack_scenes([bd])
    hw = 2.0 / 2 + EGO_WIDTH / 2  # vehicle half width + ego half width
    near = ego_states(10.0, lambda t: torch.full_like(t, LANE_WIDTH - hw + 0.05))
    far = ego_states(10.0, lambda t: torch.full_like(t, LANE_WIDTH - hw - 0.05))
    out = reactive_traffic(scenes, torch.stack([near, far])[None])
    assert float(out["velocity"][0, 0, 0, -1, 0]) < float(out["velocity"][0, 1, 0, -1, 0]) - 0.5


def _against_reference(bd, ego: torch.Tensor, atol: float):
    from tests.sim.reference.traffic import reactive_reference

    scenes = stack_scenes([bd])
    ours = reactive_traffic(scenes, ego[None, None], ReactiveTrafficConfig(sequential=True), dtype=torch.float64)
    ref = torch.as_tensor(reactive_reference(scenes[0], ego.numpy()))
    idm = ours["idm"][0, 0]
    assert torch.equal(idm[:, 1:], ~torch.isnan(ref[:, 1:, 0])), "the same agents, steps"
    err = (ours["pose"][0, 0, :, :, :2] - ref[..., :2]).norm(dim=-1)[idm]
    assert float(err.max()) < atol, float(err.max())
    return float(err.max())


@pytest.mark.parametrize("case", ["single_file", "cut_in", "dense"])
def test_straight_road_matches_navsims_polygons(case):
    bd = road()
    if case == "single_file":
        bd.add_object(20.0, LANE_WIDTH, 0.0, 4.0)
        bd.add_object(-10.0, LANE_WIDTH, 0.0, 10.0)
        ego = ego_states(10.0)
    elif case == "cut_in":  # the ego crosses into the agents' lane at an angle
        bd.add_object(-16.0, LANE_WIDTH, 0.0, 10.0)
        bd.add_object(30.0, LANE_WIDTH, 0.0, 8.0)
        ego = ego_states(10.0, lambda t: LANE_WIDTH * (t / 1.2).clamp(0, 1))
    else:  # close single file: followers' footprints reach past their leaders' centres
        for x, v in ((40.0, 12.0), (28.0, 12.0), (16.0, 12.0), (4.0, 12.0)):
            bd.add_object(x, LANE_WIDTH, 0.0, v)
        ego = ego_states(12.0)
    _against_reference(bd, ego, atol=2e-3)


def test_curve_matches_navsims_polygons_to_a_few_centimetres():
    bd = SceneBuilder(10.0)
    centre, radius = (0.0, 70.0), 60.0
    bd.add_lane(arc(centre, radius, -math.pi / 2, math.pi / 2), LANE_WIDTH, speed_limit=15.0)
    bd.add_lane(arc(centre, radius - LANE_WIDTH, -math.pi / 2, math.pi / 2), LANE_WIDTH, speed_limit=15.0)
    bd.set_route(arc(centre, radius, -math.pi / 2, math.pi / 2))
    for ang, v in ((30.0, 4.0), (5.0, 10.0), (20.0, 9.0)):
        r = radius if ang != 20.0 else radius - LANE_WIDTH
        a = -math.pi / 2 + ang / r
        bd.add_object(r * math.cos(a), centre[1] + r * math.sin(a), a + math.pi / 2, v)
    err = _against_reference(bd, ego_states(0.0), atol=0.05)
    assert err < 0.05
