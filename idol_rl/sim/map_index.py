"""A uniform-grid index of a batch of scene maps, for exact point queries.

The map semantics are those of :mod:`idol_rl.data.keys` (module docstring): a lane segment
covers the points within ``lane_width / 2`` of its centreline polyline, with flat ends and
round joins (shapely's ``buffer(w / 2, cap_style="flat", join_style="round")``), i.e. the
union of one rectangle per polyline edge and, at every turning interior vertex, the round
join: the sector of the disc on the outer side between the two edge normals (no full disc,
which would poke out past the flat end of a lane made of short edges). Area polygons (intersections, roundabout sectors, car parks) are simple polygons.

Testing every query point against every edge would cost ``points x edges``; instead each
scene gets a grid of ``cell`` metre cells and every cell lists the few edges whose covered
region can reach it. A point then tests only the edges of its cell (exactly, no
rasterisation). Polygons use the same grid: each cell stores whether its centre lies in
each polygon, and a point's membership flips once per polygon edge crossed by the segment
from the cell centre to the point (that segment stays inside the cell, so only edges that
touch the cell matter).

Besides lane segments, the route centreline is indexed as a corridor of radius
``route_radius`` with round ends (distance to the polyline <= radius), for lane keeping.

Each question has its own cell lists (a layer): the corners' drivability sees LANE
corridors only, the multiple-lanes test every lane polygon, lane keeping the route
corridor. Cells are grouped by how many edges they list (tiers of 2, 4, 8, ... edges), so a
point of a straight road tests two or three edges, not the width of the busiest junction
cell. Cells that no polygon edge crosses answer polygon membership from a per-cell table.

Two things keep the index small without changing answers beyond 0.1 mm:

- Straight runs are merged. Exported centrelines have a point every 0.5 m even where the
  lane is straight; within fixed blocks of ``merge_block`` edges, the interior vertices of a
  block whose vertices all lie within ``merge_tolerance`` (10 um) of the block's chord, in
  order along it, are dropped, so that a straight lane is one edge per block instead of 32.
  The covered region moves by at most that tolerance (plus the same order at the block's
  ends), far below the centimetre scale of any decision and the float32 resolution of
  coordinates a few hundred metres from the ego.
- ``region``: when the caller knows where its query points lie (the scorer does: every
  point is within the circumscribed circle of a simulated ego box), the grid covers only
  that box per scene and geometry outside it is dropped. A 4 km highway then costs a few
  hundred cells, not thousands. Points outside the region are refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import AreaKind, LaneKind

# Where a cell's polygon reference point sits in the cell (fractions of the cell size). Not
# the centre: map coordinates are often round numbers, and a reference point exactly on a
# polygon edge would make the parity count ambiguous.
REF_POINT = (0.5731, 0.5417)

# Straight-run merging of polylines (see the module docstring): blocks of 32 edges, 10 um.
MERGE_BLOCK = 32
MERGE_TOLERANCE = 1e-5

# Edge feature columns: start point, unit direction, length, radius, full disc at the start
# (route), full disc at the end (route's last edge), round-join sector at the start (lanes),
# unit direction of the previous edge (for the sector).
_AX, _AY, _UX, _UY, _LEN, _R, _DISC_A, _DISC_B, _WEDGE, _PX, _PY = range(11)
_NF = 11


@dataclass
class PointQuery:
    """Answers for a set of query points [Q]."""

    lane: torch.Tensor | None  # [Q, L + 1] bool: inside lane polygon l (last column: padding)
    drivable: torch.Tensor  # [Q] inside the drivable area (LANE corridors or area polygons)
    on_route: torch.Tensor  # [Q] inside an on-route corridor
    near_route: torch.Tensor  # [Q] within route_radius of the route centreline
    intersection: torch.Tensor  # [Q] inside an INTERSECTION / ROUNDABOUT polygon


class MapIndex:
    """Grid index of the maps of a scene batch (``world.map`` and ``world.route`` of a
    TensorDict [B]).

    Args:
        scenes: TensorDict [B] following the scene contract.
        cell: grid cell size (m).
        route_radius: radius of the route corridor used for lane keeping (m).
        dtype: floating dtype of the stored geometry.
        region: optional per-scene box (lo [B, 2], hi [B, 2], m) holding every point that
            will be queried; the grid covers only that box (see the module docstring).
        merge_block, merge_tolerance: straight-run merging (module docstring); a block
            of 1 disables it.
    """

    def __init__(
        self,
        scenes: TensorDictBase,
        *,
        cell: float = 1.0,
        route_radius: float = 0.5,
        dtype=torch.float32,
        region: tuple[torch.Tensor, torch.Tensor] | None = None,
        merge_block: int = MERGE_BLOCK,
        merge_tolerance: float = MERGE_TOLERANCE,
    ):
        self.cell = float(cell)
        self.dtype = dtype
        mp = scenes["world", "map"]
        device = mp["lane_centerline"].device
        self.device = device
        b = scenes.batch_size[0]
        self.batch = b

        # ---------------- corridor edges: lane segments ------------------------------
        lvalid = mp["lane_valid"]  # [B, S]
        pts, pvalid = simplify_polylines(
            mp["lane_centerline"].to(dtype), mp["lane_point_valid"] & lvalid[..., None], merge_block, merge_tolerance
        )  # [B, S, P', 2], [B, S, P']
        if region is not None:
            region = tuple(torch.as_tensor(r, dtype=dtype, device=device).reshape(b, 2) for r in region)
        self.region = region
        edge_valid = pvalid[..., 1:] & pvalid[..., :-1] & lvalid[..., None]  # [B, S, P-1]
        a = pts[..., :-1, :]
        bpt = pts[..., 1:, :]
        radius = (mp["lane_width"].to(dtype) / 2)[..., None].expand(edge_valid.shape)
        seg_d = bpt - a
        seg_u = seg_d / torch.linalg.vector_norm(seg_d, dim=-1, keepdim=True).clamp_min(1e-12)
        prev_u = torch.cat([seg_u[..., :1, :], seg_u[..., :-1, :]], dim=-2)  # [B, S, P-1, 2]
        turn = (seg_u[..., 0] * prev_u[..., 1] - seg_u[..., 1] * prev_u[..., 0]).abs() > 1e-9
        turn |= (seg_u * prev_u).sum(-1) < 0
        wedge = torch.zeros_like(edge_valid)
        wedge[..., 1:] = edge_valid[..., :-1] & turn[..., 1:]  # round joins at turning interior vertices
        disc_a = torch.zeros_like(edge_valid)
        disc_b = torch.zeros_like(edge_valid)
        # Lane ids -> dense per-scene indices for the multiple-lanes test.
        lane_id = torch.where(lvalid, mp["lane_id"], torch.full_like(mp["lane_id"], -1))  # [B, S]
        dense = torch.full_like(lane_id, -1)
        num_lanes = 0
        for i in range(b):
            ids = lane_id[i]
            uniq, inv = torch.unique(ids[ids >= 0], return_inverse=True)
            dense[i, ids >= 0] = inv
            num_lanes = max(num_lanes, int(uniq.numel()))
        self.num_lanes = num_lanes
        lane_kind = mp["lane_kind"]
        flag_lane = (lane_kind == int(LaneKind.LANE)) & lvalid
        flag_route = mp["lane_on_route"] & lvalid
        seg_lane = torch.where(dense >= 0, dense, torch.full_like(dense, num_lanes))  # padding -> L
        per_edge = lambda x: x[..., None].expand(edge_valid.shape)  # noqa: E731

        # ---------------- corridor edges: route centreline ----------------------------
        route, rvalid = simplify_polylines(
            scenes["world", "route", "centerline"].to(dtype), scenes["world", "route", "valid"], merge_block, merge_tolerance
        )  # [B, R', 2], [B, R']
        r_edge_valid = rvalid[:, 1:] & rvalid[:, :-1]  # [B, R-1]
        r_count = rvalid.long().sum(1)
        r_idx = torch.arange(route.shape[1] - 1, device=device)
        r_last = r_idx[None] == (r_count[:, None] - 2)

        # Flatten both kinds into one edge table per scene: [B, E0, ...].
        fa = torch.cat([a.flatten(1, 2), route[:, :-1]], dim=1)
        fb = torch.cat([bpt.flatten(1, 2), route[:, 1:]], dim=1)
        fvalid = torch.cat([edge_valid.flatten(1, 2), r_edge_valid], dim=1)
        frad = torch.cat([radius.flatten(1, 2), torch.full_like(route[:, 1:, 0], route_radius)], dim=1)
        fdisc_a = torch.cat([disc_a.flatten(1, 2), torch.ones_like(r_edge_valid)], dim=1)
        fdisc_b = torch.cat([disc_b.flatten(1, 2), r_last], dim=1)
        fwedge = torch.cat([wedge.flatten(1, 2), torch.zeros_like(r_edge_valid)], dim=1)
        fprev = torch.cat([prev_u.flatten(1, 2), torch.zeros_like(route[:, 1:])], dim=1)
        if region is not None:  # edges whose covered region misses the query box: never tested
            lo_r, hi_r = region[0][:, None], region[1][:, None]
            fvalid = fvalid & _boxes_overlap(torch.minimum(fa, fb) - frad[..., None], torch.maximum(fa, fb) + frad[..., None], lo_r, hi_r)
        zeros_r = torch.zeros_like(r_edge_valid)
        self_lane = torch.cat([per_edge(seg_lane).flatten(1, 2), torch.full_like(r_idx[None].expand_as(r_edge_valid), num_lanes)], dim=1)
        fl_lane = torch.cat([per_edge(flag_lane).flatten(1, 2), zeros_r], dim=1)
        fl_onroute = torch.cat([per_edge(flag_route).flatten(1, 2), zeros_r], dim=1)
        fl_route = torch.cat([torch.zeros_like(edge_valid).flatten(1, 2), r_edge_valid], dim=1)
        fl_lanepoly = torch.cat([per_edge(dense >= 0).flatten(1, 2), zeros_r], dim=1)

        # ---------------- area polygons ---------------------------------------------
        verts = mp["area_polygon"].to(dtype)  # [B, G, V, 2]
        vvalid = mp["area_vertex_valid"] & mp["area_valid"][..., None]  # [B, G, V]
        self.num_polygons = verts.shape[1]
        area_kind = mp["area_kind"]
        self.poly_intersection = ((area_kind == int(AreaKind.INTERSECTION)) | (area_kind == int(AreaKind.ROUNDABOUT))) & mp["area_valid"]  # [B, G]
        self.poly_valid = mp["area_valid"] & (vvalid.long().sum(-1) >= 3)
        nxt = _next_index(vvalid)
        pe_start = verts
        pe_end = torch.gather(verts, 2, nxt[..., None].expand_as(verts))
        pe_valid = vvalid & self.poly_valid[..., None]

        # ---------------- grid extents per scene ------------------------------------
        big = torch.finfo(dtype).max
        lo_e = torch.minimum(fa, fb) - frad[..., None]
        hi_e = torch.maximum(fa, fb) + frad[..., None]
        lo_e = torch.where(fvalid[..., None], lo_e, torch.full_like(lo_e, big))
        hi_e = torch.where(fvalid[..., None], hi_e, torch.full_like(hi_e, -big))
        lo_p = torch.where(pe_valid[..., None], verts, torch.full_like(verts, big)).flatten(1, 2)
        hi_p = torch.where(pe_valid[..., None], verts, torch.full_like(verts, -big)).flatten(1, 2)
        lo = torch.minimum(lo_e.amin(1), lo_p.amin(1) if lo_p.shape[1] else lo_e.amin(1))  # [B, 2]
        hi = torch.maximum(hi_e.amax(1), hi_p.amax(1) if hi_p.shape[1] else hi_e.amax(1))
        if region is not None:
            lo, hi = torch.maximum(lo, region[0]), torch.minimum(hi, region[1])
        empty = (lo > hi).any(-1)
        lo = torch.where(empty[:, None], torch.zeros_like(lo), lo) - self.cell
        hi = torch.where(empty[:, None], torch.zeros_like(hi), hi) + self.cell
        dims = torch.ceil((hi - lo) / self.cell).long().clamp_min(1)  # [B, 2] (nx, ny)
        self.origin = lo  # [B, 2]
        self.dims = dims
        counts = dims[:, 0] * dims[:, 1]
        self.cell_offset = torch.cumsum(counts, 0) - counts  # [B]
        self.num_cells = int(counts.sum())  # sentinel cell = num_cells (empty)

        # ---------------- edge table + cell lists -----------------------------------
        d = fb - fa
        length = torch.linalg.vector_norm(d, dim=-1)
        unit = d / length.clamp_min(1e-12)[..., None]
        feat = torch.stack(
            [fa[..., 0], fa[..., 1], unit[..., 0], unit[..., 1], length, frad, fdisc_a.to(dtype), fdisc_b.to(dtype),
             fwedge.to(dtype), fprev[..., 0], fprev[..., 1]], dim=-1
        )  # [B, E0, 11]
        scene_of = torch.arange(b, device=device)[:, None].expand(fvalid.shape)
        keep = fvalid
        e_feat = torch.cat([feat[keep], torch.zeros(1, _NF, dtype=dtype, device=device)])  # [E + 1, 11]
        pair_cell, pair_edge = self._cell_edge_pairs(e_feat[:-1], scene_of[keep])  # [N], [N]
        pair_holds = self._rectangle_holds_cell(e_feat[:-1], scene_of[keep], pair_cell, pair_edge)  # [N]
        pad = lambda x, v: torch.cat([x[keep], torch.tensor([v], device=device)])  # noqa: E731
        lane_of_edge = pad(self_lane, num_lanes)
        # One layer per question, each listing only the edges that can answer it: the
        # corners' drivability never tests the route corridor, and so on. The layers asked
        # only "covered by any edge?" answer the cells that one edge's rectangle holds
        # without a test; the lane layer names every lane of a point, so it tests them all.
        edges = _EdgeTable(e_feat, lane_of_edge)
        layer = lambda flag, holds: _Layer(self.num_cells, edges, pair_cell, pair_edge, flag[keep][pair_edge], holds)  # noqa: E731
        self.drivable_layer = layer(fl_lane, pair_holds)  # LANE corridors (connectors alone are not drivable)
        self.lane_layer = layer(fl_lanepoly, None)  # every lane polygon, for the multiple-lanes test
        self.on_route_layer = layer(fl_onroute, pair_holds)
        self.route_layer = layer(fl_route, pair_holds)  # the route centreline corridor (lane keeping)

        # polygon edges
        p_keep = pe_valid
        if region is not None:  # edges outside the box cross no cell of it (cell_in_poly uses every vertex)
            p_keep = p_keep & _boxes_overlap(torch.minimum(pe_start, pe_end), torch.maximum(pe_start, pe_end), region[0][:, None, None], region[1][:, None, None])
        p_scene = torch.arange(b, device=device)[:, None, None].expand(pe_valid.shape)[p_keep]
        p_poly = torch.arange(verts.shape[1], device=device)[None, :, None].expand(pe_valid.shape)[p_keep]
        s0, s1 = pe_start[p_keep], pe_end[p_keep]
        self.pedge_start = torch.cat([s0, torch.zeros(1, 2, dtype=dtype, device=device)])
        self.pedge_end = torch.cat([s1, torch.zeros(1, 2, dtype=dtype, device=device)])
        self.pedge_poly = torch.cat([p_poly, torch.tensor([max(self.num_polygons, 1) - 1], device=device)])
        self.pedge_real = torch.cat([torch.ones_like(p_poly, dtype=torch.bool), torch.tensor([False], device=device)])
        pd = s1 - s0
        plen = torch.linalg.vector_norm(pd, dim=-1)
        pu = pd / plen.clamp_min(1e-12)[:, None]
        z = torch.zeros_like(plen)
        p_feat = torch.stack([s0[:, 0], s0[:, 1], pu[:, 0], pu[:, 1], plen, z, z, z, z, z, z], -1)
        self.pcell_row, self.pedge_cells = self._cells_near_edges(p_feat, p_scene, pad_value=self.pedge_start.shape[0] - 1)
        # centre of every cell inside each polygon of its scene: [num_cells + 1, G]; only
        # the cells of each polygon's bounding box can be inside.
        g = self.num_polygons
        self.cell_in_poly = torch.zeros(self.num_cells + 1, g, dtype=torch.bool, device=device)
        for i, j in self.poly_valid.nonzero().tolist() if g else ():
            self._fill_cell_in_polygon(i, j, verts[i, j][vvalid[i, j]])
        # per cell: inside some polygon / some intersection polygon (the sentinel: neither)
        scene_of_cell = torch.repeat_interleave(torch.arange(b, device=device), counts)
        self.cell_in_area = torch.cat([self.cell_in_poly[:-1].any(-1), self.cell_in_poly.new_zeros(1)])
        inter = self.cell_in_poly[:-1] & self.poly_intersection[scene_of_cell]
        self.cell_in_intersection = torch.cat([inter.any(-1), inter.new_zeros(1)])

    # ------------------------------------------------------------------------------
    def _fill_cell_in_polygon(self, i: int, j: int, pv: torch.Tensor) -> None:
        """Mark the cells of scene i whose centre is inside polygon j (vertices pv [V, 2]) by
        scanlines: the crossings of each cell row with the polygon edges, sorted, and the
        parity of the crossings left of each cell centre."""
        lo_c = torch.floor((pv.amin(0) - self.origin[i]) / self.cell).long().clamp_min(0)
        hi_c = torch.minimum(torch.floor((pv.amax(0) - self.origin[i]) / self.cell).long(), self.dims[i] - 1)
        if (hi_c < lo_c).any():
            return
        device = self.device
        ix = torch.arange(int(lo_c[0]), int(hi_c[0]) + 1, device=device)
        iy = torch.arange(int(lo_c[1]), int(hi_c[1]) + 1, device=device)
        xc = self.origin[i, 0] + (ix.to(self.dtype) + REF_POINT[0]) * self.cell  # [X]
        yc = self.origin[i, 1] + (iy.to(self.dtype) + REF_POINT[1]) * self.cell  # [Y]
        p0, p1 = pv, torch.roll(pv, -1, 0)
        straddle = (p0[None, :, 1] > yc[:, None]) != (p1[None, :, 1] > yc[:, None])  # [Y, V]
        dy = torch.where(p1[:, 1] == p0[:, 1], torch.ones_like(p0[:, 1]), p1[:, 1] - p0[:, 1])
        x_cross = p0[None, :, 0] + (yc[:, None] - p0[None, :, 1]) * (p1[None, :, 0] - p0[None, :, 0]) / dy[None]
        x_cross = torch.where(straddle, x_cross, torch.full_like(x_cross, float("inf"))).sort(-1).values
        left = torch.searchsorted(x_cross.contiguous(), xc[None].expand(len(iy), -1).contiguous())  # crossings < x
        cells = (self.cell_offset[i] + iy[:, None] * self.dims[i, 0] + ix[None, :]).flatten()
        self.cell_in_poly[cells, j] = (left % 2 == 1).flatten()

    def _cell_edge_pairs(self, feat: torch.Tensor, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(cell [N], edge [N]) pairs, sorted, of the edges (rows of ``feat``, scene
        ``scene``) whose covered region can reach a point of the cell (a superset: exact
        tests follow)."""
        device = self.device
        n = feat.shape[0]
        if n == 0:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty
        half = self.cell * math.sqrt(0.5)  # cell centre -> corner
        # Enumerate candidate cells piece by piece (pieces no longer than a cell), so that a
        # long edge (a 4 km shoulder polygon side) visits the cells along it, not its box;
        # only the part of the edge that can reach the grid is cut into pieces.
        length = feat[:, _LEN]
        margin = feat[:, _R] + half + self.cell
        grid_lo = self.origin[scene] - margin[:, None]
        grid_hi = self.origin[scene] + self.dims[scene].to(feat.dtype) * self.cell + margin[:, None]
        s_lo, s_hi = _clip_to_box(feat[:, [_AX, _AY]], feat[:, [_UX, _UY]], length, grid_lo, grid_hi)  # [n], [n] (m along)
        span_len = (s_hi - s_lo).clamp_min(0)
        pieces = torch.where(s_hi >= s_lo, torch.ceil(span_len / self.cell).long().clamp_min(1), torch.zeros_like(span_len, dtype=torch.long))
        edge = torch.repeat_interleave(torch.arange(n, device=device), pieces)
        k = torch.arange(edge.numel(), device=device) - (torch.cumsum(pieces, 0) - pieces)[edge]
        t0 = (s_lo[edge] + span_len[edge] * (k / pieces[edge]).to(feat.dtype))[:, None]
        t1 = (s_lo[edge] + span_len[edge] * ((k + 1) / pieces[edge]).to(feat.dtype))[:, None]
        start = feat[edge][:, [_AX, _AY]]
        vec = feat[edge][:, [_UX, _UY]]
        p, q = start + t0 * vec, start + t1 * vec
        r = feat[edge, _R]
        org = self.origin[scene[edge]]
        lo = torch.floor((torch.minimum(p, q) - r[:, None] - half - org) / self.cell).long()
        hi = torch.floor((torch.maximum(p, q) + r[:, None] + half - org) / self.cell).long()
        dims = self.dims[scene[edge]]
        lo = torch.maximum(lo, torch.zeros_like(lo))
        hi = torch.minimum(hi, dims - 1)
        span = (hi - lo + 1).clamp_min(0)  # [pieces, 2]
        sizes = span[:, 0] * span[:, 1]
        piece = torch.repeat_interleave(torch.arange(edge.numel(), device=device), sizes)
        k = torch.arange(piece.numel(), device=device) - (torch.cumsum(sizes, 0) - sizes)[piece]
        ix = lo[piece, 0] + k % span[piece, 0]
        iy = lo[piece, 1] + k // span[piece, 0]
        seg = edge[piece]
        dims = self.dims[scene[seg]]
        key = torch.unique((self.cell_offset[scene[seg]] + iy * dims[:, 0] + ix) * (n + 1) + seg)
        seg = key % (n + 1)
        centre = self._cell_centre(key // (n + 1), scene[seg], self.dtype)
        f = feat[seg]
        rel = centre - f[:, [_AX, _AY]]
        along = (rel * f[:, [_UX, _UY]]).sum(-1)
        perp = (rel[:, 0] * f[:, _UY] - rel[:, 1] * f[:, _UX]).abs()
        rr = f[:, _R] + half
        ok = (along >= -half) & (along <= f[:, _LEN] + half) & (perp <= rr)
        ok |= ((f[:, _DISC_A] > 0) | (f[:, _WEDGE] > 0)) & (torch.linalg.vector_norm(rel, dim=-1) <= rr)
        end = rel - f[:, [_UX, _UY]] * f[:, _LEN, None]
        ok |= (f[:, _DISC_B] > 0) & (torch.linalg.vector_norm(end, dim=-1) <= rr)
        key = key[ok]  # sorted by (cell, edge) already
        return key // (n + 1), key % (n + 1)

    def _rectangle_holds_cell(self, feat: torch.Tensor, scene: torch.Tensor, cell: torch.Tensor, edge: torch.Tensor) -> torch.Tensor:
        """[N] bool per (cell, edge) pair: the edge's rectangle holds every point that
        :meth:`query` assigns to the cell, with a margin far above float32 rounding, so that
        :meth:`_Block.covered` answers True for the edge at any such point.

        Why a margin: a point of the cell is tested in float32 (its cell found by a rounded
        floor, then the rectangle test on rounded differences and products), which errs by
        a few units in the last place of the coordinates (2e-7 relative); the margin, 0.1 mm
        plus 1e-5 of the coordinates' size (1 cm at 1 km), is a hundredfold that. The test
        runs in float64 on the edges' float32 features, the very numbers the query reads.
        Over a square cell the along / across coordinates are extreme at its corners:
        half the cell times (|u_x| + |u_y|) from their values at its centre."""
        f = feat.index_select(0, edge).double()  # [N, 11]
        centre = self._cell_centre(cell, scene.index_select(0, edge), torch.float64)
        rel = centre - f[:, [_AX, _AY]]
        along = rel[:, 0] * f[:, _UX] + rel[:, 1] * f[:, _UY]
        perp = (rel[:, 0] * f[:, _UY] - rel[:, 1] * f[:, _UX]).abs()
        reach = self.cell / 2 * (f[:, _UX].abs() + f[:, _UY].abs())
        margin = 1e-4 + 1e-5 * (centre.abs().sum(-1) + f[:, _AX].abs() + f[:, _AY].abs() + f[:, _LEN])
        return (f[:, _LEN] > 0) & (along - reach >= margin) & (along + reach <= f[:, _LEN] - margin) & (perp + reach <= f[:, _R] - margin)

    def _cells_near_edges(self, feat: torch.Tensor, scene: torch.Tensor, pad_value: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded lists of the edges (rows of ``feat``) whose covered region can reach a
        point of each cell: row of each cell [num_cells + 1] and the rows [rows + 1, W]."""
        device = self.device
        if feat.shape[0] == 0:
            empty = torch.zeros(self.num_cells + 1, dtype=torch.long, device=device)
            return empty, torch.full((1, 1), pad_value, dtype=torch.long, device=device)
        cell, seg = self._cell_edge_pairs(feat, scene)
        # Compressed rows: only cells that list an edge get one (the grid of a long map is
        # mostly empty); the last row is the empty sentinel.
        occupied, per_cell, row, rank = _runs(cell)
        row_of = torch.full((self.num_cells + 1,), occupied.numel(), dtype=torch.long, device=device)
        row_of[occupied] = torch.arange(occupied.numel(), device=device)
        width = max(int(per_cell.max()) if per_cell.numel() else 1, 1)
        table = torch.full((occupied.numel() + 1, width), pad_value, dtype=torch.long, device=device)
        table[row, rank] = seg
        return row_of, table

    def _cell_of(self, points: torch.Tensor, scene: torch.Tensor | None) -> torch.Tensor:
        """Cells [Q] of points [Q, 2] of scenes ``scene`` [Q], or of points [B, N, 2] grouped
        by scene (``scene`` None; Q = B x N): per-scene values broadcast then instead of being
        copied per point. Points outside the grid (NaN and infinite coordinates too) get the
        empty sentinel cell."""
        if scene is None:
            origin, dims, offset = self.origin[:, None], self.dims[:, None], self.cell_offset[:, None]
        else:
            origin, dims, offset = (x.index_select(0, scene) for x in (self.origin, self.dims, self.cell_offset))
        idx = torch.floor((points - origin) / self.cell)
        # x and y apart (reductions over a dimension of 2 cost more than the tests); a point
        # with a NaN or infinite coordinate fails one of the range tests.
        ix, iy = idx[..., 0], idx[..., 1]
        grid = dims.to(idx.dtype)
        inside = (ix >= 0) & (iy >= 0) & (ix < grid[..., 0]) & (iy < grid[..., 1])
        # The cell id in floating point, exact for integers up to 2 / eps (2^24 in float32;
        # float64 beyond), converted once: int64 arithmetic would first convert both
        # coordinates and then move twice the bytes per point.
        exact = idx.dtype if self.num_cells < 2.0 / torch.finfo(idx.dtype).eps else torch.float64
        ix, iy, grid = ix.to(exact), iy.to(exact), grid.to(exact)
        cell = torch.where(inside, iy * grid[..., 0] + ix + offset.to(exact), torch.full_like(ix, self.num_cells))
        return cell.long().reshape(-1)

    def _cell_coords(self, cell: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        """Integer coordinates [N, 2] (column, row) of the grid cells ``cell`` [N] of scenes
        ``scene`` [N]."""
        local = cell - self.cell_offset[scene]
        nx = self.dims[scene, 0]
        return torch.stack([local % nx, local // nx], -1)

    def _cell_centre(self, cell: torch.Tensor, scene: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """Centres [N, 2] (in ``dtype``) of the grid cells ``cell`` [N] of scenes ``scene`` [N]."""
        return self._cell_coords(cell, scene).to(dtype) * self.cell + self.cell / 2 + self.origin[scene].to(dtype)

    def _cell_reference(self, cell: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        """Polygon reference points [Q, 2] of the grid cells ``cell`` [Q] of scenes ``scene``
        [Q] (see ``REF_POINT``)."""
        origin = self.origin.index_select(0, scene)
        idx = self._cell_coords(cell, scene)
        return origin + (idx.to(self.dtype) + torch.tensor(REF_POINT, dtype=self.dtype, device=self.device)) * self.cell

    # ------------------------------------------------------------------------------
    def query(
        self, points: torch.Tensor, scene: torch.Tensor | None, *, lanes: bool = False, route: bool = False, corridors: bool = True
    ) -> PointQuery:
        """Map answers for points [Q, 2] (current rear-axle frame) of scenes ``scene`` [Q], or
        for points [B, N, 2] grouped by scene (``scene`` None: answers for the Q = B x N
        points in that order).

        ``drivable`` and ``intersection`` are always answered; ``lanes`` adds the per-lane
        membership and ``route`` the route relations (``on_route``, ``near_route``; False
        otherwise). Without ``corridors`` the lane corridors are not tested for
        ``drivable``, which then holds the area polygons' part only (the polygon answers and,
        with ``route``, the route relations are still computed). With a ``region``, every
        point must lie in its scene's box."""
        points = points.to(self.dtype)
        if self.region is not None and points.numel():
            if scene is None:  # per scene, the points' bounding box (a NaN propagates into it and fails)
                lo, hi = self.region[0][:, None], self.region[1][:, None]
                p_lo, p_hi = torch.aminmax(points, dim=1, keepdim=True)  # one pass (amin and amax: two slower ones)
                fits = bool(((p_lo >= lo) & (p_hi <= hi)).all())
            else:
                lo, hi = self.region[0].index_select(0, scene), self.region[1].index_select(0, scene)
                fits = bool(((points >= lo) & (points <= hi)).all())
            if not fits:
                outside = ~((points >= lo) & (points <= hi)).all(-1)
                first = tuple(int(i) for i in outside.nonzero()[0])
                where = int(scene[first[0]]) if scene is not None else first[0]
                lo, hi = lo.expand_as(points), hi.expand_as(points)
                raise ValueError(
                    f"MapIndex.query: {int(outside.sum())} of {outside.numel()} points lie outside the index region, "
                    f"first {points[first].tolist()} of scene {where} (region {lo[first].tolist()} .. {hi[first].tolist()})"
                )
        per_scene = None if scene is not None else points.shape[1]
        cell = self._cell_of(points, scene)  # [Q]
        points = points.reshape(-1, 2)
        # corridors
        q = points.shape[0]
        drivable = torch.zeros(q, dtype=torch.bool, device=self.device)
        on_route = torch.zeros_like(drivable)
        near_route = torch.zeros_like(drivable)
        lane = None
        if corridors:
            drivable = self.drivable_layer.covered_any(points, cell)
        if route:
            on_route = self.on_route_layer.covered_any(points, cell)
            near_route = self.route_layer.covered_any(points, cell)
        if lanes:
            lane = self.lane_layer.covered_lanes(points, cell, self.num_lanes)
        # polygons: a cell no polygon edge crosses is inside a polygon wholly or not at all
        intersection = self.cell_in_intersection.index_select(0, cell)
        if self.num_polygons:
            in_area = self.cell_in_area.index_select(0, cell)
            prow = self.pcell_row.index_select(0, cell)
            edgy = (prow != self.pedge_cells.shape[0] - 1).nonzero()[:, 0]  # points whose cell an edge crosses
            if edgy.numel():
                scene_e = edgy // per_scene if scene is None else scene.index_select(0, edgy)
                cell_e = cell.index_select(0, edgy)
                cell_ref = self._cell_reference(cell_e, scene_e)  # [q', 2]
                points_e = points.index_select(0, edgy)
                pe = self.pedge_cells.index_select(0, prow.index_select(0, edgy))  # [q', W2]
                s0, s1 = self.pedge_start[pe], self.pedge_end[pe]  # [q', W2, 2]
                flip = _crosses(cell_ref[:, None, :], points_e[:, None, :], s0, s1) & self.pedge_real[pe]
                parity = torch.zeros(edgy.numel(), self.num_polygons, dtype=torch.long, device=self.device)
                parity.scatter_add_(1, self.pedge_poly[pe], flip.long())
                in_poly = (self.cell_in_poly[cell_e] ^ (parity % 2 == 1)) & self.poly_valid[scene_e]  # [q', G]
                in_area[edgy] = in_poly.any(-1)
                intersection[edgy] = (in_poly & self.poly_intersection[scene_e]).any(-1)
            drivable = drivable | in_area
        return PointQuery(lane=lane, drivable=drivable, on_route=on_route, near_route=near_route, intersection=intersection)


class _Layer:
    """The cells' edge lists for one question, as dense per-cell rows grouped in tiers.

    Most cells of a merged straight road list two or three edges while curve and junction
    cells list dozens, so cells are grouped by how many edges they list (tiers of width 2,
    4, 8, ...) and a point is tested against its cell's row in its tier only.

    With ``holds`` ([N] per pair: the edge's rectangle holds the whole cell,
    :meth:`MapIndex._rectangle_holds_cell`) the cells some listed edge holds are ``full``:
    :meth:`covered_any` answers True there without a test (most points of a lane's interior)
    and they get no row. A layer built so cannot answer :meth:`covered_lanes`."""

    def __init__(self, num_cells: int, edges: _EdgeTable, cell: torch.Tensor, edge: torch.Tensor, use: torch.Tensor,
                 holds: torch.Tensor | None = None):
        device = edges.lane.device
        self.full = torch.zeros(num_cells + 1, dtype=torch.bool, device=device)  # the sentinel cell is never full
        if holds is not None:
            self.full[cell[use & holds]] = True
            use = use & ~self.full[cell]
        self.answers_full = holds is not None
        cell, edge = cell[use], edge[use]  # sorted by (cell, edge)
        pad_edge = edges.lane.shape[0] - 1
        self.tier = torch.full((num_cells + 1,), -1, dtype=torch.long, device=device)  # the sentinel cell stays empty
        self.pos = torch.zeros(num_cells + 1, dtype=torch.long, device=device)
        self.blocks: list[_Block | None] = []
        if not cell.numel():
            return
        occupied, per_cell, pair_occ, rank = _runs(cell)
        widths = [2]
        while widths[-1] < int(per_cell.max()):
            widths.append(widths[-1] * 2)
        tier_occ = torch.bucketize(per_cell, torch.tensor(widths, device=device))  # smallest width >= count
        self.tier[occupied] = tier_occ
        pair_tier = tier_occ[pair_occ]
        for j, w in enumerate(widths):
            cells_j = occupied[tier_occ == j]
            if not cells_j.numel():
                self.blocks.append(None)
                continue
            self.pos[cells_j] = torch.arange(cells_j.numel(), device=device)
            mine = pair_tier == j
            table = torch.full((cells_j.numel(), w), pad_edge, dtype=torch.long, device=device)
            table[self.pos[cell[mine]], rank[mine]] = edge[mine]
            self.blocks.append(_Block(edges, table))

    def _visit(self, points: torch.Tensor, cell: torch.Tensor):
        tier, pos = self.tier.index_select(0, cell), self.pos.index_select(0, cell)
        for j, block in enumerate(self.blocks):
            if block is None:
                continue
            sel = (tier == j).nonzero()[:, 0]
            if sel.numel():
                row = pos.index_select(0, sel)
                yield sel, block, row, block.covered(points.index_select(0, sel), row)  # [q'], [q', W]

    def covered_any(self, points: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
        """[Q] bool: covered by some edge of the layer."""
        out = self.full.index_select(0, cell)
        for sel, _, _, covered in self._visit(points, cell):
            out[sel] = covered.any(-1)
        return out

    def covered_lanes(self, points: torch.Tensor, cell: torch.Tensor, num_lanes: int) -> torch.Tensor:
        """[Q, L + 1] bool: covered by lane l (the last column collects padding)."""
        if self.answers_full:
            raise RuntimeError("a layer that answers full cells without a test lists no edges there: it cannot name lanes")
        out = torch.zeros(points.shape[0], num_lanes + 1, dtype=torch.bool, device=points.device)
        for sel, block, row, covered in self._visit(points, cell):
            # uint8: scatter reductions on bool tensors are not available on every device
            hit = torch.zeros(sel.numel(), num_lanes + 1, dtype=torch.uint8, device=points.device)
            hit.scatter_reduce_(1, block.lane.index_select(0, row), covered.to(torch.uint8), reduce="amax")
            out[sel] = hit > 0
        return out


class _EdgeTable:
    """The corridor edges' features as :meth:`_Block.covered` reads them, one contiguous plane
    per feature [9, E + 1] and flag [3, E + 1] (last column: the padding edge, a zero edge that
    covers nothing), computed once for every layer and tier."""

    def __init__(self, e_feat: torch.Tensor, lane_of_edge: torch.Tensor):
        f = e_feat.T  # [11, E + 1]
        # Rectangle radius -1 for degenerate (zero-length) edges, so that only their discs count.
        rect_r = torch.where(f[_LEN] > 0, f[_R], torch.full_like(f[_R], -1.0))
        self.planes = torch.stack([f[_AX], f[_AY], f[_UX], f[_UY], f[_LEN], rect_r, f[_R] ** 2, f[_PX], f[_PY]], 0)  # [9, E + 1]
        self.flags = torch.stack([f[_DISC_A] > 0, f[_DISC_B] > 0, f[_WEDGE] > 0], 0)  # [3, E + 1]
        self.lane = lane_of_edge  # [E + 1] dense lane index (L: not a lane polygon)


class _Block:
    """Edge features gathered per row of a cell table ([rows, W]; padding: a zero edge,
    which covers nothing)."""

    def __init__(self, edges: _EdgeTable, table: torch.Tensor):
        self.feat = edges.planes[:, table]  # [9, rows, W]: one contiguous [Q, W] plane per feature after a gather
        self.disc_a, self.disc_b, self.wedge = edges.flags[:, table]  # [rows, W] each
        self.any_start_round = bool((self.disc_a | self.wedge).any())  # lanes: joins; route: discs
        self.any_end_disc = bool(self.disc_b.any())  # the route's last edge only
        self.lane = edges.lane[table]  # [rows, W] dense lane index (L: not a lane polygon)

    def covered(self, points: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
        """[Q, W]: point covered by the corridor part of each listed edge (rectangle, round
        join sector, route end discs)."""
        ax, ay, ux, uy, length, rect_r, r2, px, py = self.feat.index_select(1, row)  # 9 x [Q, W] (index_select: 2x aten::index here)
        rx = points[:, 0, None] - ax
        ry = points[:, 1, None] - ay
        along = rx * ux + ry * uy
        covered = (rx * uy - ry * ux).abs() <= rect_r
        covered &= along >= 0
        covered &= along <= length
        if self.any_start_round:
            da = rx * rx + ry * ry <= r2
            # round join: the disc sector beyond the previous edge and before this one
            covered |= da & (self.disc_a.index_select(0, row) | (self.wedge.index_select(0, row) & (along <= 0) & (rx * px + ry * py >= 0)))
        if self.any_end_disc:
            bx = rx - ux * length
            by = ry - uy * length
            covered |= self.disc_b.index_select(0, row) & (bx * bx + by * by <= r2)
        return covered


def _runs(cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Runs of equal values in a sorted [N] tensor of cell ids: the cells [R], their counts
    [R], each element's run [N] and its rank inside the run [N]."""
    occupied, per_cell = torch.unique_consecutive(cell, return_counts=True)
    run = torch.repeat_interleave(torch.arange(occupied.numel(), device=cell.device), per_cell)
    rank = torch.arange(cell.numel(), device=cell.device) - (torch.cumsum(per_cell, 0) - per_cell)[run]
    return occupied, per_cell, run, rank


def simplify_polylines(pts: torch.Tensor, valid: torch.Tensor, block: int, tolerance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge straight runs of polylines [..., P, 2] with valid prefixes [..., P].

    The vertices are cut into fixed blocks of ``block`` edges (the last block of a line ends
    at its last valid vertex). A block whose interior vertices all lie within
    ``tolerance`` of the chord from its first to its last vertex, each further along the
    chord than the one before, loses its interior vertices. Returns the compacted
    polylines [..., P', 2] and their valid prefixes, P' the longest remaining line."""
    p = pts.shape[-2]
    if block <= 1 or p < 3:
        return pts, valid
    lead = pts.shape[:-2]
    device = pts.device
    i = torch.arange(p, device=device)
    last = (valid.long().sum(-1) - 1).clamp_min(0)[..., None]  # [..., 1]
    a = (i // block) * block  # first vertex of each vertex's block [P]
    e = torch.minimum(a + block, last)  # last vertex of that block [..., P]
    pa = pts[..., a, :]
    pe = torch.gather(pts, -2, e[..., None].expand(*e.shape, 2))
    chord = pe - pa
    length = torch.linalg.vector_norm(chord, dim=-1)
    u = chord / length.clamp_min(1e-12)[..., None]
    rel = pts - pa
    along = (rel * u).sum(-1)
    dev = (rel[..., 0] * u[..., 1] - rel[..., 1] * u[..., 0]).abs()
    interior = (i > a) & (i < e) & (length > 0)
    # Vertex i of a block is fine if it is close to the chord and beyond vertex i - 1
    # (both measured along the chord of i's block); the block's last edge then goes forward
    # too, as its last interior vertex lies before the chord's end.
    prev_along = torch.where(i > a, _shifted_along(pts, pa, u), torch.full_like(along, -float("inf")))
    fine = ~interior | ((dev <= tolerance) & (along > prev_along) & (along < length))
    nblocks = -(-p // block)
    pad = nblocks * block - p
    fine_b = torch.nn.functional.pad(fine, (0, pad), value=True).reshape(*lead, nblocks, block).all(-1)  # [..., nblocks]
    drop = interior & fine_b[..., i // block]
    keep = valid & ~drop
    order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)  # kept vertices first, in order
    count = keep.long().sum(-1)
    width = max(int(count.max()) if count.numel() else 0, 2)
    order = order[..., :width]
    out = torch.gather(pts, -2, order[..., None].expand(*order.shape, 2))
    out_valid = torch.arange(width, device=device) < count[..., None]
    return out, out_valid


def _shifted_along(pts: torch.Tensor, pa: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Along-chord coordinate of vertex i - 1, measured on vertex i's block chord."""
    prev = torch.cat([pts[..., :1, :], pts[..., :-1, :]], -2)
    return ((prev - pa) * u).sum(-1)


def _boxes_overlap(lo: torch.Tensor, hi: torch.Tensor, rlo: torch.Tensor, rhi: torch.Tensor) -> torch.Tensor:
    """Axis-aligned boxes [..., 2] (lo, hi) overlap boxes (rlo, rhi), broadcasting."""
    return ((lo <= rhi) & (hi >= rlo)).all(-1)


def _clip_to_box(start: torch.Tensor, unit: torch.Tensor, length: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Liang-Barsky: the part [s_lo, s_hi] (m along ``unit``) of segments start + s unit,
    s in [0, length], inside boxes [lo, hi]; s_lo > s_hi where a segment misses its box."""
    s_lo = torch.zeros_like(length)
    s_hi = length.clone()
    for d in range(2):
        ud = unit[:, d]
        flat = ud.abs() < 1e-12
        inv = 1.0 / torch.where(flat, torch.ones_like(ud), ud)
        t_a = (lo[:, d] - start[:, d]) * inv
        t_b = (hi[:, d] - start[:, d]) * inv
        near, far = torch.minimum(t_a, t_b), torch.maximum(t_a, t_b)
        inside = (start[:, d] >= lo[:, d]) & (start[:, d] <= hi[:, d])
        near = torch.where(flat, torch.where(inside, torch.full_like(near, -float("inf")), torch.full_like(near, float("inf"))), near)
        far = torch.where(flat, torch.where(inside, torch.full_like(far, float("inf")), torch.full_like(far, -float("inf"))), far)
        s_lo, s_hi = torch.maximum(s_lo, near), torch.minimum(s_hi, far)
    return s_lo, s_hi


def _next_index(valid: torch.Tensor) -> torch.Tensor:
    v = valid.shape[-1]
    idx = torch.arange(v, device=valid.device)
    count = valid.long().sum(-1, keepdim=True)
    nxt = idx + 1
    return torch.where(nxt >= count, torch.zeros_like(nxt), nxt).expand(valid.shape)


def _crosses(c: torch.Tensor, p: torch.Tensor, s0: torch.Tensor, s1: torch.Tensor) -> torch.Tensor:
    """Segment c-p crosses edge s0-s1, with a half-open rule at the edge's end points so
    that a vertex on c-p is counted once for the two edges meeting there."""

    def orient(a, b, x):
        return (b[..., 0] - a[..., 0]) * (x[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (x[..., 0] - a[..., 0])

    o_s0 = orient(c, p, s0) > 0
    o_s1 = orient(c, p, s1) > 0
    o_c = orient(s0, s1, c)
    o_p = orient(s0, s1, p)
    return (o_s0 != o_s1) & ((o_c > 0) != (o_p > 0)) & (o_c != 0)
