"""The planner's steps one by one: geometry, world-model injection, IDM windows, MLN,
score fusion, offsets, BEV decoder sampling, backbone weight loading."""

from __future__ import annotations

import math

import pytest
import timm
import torch
import torch.nn.functional as F

from idol_rl.modules import (
    AnchorEncoder,
    BEVSemanticDecoder,
    InverseDynamicsModel,
    LatentWorldModel,
    ModulatedLayerNorm,
    PlanningDecoder,
    ScoreFusion,
    TransFuserBackbone,
    bilinear_splat_weights,
    future_pose_indices,
    load_resnet_weights,
)
from idol_rl.modules.common import bilinear_sample, grid_coordinates
from tests.modules.helpers import arc_anchors, build


def test_splat_puts_the_ego_on_the_four_centre_cells():
    w = bilinear_splat_weights(torch.zeros(2), grid=8, range_m=32.0).reshape(8, 8)
    expected = torch.zeros(8, 8)
    expected[3:5, 3:5] = 0.25
    torch.testing.assert_close(w, expected)


def test_splat_rows_are_x_and_columns_are_y():
    # the centre of cell (row 5, col 2): x = -32 + 5.5 * 8, y = -32 + 2.5 * 8
    w = bilinear_splat_weights(torch.tensor([12.0, -12.0]), grid=8, range_m=32.0).reshape(8, 8)
    assert w[5, 2] == pytest.approx(1.0) and w.sum() == pytest.approx(1.0)
    # a quarter cell forward of the ego: more weight on row 4 than on row 3
    w = bilinear_splat_weights(torch.tensor([2.0, 0.0]), grid=8, range_m=32.0).reshape(8, 8)
    assert w[4, 3] == pytest.approx(0.375) and w[3, 3] == pytest.approx(0.125)


def test_splat_outside_the_grid_injects_less():
    far = bilinear_splat_weights(torch.tensor([[100.0, 0.0], [-32.0, 0.0]]), grid=8, range_m=32.0)
    assert far[0].sum() == 0
    assert far[1].sum() == pytest.approx(0.5)  # half of the point lies beyond the back edge


def test_a_forward_shifted_grid_moves_every_cell_by_the_shift():
    # lidar_center_x_m = 24: x in [-8, 56]; the ego (x = 0) sits in the second row band
    w = bilinear_splat_weights(torch.zeros(2), grid=8, range_m=32.0, center_x_m=24.0).reshape(8, 8)
    assert w[0:2, 3:5].sum() == pytest.approx(1.0) and w[0, 3] == pytest.approx(0.25)  # rows 0, 1: x = -4, +4
    pts = torch.tensor([[12.0, -12.0], [50.0, 3.0], [-20.0, 0.0]])
    shifted = grid_coordinates(pts, 8, 32.0, 24.0)
    torch.testing.assert_close(shifted, grid_coordinates(pts - torch.tensor([24.0, 0.0]), 8, 32.0))
    assert bilinear_splat_weights(pts[1], 8, 32.0, 24.0).sum() == pytest.approx(1.0)  # 50 m ahead: inside
    assert bilinear_splat_weights(pts[1], 8, 32.0).sum() == 0  # beyond the centred square
    assert bilinear_splat_weights(pts[2], 8, 32.0, 24.0).sum() == 0  # 20 m behind: no longer seen
    tokens = torch.randn(1, 64, 3)
    read, inside = bilinear_sample(tokens, pts[None], 8, 32.0, 24.0)
    torch.testing.assert_close(read[0], bilinear_splat_weights(pts, 8, 32.0, 24.0) @ tokens[0])
    assert inside[0].tolist() == [True, True, False]


def test_world_model_reinjects_at_the_trajectory_pose_of_each_future_time():
    torch.manual_seed(0)
    wm = LatentWorldModel(d_model=16, steps=4, layers=1, heads=2, ffn=32, grid=8, lidar_range_m=32.0, dropout=0.0).eval()
    assert future_pose_indices(4) == [1, 3, 5, 7] and future_pose_indices(2) == [3, 7]
    traj = arc_anchors(4).unsqueeze(0)  # [1, 4, 8, 3]
    pts = wm.injection_points(traj)
    assert torch.equal(pts[..., 0, :], torch.zeros(1, 4, 2))
    assert torch.equal(pts[..., 1:, :], traj[..., [1, 3, 5], :2])
    bev, query = torch.randn(1, 64, 16), torch.randn(1, 4, 16)
    with torch.no_grad():
        ref, _ = wm.rollout(bev, query, traj)
        moved = traj.clone()
        moved[..., 3, :2] += 8.0  # the pose of state 2 (t = 2 s): injected before step 2 -> state 3
        states, _ = wm.rollout(bev, query, moved)
        last = traj.clone()
        last[..., 7, :2] += 8.0  # the final pose is never injected (no step after state U)
        same, _ = wm.rollout(bev, query, last)
    assert torch.equal(states[:, :, :3], ref[:, :, :3]) and not torch.allclose(states[:, :, 3], ref[:, :, 3])
    assert torch.equal(same, ref)
    assert torch.equal(ref[:, :, 0], bev.unsqueeze(1).expand(1, 4, 64, 16))  # state 0 is the backbone's BEV


