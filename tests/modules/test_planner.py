"""IDOLPlanner: the output contract, gradients, ablations, determinism, checkpoints, bad input."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from idol_rl.data import PLAN_KEYS, validate
from idol_rl.data.anchors import ANCHOR_FORMAT_VERSION
from idol_rl.data.keys import METRICS_V1, METRICS_V2
from idol_rl.modules import (
    FUTURE_INDEX_KEY,
    IDOLPlanner,
    LatentWorldModel,
    PlannerInputError,
    future_times_s,
    load_model_config,
)
from tests.modules.helpers import arc_anchors, build, loss_outputs, make_obs


@pytest.fixture(scope="module")
def small():
    return build("idol_small")


#: the selection head learns from the selection term alone (detached inputs, zero output at the
#: start: tests/modules/test_selection.py checks its gradient), not from the planner's other outputs
SELECTION_ONLY = "selection."


def expected_shapes(planner: IDOLPlanner, b: int) -> dict:
    c = planner.config
    k, u, g = c.num_anchors, c.world_model.steps, planner.grid
    h, w = c.geometry.bev_size
    shapes = {
        ("plan", "anchor"): (b, k, 8, 3), ("plan", "offset"): (b, k, 8, 3), ("plan", "trajectory"): (b, k, 8, 3),
        ("plan", "imitation_logit"): (b, k), ("plan", "offset_imitation_logit"): (b, k), ("plan", "score"): (b, k),
        ("plan", "selected"): (b, 8, 3), ("plan", "bev_logits"): (b, 8, h, w), ("plan", "bev_future_logits"): (b, u, 8, h, w),
        ("plan", "decoded_future_index"): (b,), ("plan", "latent_bev_change"): (b, k, u, g, g),
        ("plan", "idm_spatial_map"): (b, k, g, g), ("plan", "refinement_attention"): (b, k, g, g),
    }
    shapes.update({("plan", "metric_logit", m): (b, k) for m in planner.metrics})
    if planner.selection is not None:
        shapes[("plan", "selection_logit")] = (b, k)
    return shapes


def check_contract(planner: IDOLPlanner, out: TensorDict, b: int) -> None:
    shapes = expected_shapes(planner, b)
    plan_keys = {k for k in out.keys(True, True) if k[0] == "plan"}
    assert plan_keys == set(shapes) == set(planner.out_keys)
    for key, shape in shapes.items():
        value = out.get(key)
        assert tuple(value.shape) == shape, key
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
    validate(out, PLAN_KEYS, required=PLAN_KEYS[:9])  # the scene contract's plan entries
    anchor, offset, traj = out["plan", "anchor"], out["plan", "offset"], out["plan", "trajectory"]
    assert torch.equal(anchor[0], planner.anchors)
    assert torch.allclose(traj, anchor + offset)
    assert (offset[..., 2].abs() <= math.pi).all()  # heading offset = pi * tanh(.)
    best = out["plan", "score"].argmax(-1)
    assert torch.equal(out["plan", "selected"], traj[torch.arange(b), best])
    assert torch.equal(out["plan", "decoded_future_index"], best)  # eval default: the top-scoring candidate
    att = out["plan", "refinement_attention"].flatten(2).sum(-1)
    assert torch.allclose(att, torch.ones_like(att), atol=1e-5)  # softmax weights over the S cells


def test_small_output_contract(small):
    small.eval()
    td = make_obs(small.config, 3)
    out = small(td)
    assert out is td  # TensorDict-module convention: writes into its input
    check_contract(small, out, 3)
    assert set(small.metrics) == set(METRICS_V1)
    assert small.future_times_s == [1.0, 2.0, 3.0, 4.0] == future_times_s(4)


def test_paper_forward_once():
    """idol_paper at its full sizes (256 x 1024 camera, 256 x 256 LiDAR, K 256), batch 1."""
    planner = IDOLPlanner.from_config("idol_paper", anchors=arc_anchors(256)).eval()
    with torch.no_grad():
        out = planner(make_obs(planner.config, 1))
    check_contract(planner, out, 1)
    assert set(planner.metrics) == set(METRICS_V1)
    assert out["plan", "bev_logits"].shape == (1, 8, 128, 256)


def test_reads_obs_only(small):
    """The leakage boundary: in_keys are the obs keys; other keys change nothing."""
    small.eval()
    assert set(small.in_keys) == {("obs", "camera"), ("obs", "lidar"), ("obs", "ego_status")}
    td = make_obs(small.config, 2)
    leaky = td.clone()
    leaky["expert", "trajectory"] = torch.randn(2, 8, 3)
    leaky["target", "bev_semantic"] = torch.zeros(2, 32, 64, dtype=torch.long)
    leaky["candidates", "score"] = torch.rand(2, 16)
    a, b = small(td), small(leaky)
    for key in small.out_keys:
        assert torch.equal(a.get(key), b.get(key)), key


def test_future_index_selects_the_decoded_candidate(small):
    small.eval()
    td = make_obs(small.config, 2)
    base = small(td.clone())
    chosen = torch.tensor([3, 11])
    picked = td.clone()
    picked.set(FUTURE_INDEX_KEY, chosen)
    out = small(picked)
    assert torch.equal(out["plan", "decoded_future_index"], chosen)
    assert torch.equal(out.get(FUTURE_INDEX_KEY), chosen)  # the input is not overwritten
    assert not torch.allclose(out["plan", "bev_future_logits"], base["plan", "bev_future_logits"])
    for key in small.out_keys:  # nothing else depends on it
        if key not in (("plan", "bev_future_logits"), ("plan", "decoded_future_index")):
            assert torch.equal(out.get(key), base.get(key)), key
    # the decoded future equals decoding that candidate's imagined states directly
    same = td.clone()
    same.set(FUTURE_INDEX_KEY, base["plan", "decoded_future_index"])
    assert torch.equal(small(same)["plan", "bev_future_logits"], base["plan", "bev_future_logits"])


def _grad_report(planner: IDOLPlanner, candidates: str | None = None, b: int = 2):
    """Gradients of the loss outputs. Parameters are first moved off their initial values:
    zero-initialised gates (timm's last BN of each residual block, the MLN projections)
    block gradients upstream at step 0 only, and the test asks about the graph."""
    torch.manual_seed(11)
    with torch.no_grad():
        for p in planner.parameters():
            p.add_(0.05 * torch.randn_like(p))
    planner.train()
    if candidates is not None:
        planner.reward_candidates = candidates
    planner.zero_grad(set_to_none=True)
    out = planner(make_obs(planner.config, b))
    sum(t.float().square().mean() for t in loss_outputs(planner, out)).backward()
    return {n: p.grad for n, p in planner.named_parameters()}


@pytest.mark.parametrize("candidates", ["anchor", "candidate"])
def test_gradients_reach_every_parameter(candidates):
    planner = build("idol_small", seed=3)
    grads = _grad_report(planner, candidates)
    missing = [n for n, g in grads.items() if (g is None or not torch.isfinite(g).all() or g.abs().sum() == 0)
               and not n.startswith(SELECTION_ONLY)]
    assert not missing, f"parameters without gradient: {missing}"


def test_reward_losses_do_not_move_offsets_in_candidate_mode():
    """Candidate mode detaches anchor + offset before scoring it."""
    planner = build("idol_small", ["reward.candidates=candidate"])
    planner.train()
    out = planner(make_obs(planner.config, 2))
    loss = out["plan", "imitation_logit"].sum() + sum(out["plan", "metric_logit", m].sum() for m in planner.metrics)
    loss.backward()
    assert all(p.grad is None for p in planner.planning.offset_head.parameters())


@pytest.mark.parametrize("overrides, absent", [
    (["idm.enabled=false", "refinement.iterations=0"], ["idm.", "refinement.", "reanchor."]),
    (["refinement.iterations=1"], ["reanchor."]),
    (["refinement.spatial_branch=false"], ["cross_attention", "refinement.0.norm"]),
    (["refinement.global_branch=false"], ["global_fusion"]),
    (["idm.transition=latent_difference"], []),
    (["idm.transition=future_state_only"], []),
    (["idm.frames=4"], []),
    (["refinement.iterations=3", "refinement.global_fusion=concat_mlp"], []),
    (["refinement.global_fusion=additive"], []),
])
def test_ablations_train_what_they_keep_and_drop_the_rest(overrides, absent):
    planner = build("idol_small", overrides)
    names = [n for n, _ in planner.named_parameters()]
    for part in absent:
        assert not [n for n in names if part in n], f"{overrides}: parameters of '{part}' still exist"
    grads = _grad_report(planner)
    missing = [n for n, g in grads.items() if (g is None or g.abs().sum() == 0) and not n.startswith(SELECTION_ONLY)]
    assert not missing, f"{overrides}: parameters without gradient: {missing}"


def _count_calls(module, planner, td):
    calls = []
    handle = module.register_forward_hook(lambda m, args, out: calls.append(1))
    try:
        planner(td)
    finally:
        handle.remove()
    return len(calls)


@pytest.mark.parametrize("iterations, rollouts", [(0, 1), (1, 1), (2, 2), (3, 3)])
def test_closed_loop_iterations_rerun_the_world_model(iterations, rollouts):
    overrides = [f"refinement.iterations={iterations}"] + (["idm.enabled=false"] if iterations == 0 else [])
    planner = build("idol_small", overrides).eval()
    td = make_obs(planner.config, 1)
    # every rollout runs the transformer once per imagined step
    steps = planner.config.world_model.steps
    assert _count_calls(planner.world_model.transformer, planner, td.clone()) == rollouts * steps
    assert len(planner.refinement) == iterations and len(planner.reanchor) == max(iterations - 1, 0)
    planner.eval_reward_candidates = "candidate"  # scoring anchor + offset rolls the world model out once more
    assert _count_calls(planner.world_model.transformer, planner, td.clone()) == (rollouts + 1) * steps


def test_idm_transition_inputs():
    """What the IDM's fusion MLP sees for each transition mode and window length."""
    seen = {}
    for transition, frames, width in [("idm", 2, 2), ("idm", 4, 4), ("latent_difference", 2, 1),
                                      ("latent_difference", 4, 3), ("future_state_only", 4, 1)]:
        planner = build("idol_small", [f"idm.transition={transition}", f"idm.frames={frames}"]).eval()
        captured = []
        h = planner.idm.fusion.register_forward_hook(lambda m, args, out, captured=captured: captured.append(args[0]))
        td = make_obs(planner.config, 1)
        planner(td)
        h.remove()
        d, k, n, u = planner.config.d_model, planner.config.num_anchors, planner.grid ** 2, planner.config.world_model.steps
        x = captured[-1]
        assert x.shape == (k * (u + 2 - frames), n, width * d), (transition, frames)
        seen[(transition, frames)] = x
    # the same rollout (same seed, same weights upstream): the difference input is the
    # difference of the two halves of the pair input
    pair, diff = seen[("idm", 2)], seen[("latent_difference", 2)]
    d = pair.shape[-1] // 2
    torch.testing.assert_close(diff, pair[..., d:] - pair[..., :d])
    torch.testing.assert_close(seen[("future_state_only", 4)], seen[("idm", 4)][..., -d:])


@pytest.mark.parametrize("mode", ["anchor", "candidate"])
def test_reward_heads_score_the_trajectories_the_argument_names(mode, monkeypatch):
    """The last world-model rollout before the reward heads runs along the anchors or along
    anchor + offset, as ``reward_candidates`` says, in training and in evaluation alike."""
    planner = build("idol_small", [f"reward.candidates={mode}"])
    assert planner.reward_candidates == planner.eval_reward_candidates == mode
    seen = []
    rollout = planner.world_model.rollout
    monkeypatch.setattr(planner.world_model, "rollout", lambda bev, q, traj: seen.append(traj) or rollout(bev, q, traj))
    for train in (True, False):
        seen.clear()
        planner.train(train)
        out = planner(make_obs(planner.config, 2))
        expected = out["plan", "anchor"][:1] if mode == "anchor" else out["plan", "trajectory"]
        torch.testing.assert_close(seen[-1].expand_as(expected), expected)


def test_eval_candidates_switch_only_in_eval():
    planner = build("idol_small", ["reward.eval_candidates=candidate"])
    td = make_obs(planner.config, 2)
    planner.train()
    assert planner.active_reward_candidates == "anchor"
    planner.eval()
    assert planner.active_reward_candidates == "candidate"
    with pytest.raises(ValueError, match="reward_candidates"):
        IDOLPlanner(planner.config, arc_anchors(16), reward_candidates="raw")
    ref = build("idol_small").eval()
    assert not torch.equal(ref(td.clone())["plan", "score"], planner(td.clone())["plan", "score"])


def test_determinism_under_a_seed():
    a, b = build("idol_small", ["dropout=0.2"], seed=7), build("idol_small", ["dropout=0.2"], seed=7)
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb and torch.equal(pa, pb)
    td = make_obs(a.config, 2)
    outs = []
    for planner in (a, b):
        planner.train()
        torch.manual_seed(5)
        outs.append(planner(td.clone()))
    for key in a.out_keys:
        assert torch.equal(outs[0].get(key), outs[1].get(key)), key
    c = build("idol_small", ["dropout=0.2"], seed=8)
    assert not torch.equal(c.state_dict()["planning.offset_head.0.weight"], a.state_dict()["planning.offset_head.0.weight"])


@pytest.mark.parametrize("overrides", [[], ["reward.candidates=candidate"]])
def test_batch_size_independence_in_eval(overrides):
    planner = build("idol_small", overrides).eval()
    td = make_obs(planner.config, 3, seed=4)
    with torch.no_grad():
        batched = planner(td.clone())
        for i in range(3):
            single = planner(td[i : i + 1].clone())
            for key in planner.out_keys:
                a, b = batched.get(key)[i : i + 1], single.get(key)
                if a.is_floating_point():
                    torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4, msg=str(key))
                else:
                    assert torch.equal(a, b), key


