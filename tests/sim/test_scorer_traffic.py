"""PDMScorer(traffic=...): the logged objects (default, unchanged) or NAVSIM v2's reactive IDM
traffic, rolled out per candidate, with PDM-Closed (the EP normaliser) scored against each
candidate's traffic (pdm_score.py:146-169) and the human against its own (:178-192)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from idol_rl.data.keys import CURRENT_INDEX, PLAN_STEPS
from idol_rl.sim import PDMScorer
from idol_rl.sim.aggregate import ego_progress, multiplier
from idol_rl.sim.map_index import MapIndex
from idol_rl.sim.metrics import PROGRESS_THRESHOLD, measure, query_region
from idol_rl.sim.traffic import ReactiveTrafficConfig, reactive_traffic
from tests.sim.builders import LANE_WIDTH, constant_plan, random_plans, stack_scenes, straight_road

X0, X1 = -40.0, 210.0  # the road runs past the 200 m map crop: its lanes continue


def lane_change_plan(speed: float, duration: float = 2.0) -> torch.Tensor:
    """[8, 3] plan at constant speed moving into the left lane (y = 3.5 m) over ``duration``."""
    t = np.arange(1, PLAN_STEPS + 1) * 0.5
    r = np.clip(t / duration, 0, 1)
    y = LANE_WIDTH * r * r * (3 - 2 * r)
    heading = np.arctan2(LANE_WIDTH * 6 * r * (1 - r) / duration, speed)
    return torch.tensor(np.stack([speed * t, y, heading], -1), dtype=torch.float32)


def cut_in_scene():
    """A vehicle in the left lane, 16 m behind the ego and 4 m/s faster than its plan (a third
    lane keeps the tracked lane change, which overshoots by 1 m, on the road)."""
    bd = straight_road(10.0, lanes=3, x0=X0, x1=X1)
    bd.add_object(-16.0, LANE_WIDTH, 0.0, 12.0)
    return stack_scenes([bd])


def braking_lead_scene():
    """A lead vehicle 15 m ahead in the ego's lane that brakes to a stop in the log."""
    bd = straight_road(10.0, lanes=3, x0=X0, x1=X1)
    bd.add_object(15.0, 0.0, 0.0, 10.0, accel=-5.0)
    return stack_scenes([bd])


def busy_scenes():
    """Two scenes with vehicles in both lanes, ahead and behind, and a pedestrian."""
    out = []
    for shift in (0.0, 4.0):
        bd = straight_road(10.0, lanes=3, x0=X0, x1=X1)
        bd.add_object(-14.0 + shift, LANE_WIDTH, 0.0, 12.0)
        bd.add_object(14.0 - shift, 0.0, 0.0, 8.0, accel=-2.0)
        bd.add_object(30.0, LANE_WIDTH, 0.0, 9.0)
        bd.add_object(40.0, -3.0, np.pi / 2, 1.0, size=(0.6, 0.6, 1.7), cls=1)
        out.append(bd)
    return stack_scenes(out)


def candidates() -> torch.Tensor:
    """[2, 5, 8, 3]: keep the lane at three speeds, brake, change lanes."""
    k = torch.stack([constant_plan(10.0), constant_plan(6.0), constant_plan(14.0), constant_plan(10.0, -3.0), lane_change_plan(8.0)])
    return k[None].expand(2, -1, -1, -1).contiguous()


def test_log_is_the_default_and_log_objects_given_per_proposal_change_nothing():
    scenes, plans = busy_scenes(), candidates()
    default, log = PDMScorer("v2")(scenes, plans), PDMScorer("v2", traffic="log")(scenes, plans)
    for key in default.keys():
        assert torch.equal(default[key], log[key]), key
    # measure(objects=) with the log's own tracks, one copy per proposal: the same bits as the
    # scene's world.objects (the per-proposal index path against the shared one).
    scorer = PDMScorer("v2")
    states = scorer.simulate(scenes, plans)
    index = MapIndex(scenes, region=query_region(states))
    obj = scenes["world", "objects"]
    b, p = states.shape[:2]
    sl = slice(CURRENT_INDEX, CURRENT_INDEX + 41)
    per = {"pose": obj["pose"][:, :, sl], "velocity": obj["velocity"][:, :, sl], "valid": obj["valid"][:, :, sl],
           "size": obj["size"], "class": obj["class"], "is_agent": obj["is_agent"]}
    objects = TensorDict({n: v[:, None].expand(b, p, *v.shape[1:]) for n, v in per.items()}, batch_size=[b, p])
    want = measure("v2", scenes, index, states)
    got = measure("v2", scenes, index, states, objects=objects)
    for key in want:
        assert torch.equal(got[key], want[key]), key


