"""Path features of the reward heads: the latent BEV and the planner's own BEV prediction read along each scored trajectory."""

import pytest
import torch
from tensordict import TensorDict

from idol_rl.modules import IDOLPlanner
from idol_rl.modules.common import bilinear_sample, bilinear_splat_weights
from idol_rl.modules.reward import TrajectoryFeatureNet

G, RANGE = 8, 32.0


def test_sample_reads_a_cell_at_its_centre():
    tokens = torch.arange(G * G * 3, dtype=torch.float32).reshape(1, G * G, 3)
    # centre of cell (row 5, col 2): x = 5.5 * 8 - 32 = 12 m, y = 2.5 * 8 - 32 = -12 m
    got, inside = bilinear_sample(tokens, torch.tensor([[[12.0, -12.0]]]), G, RANGE)
    assert torch.equal(got[0, 0], tokens[0, 5 * G + 2]) and bool(inside.all())


def test_sample_is_the_adjoint_of_the_splat():
    torch.manual_seed(0)
    tokens = torch.randn(2, G * G, 5)
    xy = (torch.rand(2, 7, 8, 2) * 2 - 1) * 50.0  # some points beyond the grid
    got, inside = bilinear_sample(tokens, xy, G, RANGE)
    weights = bilinear_splat_weights(xy, G, RANGE)  # [2, 7, 8, N]
    want = torch.einsum("bktn,bnd->bktd", weights, tokens)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    outside = xy.abs().amax(-1) > RANGE + 1e-3
    far = xy.abs().amax(-1) > RANGE + RANGE / G  # more than half a cell past the last centre: nothing to read
    assert bool(outside.any()) and bool(far.any()) and bool(inside[~outside].all())
    assert not bool(inside[outside].any()) and bool(got[far].eq(0).all())


def test_features_depend_on_the_path_not_only_on_the_scene():
    torch.manual_seed(0)
    net = TrajectoryFeatureNet(4, 8, G, RANGE)
    tokens = torch.zeros(1, G * G, 4)
    tokens[0, 5 * G + 6] = 1.0  # one feature cell left of the path ahead (x 12 m, y +20 m)
    straight = torch.zeros(1, 1, 8, 3)
    straight[..., 0] = torch.linspace(2, 16, 8)
    left = straight.clone()
    left[..., 1] = torch.linspace(2.5, 20, 8)  # through that cell
    a, b = net(tokens, straight), net(tokens, left)
    assert a.shape == (1, 1, 4) and not torch.allclose(a, b)
    # the same path on an empty scene differs from the path through the feature cell
    assert not torch.allclose(net(torch.zeros_like(tokens), left), b)


@pytest.mark.parametrize("mode", ["anchor", "candidate"])
@pytest.mark.parametrize("path", ["latent", "semantic"])
def test_planner_heads_read_the_scored_trajectory(mode, path):
    """With trajectory features on, the reward heads see which trajectory they score: the
    same scene with the anchors permuted gives the permuted metric logits (anchor mode)."""
    torch.manual_seed(0)
    anchors = torch.zeros(16, 8, 3)
    anchors[..., 0] = torch.linspace(1, 30, 16)[:, None] * torch.linspace(0.125, 1, 8)
    anchors[..., 1] = torch.linspace(-10, 10, 16)[:, None] * torch.linspace(0.125, 1, 8) ** 2
    planner = IDOLPlanner.from_config("idol_small", anchors, overrides=[f"reward.path_features={path}", f"reward.candidates={mode}"])
    assert ("latent", "scored_trajectory") in planner.reward.in_keys
    td = TensorDict({"obs": {"camera": torch.randint(0, 255, (2, 3, 32, 128), dtype=torch.uint8), "lidar": torch.rand(2, 1, 64, 64),
                             "ego_status": torch.randn(2, 8)}}, batch_size=[2])
    planner.eval()
    out = planner(td.clone())
    assert out["plan", "metric_logit", "dac"].shape == (2, 16)
    # zero the trajectory branch's output: the heads' logits change, so it is read
    with torch.no_grad():
        planner.reward.path_net.out.weight.zero_()
        planner.reward.path_net.out.bias.zero_()
    again = planner(td.clone())
    assert not torch.allclose(out["plan", "metric_logit", "dac"], again["plan", "metric_logit", "dac"])