def test_checkpoint_round_trip_strict(tmp_path):
    planner = build("idol_small", seed=1).eval()
    path = tmp_path / "planner.pt"
    torch.save(planner.state_dict(), path)
    other = build("idol_small", seed=2).eval()
    other.load_state_dict(torch.load(path, weights_only=True), strict=True)
    assert torch.equal(other.anchors, planner.anchors)  # the vocabulary travels with the checkpoint
    td = make_obs(planner.config, 2)
    a, b = planner(td.clone()), other(td.clone())
    for key in planner.out_keys:
        assert torch.equal(a.get(key), b.get(key)), key
    rebuilt = IDOLPlanner.from_config(planner.config_dict(), anchors=planner.anchors)  # the config travels as plain data
    rebuilt.load_state_dict(planner.state_dict(), strict=True)
    different = build("idol_small", ["refinement.iterations=3"])
    with pytest.raises(RuntimeError, match="reanchor.1"):
        different.load_state_dict(torch.load(path, weights_only=True), strict=True)


def test_anchors_from_the_anchor_file_format(tmp_path):
    """The planner reads its vocabulary as the metric cache does (idol_rl.data.anchor_tensor): a tensor,
    the file ``idol-rl anchors`` writes (manifest checked) or a bare tensor file."""
    from idol_rl.data import AnchorError, save_anchors

    config = load_model_config("idol_small")
    anchors = arc_anchors(config.num_anchors)
    manifest = {"format_version": ANCHOR_FORMAT_VERSION, "source": "test", "k": config.num_anchors, "seed": 0, "inertia": 0.0}
    path = save_anchors(tmp_path / "anchors.pt", anchors, manifest)
    for given in (path, str(path)):
        assert torch.equal(IDOLPlanner(config, given, reward_candidates="anchor").anchors, anchors)
    torch.save(anchors, tmp_path / "bare.pt")  # a vocabulary built elsewhere: a bare tensor file
    assert torch.equal(IDOLPlanner(config, tmp_path / "bare.pt", reward_candidates="anchor").anchors, anchors)
    torch.save(anchors[..., :2], tmp_path / "bad.pt")
    with pytest.raises(AnchorError, match=r"bad.pt': expected shape \[K, 8, 3\] .* got \[16, 8, 2\]"):
        IDOLPlanner(config, tmp_path / "bad.pt", reward_candidates="anchor")
    with pytest.raises(AnchorError, match=r"anchors: expected a \[K, 8, 3\] tensor .* got list"):
        IDOLPlanner(config, anchors.tolist(), reward_candidates="anchor")
    with pytest.raises(AnchorError, match="anchor file '.*missing.pt' does not exist"):
        IDOLPlanner(config, tmp_path / "missing.pt", reward_candidates="anchor")