@pytest.mark.parametrize("frames, windows", [(2, 4), (4, 2)])
def test_idm_averages_over_the_transition_windows(frames, windows):
    torch.manual_seed(0)
    idm = InverseDynamicsModel(d_model=8, frames=frames, transition="idm", hidden=16, residual_blocks=1).eval()
    states = torch.randn(2, 3, 5, 4, 8)  # [B, K, U + 1, N, d] with U = 4
    spatial, glob = idm.infer(states)
    per_window = [idm.blocks(idm.fusion(torch.cat(states[:, :, w : w + frames].unbind(2), dim=-1))) for w in range(windows)]
    torch.testing.assert_close(spatial, torch.stack(per_window).mean(0))
    torch.testing.assert_close(glob, torch.stack([idm.global_head(s.mean(-2)) for s in per_window]).mean(0))


def test_idm_transition_modes_feed_the_mlp_what_they_say():
    window = torch.randn(3, 4, 5, 8)  # [M, T, N, d]
    diff = InverseDynamicsModel(8, 4, "latent_difference", 16, 1).transition_input(window)
    torch.testing.assert_close(diff, torch.cat((window[:, 1:] - window[:, :-1]).unbind(1), dim=-1))
    last = InverseDynamicsModel(8, 4, "future_state_only", 16, 1).transition_input(window)
    torch.testing.assert_close(last, window[:, -1])


def test_modulated_layer_norm_starts_as_layer_norm_and_follows_its_condition():
    torch.manual_seed(0)
    mln = ModulatedLayerNorm(6, 3)
    x, c = torch.randn(4, 6), torch.randn(4, 3)
    plain = F.layer_norm(x, (6,))
    torch.testing.assert_close(mln(x, c), plain)
    with torch.no_grad():
        mln.scale.weight.normal_()
        mln.shift.bias.fill_(0.5)
    torch.testing.assert_close(mln(x, c), plain * (1 + c @ mln.scale.weight.T) + 0.5)


def test_score_fusion_matches_the_wote_and_hydra_formulas():
    torch.manual_seed(0)
    im = torch.randn(2, 5)
    logits = {m: torch.randn(2, 5) for m in ("nc", "dac", "ep", "ttc", "comfort", "ddc", "tlc", "lk")}
    s = {m: torch.sigmoid(v) for m, v in logits.items()}
    p_im = torch.softmax(im, -1)
    wote = ScoreFusion(0.1, {"nc": 0.5, "dac": 0.5}, 1.0, {"ttc": 5.0, "comfort": 2.0, "ep": 5.0})
    expected = (0.1 * p_im.log() + 0.5 * s["nc"].log() + 0.5 * s["dac"].log()
                + (5 * s["ttc"] + 2 * s["comfort"] + 5 * s["ep"]).log())
    torch.testing.assert_close(wote.fuse(im, logits), expected)
    hydra = ScoreFusion(0.03, {"tlc": 0.1, "nc": 0.1, "dac": 0.9, "ddc": 0.2}, 6.0, {"ttc": 7.0, "ep": 7.0, "lk": 3.0})
    expected = (0.03 * p_im.log() + 0.1 * s["tlc"].log() + 0.1 * s["nc"].log() + 0.9 * s["dac"].log()
                + 0.2 * s["ddc"].log() + 6 * (7 * s["ttc"] + 7 * s["ep"] + 3 * s["lk"]).log())
    torch.testing.assert_close(hydra.fuse(im, logits), expected)
    traj = torch.randn(2, 5, 8, 3)
    score = hydra.fuse(im, logits)
    sel = ScoreFusion.select(score, traj)
    assert torch.equal(sel, traj[torch.arange(2), score.argmax(-1)])


def test_offsets_bound_the_heading_and_add_to_the_anchor():
    torch.manual_seed(0)
    head = PlanningDecoder(d_model=16, layers=1, heads=2, ffn=32, hidden=16, n_bev_tokens=4, dropout=0.0)
    with torch.no_grad():
        head.offset_head[-1].bias.fill_(50.0)  # saturate tanh
        anchor = arc_anchors(3).unsqueeze(0)
        offset, traj, offim, feat = head.plan(torch.randn(2, 3, 16), torch.randn(2, 4, 16), torch.randn(2, 16), anchor)
    assert offset.shape == traj.shape == (2, 3, 8, 3) and offim.shape == (2, 3) and feat.shape == (2, 3, 16)
    assert (offset[..., 2] <= math.pi).all() and offset[..., 2].max() > 3.1
    torch.testing.assert_close(traj, anchor + offset)