def test_a_vehicle_that_brakes_for_the_cut_in_removes_the_ttc_failure():
    # In the log the faster vehicle keeps 12 m/s and closes in while the ego (8 m/s) changes
    # into its lane: TTC at fault (ego in two lanes, the vehicle not behind). Reactive, it
    # brakes for the ego entering its corridor. (A plain rear-end in the ego's own lane never
    # counts: the vehicle is behind, for NC and TTC alike.)
    scenes, plan = cut_in_scene(), lane_change_plan(8.0)[None, None]
    log = PDMScorer("v2", human_filter=False)(scenes, plan)
    reactive = PDMScorer("v2", human_filter=False, traffic="reactive")(scenes, plan)
    assert float(log["ttc"]) == 0.0 and float(reactive["ttc"]) == 1.0
    assert float(log["nc"]) == float(reactive["nc"]) == 1.0
    assert float(reactive["epdms"]) > float(log["epdms"])
    states = PDMScorer("v2").simulate(scenes, plan)
    v = reactive_traffic(scenes, states)["velocity"][0, 0, 0, :, 0]
    assert float(v[-1]) < 12.0 - 1.0  # it braked
    # Keeping the lane, nothing differs.
    keep = constant_plan(8.0)[None, None]
    a = PDMScorer("v2", human_filter=False)(scenes, keep)
    c = PDMScorer("v2", human_filter=False, traffic="reactive")(scenes, keep)
    assert float(a["nc"]) == float(c["nc"]) == 1.0 and float(a["ttc"]) == float(c["ttc"]) == 1.0


def test_a_lead_that_stops_in_the_log_but_drives_on_reactively():
    # NAVSIM's IDM agent with nothing ahead drives towards the lane's speed limit: the
    # collision the log's braking lead causes (front bumper, at fault) is gone.
    scenes, plan = braking_lead_scene(), constant_plan(10.0)[None, None]
    log = PDMScorer("v2", human_filter=False)(scenes, plan)
    reactive = PDMScorer("v2", human_filter=False, traffic="reactive")(scenes, plan)
    assert float(log["nc"]) == 0.0 and float(log["ttc"]) == 0.0 and float(log["epdms"]) == 0.0
    assert float(reactive["nc"]) == 1.0 and float(reactive["ttc"]) == 1.0