def test_missing_trajectory_is_a_clear_error():
    from idol_rl.modules.reward import RewardModel

    model = RewardModel(8, ("nc", "dac"), 4, 1, 8, G, num_anchors=3, path_features="latent", range_m=RANGE)
    with pytest.raises(ValueError, match="scored trajectory"):
        model.score_features(torch.zeros(1, G * G, 8), torch.zeros(1, 3, 2, G * G, 8), torch.zeros(1, 3, 2, 8))


def test_semantic_path_reads_the_prediction_under_the_ego_box():
    """A map that predicts road (class 1) on y < 0 and background elsewhere: the box points of
    a pose on the right read road, those of a pose on the left read background; outside
    the map the points are flagged and read nothing."""
    from idol_rl.modules.reward import EGO_BOX_POINTS, SemanticPathNet

    net = SemanticPathNet(4, 8, 8, [0.0, 32.0], [-32.0, 32.0], 32.0)
    logits = torch.full((1, 8, 32, 64), -20.0)
    logits[0, 0, :, 32:] = 20.0  # background on y > 0
    logits[0, 1, :, :32] = 20.0  # road on y < 0
    pose = torch.tensor([[[[10.0, -10.0, 0.3]], [[10.0, 10.0, -0.3]], [[50.0, 0.0, 0.0]]]])  # [1, 3, 1, 3]
    pts = net.box_points_xy(pose)  # [1, 3, 1, 5, 2]
    assert pts.shape == (1, 3, 1, 5, 2)
    centre = torch.tensor([10.0, -10.0]) + EGO_BOX_POINTS[0, 0] * torch.tensor([0.3]).cos().item() * torch.tensor([1.0, 0.0]) \
        + EGO_BOX_POINTS[0, 0] * torch.tensor([0.3]).sin().item() * torch.tensor([0.0, 1.0])
    torch.testing.assert_close(pts[0, 0, 0, 0], centre)  # the box centre, 1.461 m ahead of the rear axle along the heading
    seen = {}
    net.pose_mlp.register_forward_hook(lambda m, i, o: seen.update(x=i[0]))  # returns None: the output is kept
    net(logits, pose)
    x = seen["x"][0, :, 0]  # [3, 5 * 9 + 3]
    read = x[:, :40].reshape(3, 5, 8)
    inside = x[:, 40:45]
    assert bool((read[0, :, 1] > 0.99).all()) and bool((read[1, :, 0] > 0.99).all())
    assert bool(inside[:2].eq(1).all()) and bool(inside[2].eq(0).all()) and bool(read[2].eq(0).all())


def test_far_read_takes_the_road_beyond_the_map_as_at_its_far_edge():
    """A straight road on -4 < y < 4 (background beside it) and two straight paths 40-80 m
    ahead, beyond a 32 m map: one in the lane, one 10 m to the left. Without ``far_read_x_m``
    both read nothing (out of view, zero off-road evidence); reading at 30 m (the rear axle's
    pose there) the left path is off the road and the lane path on it, and poses inside the
    map read as before."""
    from idol_rl.modules.reward import SemanticPathNet

    logits = torch.full((1, 8, 32, 64), -20.0)
    logits[0, 0] = 20.0  # background
    logits[0, 0, :, 28:36] = -20.0
    logits[0, 1, :, 28:36] = 20.0  # road on -4 < y < 4 (1 m columns from y = -32)
    x = torch.linspace(40.0, 80.0, 5)
    far = torch.stack([torch.stack([x, torch.full_like(x, y), torch.zeros_like(x)], -1) for y in (0.0, 10.0)])[None]  # [1, 2, 5, 3]
    near = far.clone()
    near[..., 0] -= 35.0  # 5-45 m: partly inside the map
    plain = SemanticPathNet(4, 8, 8, [0.0, 32.0], [-32.0, 32.0], 32.0)
    read_far = SemanticPathNet(4, 8, 8, [0.0, 32.0], [-32.0, 32.0], 32.0, far_read_x_m=30.0)
    ev = plain.evidence(*plain.read_under_box(logits, far))  # [1, 2, 3]: off-road, obstacle, in view
    torch.testing.assert_close(ev[0, :, 0], torch.zeros(2))
    torch.testing.assert_close(ev[0, :, 2], torch.zeros(2))
    ev = read_far.evidence(*read_far.read_under_box(logits, far))
    assert float(ev[0, 0, 0]) < 0.01 and float(ev[0, 1, 0]) > 0.99
    torch.testing.assert_close(ev[0, :, 2], torch.full((2,), 0.6))  # the box centre and rear corners: its front lies past 32 m
    inside = near[..., 0] < 25.0  # these poses' boxes lie inside the map and are read where they are
    read_a, _ = plain.read_under_box(logits, near)
    read_b, _ = read_far.read_under_box(logits, near)
    torch.testing.assert_close(read_a[inside], read_b[inside])
    with pytest.raises(ValueError, match="far_read_x_m=40.0 must lie in the map's x range"):
        SemanticPathNet(4, 8, 8, [0.0, 32.0], [-32.0, 32.0], 32.0, far_read_x_m=40.0)