def test_bad_inputs_name_the_key_and_shapes(small):
    good = make_obs(small.config, 2)
    missing = good.clone()
    del missing["obs", "camera"]
    with pytest.raises(PlannerInputError, match=r"missing input key 'obs.camera' \(expected shape \[2, 3, 32, 128\]"):
        small(missing)
    wrong = good.clone()
    wrong["obs", "camera"] = torch.zeros(2, 3, 64, 256, dtype=torch.uint8)
    with pytest.raises(PlannerInputError, match=r"'obs.camera': expected shape \[2, 3, 32, 128\], got \[2, 3, 64, 256\]"):
        small(wrong)
    wrong = good.clone()
    wrong["obs", "lidar"] = torch.zeros(2, 2, 64, 64)
    with pytest.raises(PlannerInputError, match=r"'obs.lidar': expected shape \[2, 1, 64, 64\], got \[2, 2, 64, 64\]"):
        small(wrong)
    wrong = good.clone()
    wrong["obs", "camera"] = torch.zeros(2, 3, 32, 128)
    with pytest.raises(PlannerInputError, match="'obs.camera': expected dtype torch.uint8, got torch.float32"):
        small(wrong)
    wrong = good.clone()
    wrong["obs", "ego_status"] = torch.zeros(2, 7)
    with pytest.raises(PlannerInputError, match=r"'obs.ego_status': expected shape \[2, 8\], got \[2, 7\]"):
        small(wrong)
    wrong = good.clone()
    wrong.set(FUTURE_INDEX_KEY, torch.tensor([0, 16]))
    with pytest.raises(PlannerInputError, match=r"plan.future_index.*outside \[0, 16\)"):
        small(wrong)
    with pytest.raises(PlannerInputError, match=r"batch_size \[B\], got \[\]"):
        small(good[0])