@pytest.mark.parametrize("human_filter", [False, True])
def test_each_candidate_scores_as_a_two_proposal_run_in_its_own_traffic(human_filter):
    scenes, plans = busy_scenes(), candidates()
    scorer = PDMScorer("v2", human_filter=human_filter, traffic="reactive")
    pdm = scorer.pdm_closed_states(scenes)
    batch = scorer(scenes, plans, pdm_closed=pdm)
    for j in range(plans.shape[1]):
        alone = scorer(scenes, plans[:, j : j + 1], pdm_closed=pdm)
        for key in batch.keys():
            assert torch.equal(batch[key][:, j : j + 1], alone[key]), (j, key)
    if human_filter:  # with EC's previous plans and a synthetic scene (no filter there) too
        kw = {"pdm_closed": pdm, "synthetic": torch.tensor([False, True])}
        batch = scorer(scenes, plans, previous_trajectory=plans.flip(1), **kw)
        for j in range(plans.shape[1]):
            alone = scorer(scenes, plans[:, j : j + 1], previous_trajectory=plans.flip(1)[:, j : j + 1], **kw)
            for key in batch.keys():
                assert torch.equal(batch[key][:, j : j + 1], alone[key]), (j, key)
        return
    # NAVSIM's two-proposal run by hand: the candidate's traffic, rolled out once for it, and
    # PDM-Closed scored against that same traffic; EP normalised by the larger of the two.
    ref = scorer.reference(scenes, pdm[:, None])
    for j in range(plans.shape[1]):
        pair = torch.cat([scorer.reference(scenes, plans[:, j : j + 1]), ref], 1)  # [B, 2, 41, 3]
        states = scorer.simulate(scenes, pair)
        objects = reactive_traffic(scenes, states[:, :1])[:, [0, 0]]
        raw = measure("v2", scenes, MapIndex(scenes, region=query_region(states)), states, objects=objects)
        prod = multiplier(raw, "v2")
        ep = ego_progress("v2", raw["progress"][:, :1], prod[:, :1], raw["progress"][:, 1:], prod[:, 1:], PROGRESS_THRESHOLD)
        torch.testing.assert_close(batch["ep"][:, j : j + 1], ep.float(), rtol=0, atol=1e-6)
        for key in ("nc", "ttc", "dac"):
            assert torch.equal(batch[key][:, j : j + 1], raw[key][:, :1].float()), (j, key)


def test_pdm_closed_plans_on_the_log():
    # NAVSIM's metric cache plans PDM-Closed before and without any traffic policy
    # (metric_cache_processor.py:319-322); only its scoring (the EP normaliser) sees the
    # candidate's traffic.
    scenes = braking_lead_scene()
    reactive = PDMScorer("v2", traffic="reactive").pdm_closed_states(scenes)
    assert torch.equal(reactive, PDMScorer("v2").pdm_closed_states(scenes))


def test_v1_reactive_and_stray_options_are_refused():
    with pytest.raises(ValueError, match="reactive traffic is a NAVSIM v2 feature"):
        PDMScorer("v1", traffic="reactive")
    with pytest.raises(ValueError, match="traffic must be one of"):
        PDMScorer("v2", traffic="idm")
    with pytest.raises(ValueError, match="traffic_config configures traffic='reactive'"):
        PDMScorer("v2", traffic_config=ReactiveTrafficConfig())
    scenes = cut_in_scene()
    scorer = PDMScorer("v2")
    states = scorer.simulate(scenes, constant_plan(8.0)[None, None].expand(1, 2, -1, -1))
    objects = reactive_traffic(scenes, states[:, :1])
    with pytest.raises(ValueError, match=r"batch size \[B, P\] = \[1, 2\], got \[1, 1\]"):
        measure("v2", scenes, MapIndex(scenes, region=query_region(states)), states, objects=objects)
    full = reactive_traffic(scenes, states)
    short = full.select("size", "class", "is_agent").clone()
    for key in ("pose", "velocity", "valid"):
        short[key] = full[key][:, :, :, :30]
    with pytest.raises(ValueError, match=r"NC and TTC need 41 steps \(t = 0 .. 4.0 s\), got 30"):
        measure("v2", scenes, MapIndex(scenes, region=query_region(states)), states, objects=short)


def test_reactive_scores_are_deterministic_and_independent_of_other_scenes():
    scenes, plans = busy_scenes(), candidates()
    scorer = PDMScorer("v2", traffic="reactive")
    a, b = scorer(scenes, plans), scorer(scenes, plans)
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key
    one = scorer(scenes[1:], plans[1:])
    for key in a.keys():
        assert torch.equal(a[key][1:], one[key]), key
    rng = np.random.default_rng(0)
    random = random_plans(rng, 7, 9.0)[None].expand(2, -1, -1, -1).contiguous()
    out = scorer(scenes, random, return_states=True)
    assert out.batch_size == torch.Size([2, 7]) and out["states"].shape == (2, 7, 41, 11)
    assert bool(torch.isfinite(out["epdms"]).all())
    assert scorer(scenes, random[:, :0]).batch_size == torch.Size([2, 0])