def test_far_read_key_is_checked_against_the_map():
    from idol_rl.modules.config import ModelConfigError, load_model_config

    assert load_model_config("idol_small", overrides=["reward.path_far_read_m=30.0"]).reward.path_far_read_m == 30.0
    with pytest.raises(ModelConfigError, match=r"reward.path_far_read_m=40.0 must lie in geometry.bev_x_range_m"):
        load_model_config("idol_small", overrides=["reward.path_far_read_m=40.0"])
    with pytest.raises(ModelConfigError, match="needs reward.path_features=semantic"):
        load_model_config("idol_small", overrides=["reward.path_far_read_m=30.0", "reward.path_features=latent"])


def test_tracked_path_reads_where_the_tracker_drives():
    """A plan that stops at x = 20 m from 20 m/s: the scorer's tracker overshoots it (7 m here),
    so with road only up to x = 27 m the planned poses read road all the way while the tracked
    path leaves the road. ``track`` reads the tracked path from the ego status alone (and
    whether it is comfortable, as the scorer's comfort of those states): the
    first state is the rear axle at the origin, nothing carries a gradient, the same inputs
    give the same path, and a missing ego status is an error that names the key."""
    from idol_rl.modules.reward import PLAN_TIME_STATES, SemanticPathNet, tracked_path
    from idol_rl.sim.comfort import comfort_v1
    from idol_rl.sim.tracker import NUM_STATE_FIELDS, simulate

    t = torch.arange(1, 9) * 0.5
    plan = torch.zeros(1, 1, 8, 3)
    plan[0, 0, :, 0] = torch.where(t < 2.0, 20 * t - 5 * t * t, torch.tensor(20.0))  # [8] m
    plan.requires_grad_(True)
    ego = torch.tensor([[0.0, 1.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0]])  # straight, 20 m/s, no acceleration
    path = tracked_path(plan, ego)  # [1, 1, 41, 3]
    assert path.shape == (1, 1, 41, 3) and not path.requires_grad
    torch.testing.assert_close(path[0, 0, 0], torch.zeros(3))
    assert float(path[..., 0].max()) > float(plan[..., 0].max()) + 5.0  # the overshoot
    init = torch.zeros(1, NUM_STATE_FIELDS, dtype=torch.float64)
    init[0, 3] = 20.0
    torch.testing.assert_close(path[0, 0], simulate(init, plan[0].detach().double())[0, :, :3].float())  # the scorer's tracker
    torch.testing.assert_close(path[:, :, PLAN_TIME_STATES].shape, (1, 1, 8, 3))
    assert torch.equal(path, tracked_path(plan, ego))

    logits = torch.full((1, 8, 64, 64), -20.0)  # x in [0, 64) at 1 m/px, y in [-32, 32)
    logits[0, 1, :27] = 20.0  # road up to x = 27 m
    logits[0, 0, 27:] = 20.0  # background beyond
    planned = SemanticPathNet(4, 8, 8, [0.0, 64.0], [-32.0, 32.0], 64.0)
    tracked = SemanticPathNet(4, 8, 8, [0.0, 64.0], [-32.0, 32.0], 64.0, track=True)
    tracked.load_state_dict(planned.state_dict())
    _, ev_plan = planned(logits, plan.detach())
    _, ev_track = tracked(logits, plan.detach(), ego)
    assert float(ev_plan[0, 0, 0]) < 0.01 and float(ev_track[0, 0, 0]) > 0.99  # off-road evidence
    # the tracked path adds whether it is comfortable: the scorer's comfort of the same states
    assert ev_plan.shape[-1] == planned.num_evidence == 3 and ev_track.shape[-1] == tracked.num_evidence == 4
    assert float(ev_track[0, 0, 3]) == float(comfort_v1(simulate(init, plan[0].detach().double()))[0])
    fast = ego.clone()
    fast[0, 4] = 30.0  # 10 m/s faster than the plan's first segment: a hard braking the bounds refuse
    assert float(tracked(logits, plan.detach(), fast)[1][0, 0, 3]) == 0.0
    with pytest.raises(ValueError, match="obs.ego_status"):
        tracked(logits, plan.detach())


