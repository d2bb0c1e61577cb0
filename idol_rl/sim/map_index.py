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
    """

    def __init__(
        self, scenes: TensorDictBase, *, cell: float = 1.0, route_radius: float = 0.5, dtype=torch.float32, main_width: int = 16
    ):
        self.cell = float(cell)
        self.dtype = dtype
        mp = scenes["world", "map"]
        device = mp["lane_centerline"].device
        self.device = device
        b = scenes.batch_size[0]
        self.batch = b

        # ---------------- corridor edges: lane segments ------------------------------
        pts = mp["lane_centerline"].to(dtype)  # [B, S, P, 2]
        pvalid = mp["lane_point_valid"]  # [B, S, P]
        lvalid = mp["lane_valid"]  # [B, S]
        s_count, p_count = pts.shape[1], pts.shape[2]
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
        route = scenes["world", "route", "centerline"].to(dtype)  # [B, R, 2]
        rvalid = scenes["world", "route", "valid"]  # [B, R]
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
        zeros_r = torch.zeros_like(r_edge_valid)
        self_lane = torch.cat([per_edge(seg_lane).flatten(1, 2), torch.full_like(r_idx[None].expand_as(r_edge_valid), num_lanes)], dim=1)
        fl_lane = torch.cat([per_edge(flag_lane).flatten(1, 2), zeros_r], dim=1)
        fl_onroute = torch.cat([per_edge(flag_route).flatten(1, 2), zeros_r], dim=1)
        fl_route = torch.cat([torch.zeros_like(edge_valid).flatten(1, 2), r_edge_valid], dim=1)
        fl_lanepoly = torch.cat([per_edge(dense >= 0).flatten(1, 2), zeros_r], dim=1)
        del s_count, p_count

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
        self.cell_row, table = self._cells_near_edges(e_feat[:-1], scene_of[keep], pad_value=e_feat.shape[0] - 1)  # [rows + 1, W]
        pad = lambda x, v: torch.cat([x[keep], torch.tensor([v], device=device)])  # noqa: E731
        # Per-cell dense blocks: a query gathers one contiguous row per point. Most cells
        # list few edges while junction cells can list dozens: the first ``main_width``
        # entries live in the main block, the rest of the few crowded cells in an overflow
        # block that only their points visit.
        count = (table != e_feat.shape[0] - 1).sum(1)
        occupied = count[:-1].float()
        typical = int(occupied.quantile(0.95).ceil()) if occupied.numel() else 1
        main = max(1, min(table.shape[1], main_width, typical))
        crowded = (count > main).nonzero()[:, 0]
        self.cell_overflow = torch.full((table.shape[0],), -1, dtype=torch.long, device=device)  # by row
        self.cell_overflow[crowded] = torch.arange(crowded.numel(), device=device)
        flags = (pad(self_lane, num_lanes), pad(fl_lane, False), pad(fl_onroute, False), pad(fl_route, False), pad(fl_lanepoly, False))
        self.blocks = [_Block(e_feat, flags, table[:, :main])]
        if crowded.numel():
            self.blocks.append(_Block(e_feat, flags, table[crowded, main:]))

        # polygon edges
        p_keep = pe_valid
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

    def _cells_near_edges(self, feat: torch.Tensor, scene: torch.Tensor, pad_value: int) -> torch.Tensor:
        """Padded [num_cells + 1, W] lists of the edges (rows of ``feat``) whose covered
        region can reach a point of each cell (a superset: exact tests follow)."""
        device = self.device
        n = feat.shape[0]
        if n == 0:
            empty = torch.zeros(self.num_cells + 1, dtype=torch.long, device=device)
            return empty, torch.full((1, 1), pad_value, dtype=torch.long, device=device)
        half = self.cell * math.sqrt(0.5)  # cell centre -> corner
        # Enumerate candidate cells piece by piece (pieces no longer than a cell), so that a
        # long edge (a 4 km shoulder polygon side) visits the cells along it, not its box.
        length = feat[:, _LEN]
        pieces = torch.ceil(length / self.cell).long().clamp_min(1)
        edge = torch.repeat_interleave(torch.arange(n, device=device), pieces)
        k = torch.arange(edge.numel(), device=device) - (torch.cumsum(pieces, 0) - pieces)[edge]
        t0 = (k / pieces[edge]).to(feat.dtype)[:, None]
        t1 = ((k + 1) / pieces[edge]).to(feat.dtype)[:, None]
        start = feat[edge][:, [_AX, _AY]]
        vec = feat[edge][:, [_UX, _UY]] * length[edge, None]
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
        local = key // (n + 1) - self.cell_offset[scene[seg]]
        dims = self.dims[scene[seg]]
        ix, iy = local % dims[:, 0], local // dims[:, 0]
        org = self.origin[scene[seg]]
        centre = torch.stack([ix, iy], -1).to(self.dtype) * self.cell + self.cell / 2 + org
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
        seg = key % (n + 1)
        cell = key // (n + 1)
        # Compressed rows: only cells that list an edge get one (the grid of a long map is
        # mostly empty); the last row is the empty sentinel.
        occupied, per_cell = torch.unique_consecutive(cell, return_counts=True)
        row_of = torch.full((self.num_cells + 1,), occupied.numel(), dtype=torch.long, device=device)
        row_of[occupied] = torch.arange(occupied.numel(), device=device)
        width = max(int(per_cell.max()) if per_cell.numel() else 1, 1)
        start = torch.cumsum(per_cell, 0) - per_cell
        row = row_of[cell]
        rank = torch.arange(cell.numel(), device=device) - start[row]
        table = torch.full((occupied.numel() + 1, width), pad_value, dtype=torch.long, device=device)
        table[row, rank] = seg
        return row_of, table

    def _cell_of(self, points: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        rel = (points - self.origin[scene]) / self.cell
        idx = torch.floor(rel)
        dims = self.dims[scene]
        inside = (idx >= 0).all(-1) & (idx < dims.to(idx.dtype)).all(-1) & torch.isfinite(rel).all(-1)
        idx = torch.where(inside[:, None], idx, torch.zeros_like(idx)).long()
        cell = self.cell_offset[scene] + idx[:, 1] * dims[:, 0] + idx[:, 0]
        centre = self.origin[scene] + (idx.to(self.dtype) + torch.tensor(REF_POINT, dtype=self.dtype, device=self.device)) * self.cell
        return torch.where(inside, cell, torch.full_like(cell, self.num_cells)), centre

    # ------------------------------------------------------------------------------
    def query(self, points: torch.Tensor, scene: torch.Tensor, *, lanes: bool = False, corridors: bool = True) -> PointQuery:
        """Map answers for points [Q, 2] (current rear-axle frame) of scenes ``scene`` [Q].

        ``lanes`` adds the per-lane membership and skips the route relations (``on_route``,
        ``near_route`` stay False); without ``corridors`` only the polygon answers
        (``intersection``, the area part of ``drivable``) are computed."""
        points = points.to(self.dtype)
        cell, cell_ref = self._cell_of(points, scene)  # [Q], [Q, 2]
        # corridors
        q = points.shape[0]
        drivable = torch.zeros(q, dtype=torch.bool, device=self.device)
        on_route = torch.zeros_like(drivable)
        near_route = torch.zeros_like(drivable)
        lane = torch.zeros(q, self.num_lanes + 1, dtype=torch.bool, device=self.device) if lanes else None
        rows = torch.arange(q, device=self.device)
        row = self.cell_row[cell]
        for i, block in enumerate(self.blocks if corridors else ()):
            if i == 0:
                sel, pts, r_cell = rows, points, row
            else:  # overflow entries of crowded cells
                r_cell = self.cell_overflow[row]
                sel = (r_cell >= 0).nonzero()[:, 0]
                if not sel.numel():
                    continue
                pts, r_cell = points[sel], r_cell[sel]
            covered = block.covered(pts, r_cell)  # [q', W]
            drivable[sel] |= (covered & block.is_lane[r_cell]).any(-1)
            if not lanes:  # the corners (lanes=True) need no route relations
                on_route[sel] |= (covered & block.on_route[r_cell]).any(-1)
                near_route[sel] |= (covered & block.route[r_cell]).any(-1)
            else:
                # uint8: scatter reductions on bool tensors are not available on every device
                hit = torch.zeros(sel.numel(), self.num_lanes + 1, dtype=torch.uint8, device=self.device)
                hit.scatter_reduce_(1, block.lane[r_cell], (covered & block.lanepoly[r_cell]).to(torch.uint8), reduce="amax")
                lane[sel] |= hit > 0
        # polygons
        g = self.num_polygons
        if g:
            pe = self.pedge_cells[self.pcell_row[cell]]  # [Q, W2]
            c = cell_ref  # outside the grid: no edges and no polygon, any point will do
            s0, s1 = self.pedge_start[pe], self.pedge_end[pe]  # [Q, W2, 2]
            flip = _crosses(c[:, None, :], points[:, None, :], s0, s1) & self.pedge_real[pe]
            parity = torch.zeros(points.shape[0], g, dtype=torch.long, device=self.device)
            parity.scatter_add_(1, self.pedge_poly[pe], flip.long())
            in_poly = self.cell_in_poly[cell] ^ (parity % 2 == 1)  # [Q, G]
            in_poly &= self.poly_valid[scene]
            drivable = drivable | in_poly.any(-1)
            intersection = (in_poly & self.poly_intersection[scene]).any(-1)
        else:
            intersection = torch.zeros_like(drivable)
        return PointQuery(lane=lane, drivable=drivable, on_route=on_route, near_route=near_route, intersection=intersection)


class _Block:
    """Edge features and flags gathered per row of a cell table ([rows, W])."""

    def __init__(self, e_feat: torch.Tensor, flags: tuple[torch.Tensor, ...], table: torch.Tensor):
        f = e_feat[table]  # [rows, W, 11]
        # Rectangle radius -1 for degenerate (zero-length) edges, so that only their discs count.
        rect_r = torch.where(f[..., _LEN] > 0, f[..., _R], torch.full_like(f[..., _R], -1.0))
        self.feat = torch.stack(
            [f[..., _AX], f[..., _AY], f[..., _UX], f[..., _UY], f[..., _LEN], rect_r, f[..., _R] ** 2, f[..., _PX], f[..., _PY]], -1
        ).contiguous()  # [rows, W, 9]
        self.disc_a = f[..., _DISC_A] > 0
        self.disc_b = f[..., _DISC_B] > 0
        self.wedge = f[..., _WEDGE] > 0
        self.any_round = bool((self.disc_a | self.disc_b | self.wedge).any())
        self.lane, self.is_lane, self.on_route, self.route, self.lanepoly = (g[table] for g in flags)

    def covered(self, points: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
        """[Q, W]: point covered by the corridor part of each listed edge (rectangle, round
        join sector, route end discs)."""
        f = self.feat[row]  # [Q, W, 9]
        rx = points[:, None, 0] - f[..., 0]
        ry = points[:, None, 1] - f[..., 1]
        ux, uy, length = f[..., 2], f[..., 3], f[..., 4]
        along = rx * ux + ry * uy
        covered = (rx * uy - ry * ux).abs() <= f[..., 5]
        covered &= along >= 0
        covered &= along <= length
        if self.any_round:
            r2 = f[..., 6]
            da = rx * rx + ry * ry <= r2
            wedge = self.wedge[row]
            # round join: the disc sector beyond the previous edge and before this one
            covered |= da & (self.disc_a[row] | (wedge & (along <= 0) & (rx * f[..., 7] + ry * f[..., 8] >= 0)))
            disc_b = self.disc_b[row]
            bx = rx - ux * length
            by = ry - uy * length
            covered |= disc_b & (bx * bx + by * by <= r2)
        return covered


def _next_index(valid: torch.Tensor) -> torch.Tensor:
    v = valid.shape[-1]
    idx = torch.arange(v, device=valid.device)
    count = valid.long().sum(-1, keepdim=True)
    nxt = idx + 1
    return torch.where(nxt >= count, torch.zeros_like(nxt), nxt).expand(valid.shape)


def _point_segment_distance(x: torch.Tensor, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    d = q - p
    den = (d * d).sum(-1).clamp_min(1e-24)
    t = (((x - p) * d).sum(-1) / den).clamp(0, 1)
    return torch.linalg.vector_norm(x - (p + t[..., None] * d), dim=-1)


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