def test_steps_are_tensordict_modules_with_declared_keys(small):
    """Each step declares its keys and runs alone on a TensorDict or on plain tensors."""
    from tensordict.nn import TensorDictModuleBase

    steps = [small.backbone, small.ego_encoder, small.anchor_encoder, small.ego_query, small.world_model, small.idm,
             small.refinement[0], small.reanchor[0], small.planning, small.reward, small.score_fusion, small.bev_decoder]
    for step in steps:
        assert isinstance(step, TensorDictModuleBase) and step.in_keys and step.out_keys
    small.eval()
    td = make_obs(small.config, 2)
    with torch.no_grad():
        z = small.ego_encoder(obs_ego_status=td["obs", "ego_status"])  # dispatch: tensors in, tensor out
        assert torch.equal(z, small.ego_encoder.encode(td["obs", "ego_status"]))
        work = td.clone()
        work.batch_size = []
        small.backbone(work)
        assert work["latent", "bev_tokens"].shape == (2, 64, small.config.d_model)
    assert isinstance(small.world_model, LatentWorldModel)


def test_composes_with_tensordict_sequential(small):
    """The planner is a TensorDictModuleBase: it chains with other tensordict.nn modules."""
    from tensordict.nn import TensorDictModule, TensorDictSequential

    to_action = TensorDictModule(lambda x: x.clone(), in_keys=[("plan", "selected")], out_keys=["action"])
    policy = TensorDictSequential(small, to_action).eval()
    assert policy.in_keys == small.in_keys and "action" in policy.out_keys
    out = policy(make_obs(small.config, 2))
    assert torch.equal(out["action"], out["plan", "selected"])