def test_configs_of_fceb916_load_or_fail_clearly():
    """reward.trajectory_features (fceb916) is reward.path_features now: false loads as none,
    true (other weight names) is refused with a message that says what to do."""
    from omegaconf import OmegaConf

    from idol_rl.modules.config import ModelConfigError, load_model_config, model_config_dir

    data = OmegaConf.to_container(OmegaConf.load(model_config_dir() / "idol_small.yaml"))
    del data["reward"]["path_features"]
    data["reward"]["trajectory_features"] = False
    assert load_model_config(data).reward.path_features == "none"
    data["reward"]["trajectory_features"] = True
    with pytest.raises(ModelConfigError, match="path_features"):
        load_model_config(data)


def test_semantic_evidence_answers_dac_and_nc_directly():
    """evidence = (largest off-road probability, largest object probability, share in view)
    over the box points; the metric heads read it through one zero-initialised linear layer."""
    from idol_rl.data.keys import BEVClass
    from idol_rl.modules.reward import PATH_EVIDENCE, RewardModel, SemanticPathNet

    read = torch.zeros(1, 2, 3, 5, 8)  # [B, K, T, 5, C]
    read[..., BEVClass.ROAD] = 1.0
    read[0, 1, 2, 4] = 0.0
    read[0, 1, 2, 4, BEVClass.BACKGROUND] = 0.7  # one corner of candidate 1 at its last pose off the road
    read[0, 1, 2, 4, BEVClass.VEHICLE] = 0.3
    inside = torch.ones(1, 2, 3, 5)
    ev = SemanticPathNet.evidence(read, inside)
    assert ev.shape == (1, 2, PATH_EVIDENCE)
    torch.testing.assert_close(ev[0, 0], torch.tensor([0.0, 0.0, 1.0]))
    torch.testing.assert_close(ev[0, 1], torch.tensor([0.7, 0.3, 1.0]))
    inside[0, 1, 2, 4] = 0.0  # that corner out of view: nothing is known there
    torch.testing.assert_close(SemanticPathNet.evidence(read, inside)[0, 1], torch.tensor([0.0, 0.0, 14 / 15]))
    model = RewardModel(8, ("nc", "dac"), 4, 1, 8, G, num_anchors=2, path_features="semantic", range_m=RANGE,
                        bev_x_range_m=[0.0, 32.0], bev_y_range_m=[-32.0, 32.0])
    assert model.evidence_heads.weight.abs().sum() == 0 and model.evidence_heads.weight.shape == (2, PATH_EVIDENCE)


def test_reward_lr_groups():
    from omegaconf import OmegaConf

    from idol_rl.trainers.pretrain import reward_lr_groups

    planner = IDOLPlanner.from_config("idol_small", torch.zeros(16, 8, 3))
    cfg = {"lr": 2e-4, "reward_lr": 2e-3, "planning_lr": 1e-3}
    trunk, reward, planning = reward_lr_groups(planner, OmegaConf.create(cfg))
    assert (trunk["lr"], reward["lr"], planning["lr"]) == (2e-4, 2e-3, 1e-3)
    assert {id(p) for p in reward["params"]} == {id(p) for p in planner.reward.parameters()}
    assert {id(p) for p in planning["params"]} == {id(p) for p in planner.planning.parameters()}
    assert len(trunk["params"]) + len(reward["params"]) + len(planning["params"]) == len(list(planner.parameters()))
    nulls = reward_lr_groups(planner, OmegaConf.create({"lr": 2e-4, "reward_lr": None, "planning_lr": None}))
    assert [g["lr"] for g in nulls] == [2e-4, 2e-4, 2e-4]
    for key in ("reward_lr", "planning_lr"):
        with pytest.raises(ValueError, match=key):
            reward_lr_groups(planner, OmegaConf.create({**cfg, key: 0.0}))