def test_anchor_encoder_is_continuous_across_the_heading_wrap():
    torch.manual_seed(0)
    enc = AnchorEncoder(16, 16, 1, 2, 32, 32.0, 0.0).eval()
    a = arc_anchors(4).unsqueeze(0)
    b = a.clone()
    b[..., 2] += 2 * math.pi
    torch.testing.assert_close(enc.encode(a), enc.encode(b), atol=1e-5, rtol=1e-5)


def test_bev_decoder_samples_the_target_frame():
    """The map is read at the target pixel centres: rows along x from 0 m, columns along y."""
    dec = BEVSemanticDecoder(8, [8], grid=8, lidar_range_m=32.0, bev_x_range_m=[0.0, 32.0],
                             bev_y_range_m=[-32.0, 32.0], bev_size=[128, 256])
    n = 64  # a source map over the LiDAR square with value = x (channel 0) and y (channel 1) of each pixel
    centres = -32.0 + (torch.arange(n) + 0.5) * 64.0 / n
    src = torch.stack(torch.meshgrid(centres, centres, indexing="ij")).unsqueeze(0)  # [1, 2, 64, 64]: (x, y)
    out = F.grid_sample(src, dec.sample_grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    x = (torch.arange(128) + 0.5) * 0.25
    y = -32.0 + (torch.arange(256) + 0.5) * 0.25
    lim = centres[-1].item()
    torch.testing.assert_close(out[0, :, 0], x.clamp(max=lim), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[1, 0, :], y.clamp(-lim, lim), atol=1e-4, rtol=0)
    logits = dec.decode(torch.randn(3, 64, 8))
    assert logits.shape == (3, 8, 128, 256)


def _small_resnet(in_chans: int = 3) -> torch.nn.Module:
    return timm.create_model("resnet18", pretrained=False, in_chans=in_chans, num_classes=10, channels=(16, 32, 64, 128))


def test_backbone_weights_load_from_a_local_file(tmp_path):
    torch.manual_seed(0)
    source = _small_resnet()
    path = tmp_path / "weights.pt"
    torch.save({"state_dict": source.state_dict()}, path)
    lidar = timm.create_model("resnet18", pretrained=False, in_chans=1, num_classes=0, global_pool="", channels=(16, 32, 64, 128))
    load_resnet_weights(lidar, path)
    torch.testing.assert_close(lidar.conv1.weight, source.conv1.weight.sum(1, keepdim=True))
    torch.testing.assert_close(lidar.layer3[0].conv1.weight, source.layer3[0].conv1.weight)
    planner = build("idol_small", [f"backbone.camera_weights={path}", f"backbone.lidar_weights={path}"])
    torch.testing.assert_close(planner.backbone.camera_encoder.layer4[1].conv2.weight, source.layer4[1].conv2.weight)
    torch.testing.assert_close(planner.backbone.lidar_encoder.conv1.weight, source.conv1.weight.sum(1, keepdim=True))
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        load_resnet_weights(lidar, tmp_path / "absent.pt")
    torch.save(timm.create_model("resnet18", pretrained=False, num_classes=0).state_dict(), path)  # other widths
    with pytest.raises(RuntimeError, match="size mismatch|do not fit"):
        load_resnet_weights(lidar, path)


def test_backbone_token_grid_is_the_lidar_grid():
    torch.manual_seed(0)
    bb = TransFuserBackbone(architecture="resnet18", channels=[16, 32, 64, 128], output_stride=8, camera_anchors=[4, 16],
                            lidar_anchors=[8, 8], fusion_layers=1, fusion_heads=4, fusion_mlp_ratio=2, d_model=24,
                            dropout=0.0).eval()
    cam = torch.randint(0, 256, (2, 3, 32, 128), dtype=torch.uint8)
    lid = torch.zeros(2, 1, 64, 64)
    with torch.no_grad():
        tokens = bb.encode(cam, lid)
        assert tokens.shape == (2, 64, 24)
        lid2 = lid.clone()
        lid2[..., 56:, :8] = 1.0  # returns far ahead (x ~ +30 m) on the right (y ~ -30 m)
        delta = (bb.encode(cam, lid2) - tokens).norm(dim=-1).reshape(2, 8, 8)
    assert delta[:, 7, 0].min() > 0  # the change shows in the matching corner token (row = x, col = y)
    assert delta[:, 7, 0].mean() > delta[:, 0, 7].mean()
