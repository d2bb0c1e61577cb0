"""MapIndex: straight-run merging and the query region change no answer; bad queries are refused."""

from __future__ import annotations

import math

import pytest
import torch

from idol_rl.sim.map_index import MapIndex, simplify_polylines


def _line(n: int, spacing: float = 0.5, heading: float = 0.3) -> torch.Tensor:
    s = torch.arange(n, dtype=torch.float64) * spacing
    return torch.stack([10.0 + s * math.cos(heading), -5.0 + s * math.sin(heading)], -1)


def test_straight_line_merges_to_one_edge_per_block():
    pts = _line(70)[None].float()  # 69 edges, rotated: float32 rounding, not exactly collinear
    out, valid = simplify_polylines(pts, torch.ones(1, 70, dtype=torch.bool), 32, 1e-5)
    kept = out[0][valid[0]]
    assert kept.shape[0] == 4  # vertices 0, 32, 64 and the last one
    torch.testing.assert_close(kept, pts[0, [0, 32, 64, 69]])


def test_curves_kinks_and_reversals_are_kept():
    t = torch.linspace(0, 1.0, 41, dtype=torch.float64)
    arc = torch.stack([30.0 * torch.sin(t), 30.0 * (1 - torch.cos(t))], -1)  # 0.75 m spacing on a 30 m radius
    kink = _line(41)
    kink[20, 1] += 1e-3  # a 1 mm bump is 100x the tolerance
    back = _line(41)
    back[20] = back[18]  # doubles back along the chord
    pts = torch.stack([arc, kink, back])
    valid = torch.ones(3, 41, dtype=torch.bool)
    out, out_valid = simplify_polylines(pts, valid, 32, 1e-5)
    counts = out_valid.sum(1).tolist()
    assert counts[0] == 41  # nothing straight on the arc
    # kink and reversal: the first block (vertices 0..32) keeps every vertex, the straight
    # rest (32..40) only its end points.
    assert counts[1] == counts[2] == 34
    torch.testing.assert_close(out[1, :34], kink[list(range(33)) + [40]])
    torch.testing.assert_close(out[2, :34], back[list(range(33)) + [40]])


def test_valid_prefix_and_padding_rows():
    pts = torch.zeros(2, 50, 2)
    pts[0, :45] = _line(45).float()
    valid = torch.zeros(2, 50, dtype=torch.bool)
    valid[0, :45] = True  # row 1: no valid point at all
    out, out_valid = simplify_polylines(pts, valid, 32, 1e-5)
    assert out_valid[0].sum() == 3 and out_valid[1].sum() == 0  # vertices 0, 32, 44
    torch.testing.assert_close(out[0, :3], pts[0, [0, 32, 44]])


def _boundary_points(scenes, n: int, seed: int = 0):
    """Points 1 mm .. 1 m inside or outside lane corridor edges (the places where a moved
    boundary would show), near each scene's ego."""
    g = torch.Generator().manual_seed(seed)
    mp = scenes["world", "map"]
    valid = mp["lane_point_valid"] & mp["lane_valid"][..., None]
    bi, si, pi = valid.nonzero(as_tuple=True)
    pick = torch.randint(0, bi.numel(), (n,), generator=g)
    centre = mp["lane_centerline"][bi[pick], si[pick], pi[pick]]
    half = mp["lane_width"][bi[pick], si[pick]] / 2
    offset = (1e-3 + torch.rand(n, generator=g) * 1.0) * torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    angle = torch.rand(n, generator=g) * 2 * math.pi
    points = centre + torch.stack([angle.cos(), angle.sin()], -1) * (half + offset)[:, None]
    keep = (points.abs() < 80).all(-1)
    return points[keep], bi[pick][keep]


def test_merging_and_region_change_no_answer(family_scenes):
    points, scene = _boundary_points(family_scenes, 60_000)
    b = family_scenes.batch_size[0]
    region = (torch.full((b, 2), -81.0), torch.full((b, 2), 81.0))
    exact = MapIndex(family_scenes, merge_block=1)
    fast = MapIndex(family_scenes, region=region)
    for kw in ({"lanes": True}, {"route": True}):
        a, f = exact.query(points, scene, **kw), fast.query(points, scene, **kw)
        for name in ("drivable", "on_route", "near_route", "intersection", "lane"):
            x, y = getattr(a, name), getattr(f, name)
            if x is not None:
                assert torch.equal(x, y), (name, int((x != y).sum()))
    assert exact.lane_layer.blocks and sum(blk.feat.shape[1] * blk.feat.shape[2] for blk in fast.lane_layer.blocks if blk is not None) < sum(
        blk.feat.shape[1] * blk.feat.shape[2] for blk in exact.lane_layer.blocks if blk is not None
    )


def test_points_outside_the_region_are_refused(family_scenes):
    b = family_scenes.batch_size[0]
    index = MapIndex(family_scenes, region=(torch.full((b, 2), -10.0), torch.full((b, 2), 10.0)))
    index.query(torch.tensor([[9.0, -9.0]]), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"outside the index region.*scene 3"):
        index.query(torch.tensor([[0.0, 0.0], [10.5, 0.0]]), torch.tensor([0, 3]))


def test_cells_a_rectangle_holds_answer_as_the_edge_tests(family_scenes, monkeypatch):
    """The drivable / on-route / route layers answer the cells one edge's rectangle holds
    without testing (MapIndex._rectangle_holds_cell); at points next to the corridors' edges
    and anywhere in the region the answers equal those of the edge tests, bit for bit."""
    b = family_scenes.batch_size[0]
    region = (torch.full((b, 2), -81.0), torch.full((b, 2), 81.0))
    points, scene = _boundary_points(family_scenes, 60_000, seed=1)
    g = torch.Generator().manual_seed(2)
    spread = torch.rand(60_000, 2, generator=g) * 160 - 80
    points, scene = torch.cat([points, spread]), torch.cat([scene, torch.randint(0, b, (60_000,), generator=g)])
    fast = MapIndex(family_scenes, region=region)
    assert float(fast.drivable_layer.full[fast._cell_of(points, scene)].float().mean()) > 0.05  # not a vacuous test
    monkeypatch.setattr(MapIndex, "_rectangle_holds_cell", lambda self, feat, scene, cell, edge: torch.zeros_like(cell, dtype=torch.bool))
    tested = MapIndex(family_scenes, region=region)
    assert not tested.drivable_layer.full.any()
    a, f = tested.query(points, scene, route=True), fast.query(points, scene, route=True)
    for name in ("drivable", "on_route", "near_route"):
        assert torch.equal(getattr(a, name), getattr(f, name)), name
    with pytest.raises(RuntimeError, match="cannot name lanes"):
        fast.drivable_layer.covered_lanes(points, fast._cell_of(points, scene), fast.num_lanes)