def test_configured_metric_set_v2():
    cfg = load_model_config("idol_small")
    cfg.reward.metric_set = "v2"
    cfg.reward.score.log = {"tlc": 0.1, "nc": 0.1, "dac": 0.9, "ddc": 0.2}
    cfg.reward.score.sum = {"ttc": 7.0, "ep": 7.0, "lk": 3.0}
    torch.manual_seed(0)
    planner = IDOLPlanner.from_config(cfg, anchors=arc_anchors(16)).eval()
    out = planner(make_obs(cfg, 2))
    assert {k[2] for k in out.keys(True, True) if k[:2] == ("plan", "metric_logit")} == set(METRICS_V2)
    check_contract(planner, out, 2)


def test_a_few_steps_fit_a_fixed_batch():
    """The planner learns: offset regression, imitation, sub-metric and BEV terms fall."""
    import torch.nn.functional as F

    planner = build("idol_small", seed=0).train()
    td = make_obs(planner.config, 2, seed=1)
    gen = torch.Generator().manual_seed(2)
    winner = torch.tensor([3, 9])
    expert = planner.anchors[winner] + 0.5 * torch.randn(2, 8, 3, generator=gen)
    labels = {m: torch.rand(2, 16, generator=gen) for m in planner.metrics}
    h, w = planner.config.geometry.bev_size
    bev = torch.zeros(2, h, w, dtype=torch.long)
    bev[:, :, w // 4 : 3 * w // 4] = 1  # a road ahead
    bev[:, : h // 4, w // 2 - 2 : w // 2 + 2] = 7  # the ego box
    opt = torch.optim.AdamW(planner.parameters(), lr=2e-3)

    def loss_terms():
        picked = td.clone()
        picked.set(FUTURE_INDEX_KEY, winner)
        out = planner(picked)
        off = out["plan", "offset"][torch.arange(2), winner]
        return {
            "offset": F.l1_loss(off, expert - planner.anchors[winner]),
            "imitation": F.cross_entropy(out["plan", "imitation_logit"], winner),
            "offset_imitation": F.cross_entropy(out["plan", "offset_imitation_logit"], winner),
            "metrics": sum(F.binary_cross_entropy_with_logits(out["plan", "metric_logit", m], y) for m, y in labels.items()),
            "bev": F.cross_entropy(out["plan", "bev_logits"], bev),
        }

    first = {k: v.item() for k, v in loss_terms().items()}
    for _ in range(15):
        loss = sum(loss_terms().values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = {k: v.item() for k, v in loss_terms().items()}
    print({k: (round(first[k], 3), round(last[k], 3)) for k in first})
    for k in first:
        assert last[k] < first[k], (k, first[k], last[k])
    # soft sub-metric labels have an entropy floor; offsets and the BEV map fit fast
    assert last["offset"] < 0.5 * first["offset"] and last["bev"] < 0.5 * first["bev"]


def test_record_iterations_adds_per_iteration_maps_and_changes_nothing_else(small):
    """The picture keys of each refinement iteration (issue 14): written only when asked, the
    last iteration's equal to the default maps, every default output bit-identical."""
    small.eval()
    c = small.config
    k, u, g, iters = c.num_anchors, c.world_model.steps, small.grid, c.refinement.iterations
    with torch.no_grad():
        plain = small(make_obs(c, 2, seed=4))
        assert not small.recording_iterations
        small.record_iterations()
        assert small.recording_iterations
        try:
            rich = small(make_obs(c, 2, seed=4))
        finally:
            small.record_iterations(False)
        again = small(make_obs(c, 2, seed=4))
    assert set(again.keys(True, True)) == set(plain.keys(True, True))
    for key in plain.keys(True, True):
        assert torch.equal(plain.get(key), rich.get(key)), key
    spatial, change = rich["plan", "idm_spatial_map_iterations"], rich["plan", "latent_bev_change_iterations"]
    assert spatial.shape == (2, k, iters, g, g) and change.shape == (2, k, iters, u, g, g)
    torch.testing.assert_close(spatial[:, :, -1], plain["plan", "idm_spatial_map"])
    validate(rich, PLAN_KEYS)
