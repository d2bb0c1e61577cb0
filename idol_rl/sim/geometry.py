"""Batched planar geometry for the scorer: oriented boxes, segments, polygons.

All functions broadcast over leading dimensions. "Intersects" includes touching, as
shapely's ``intersects`` does.
"""

from __future__ import annotations

import torch


def box_corners(centre: torch.Tensor, heading: torch.Tensor, length, width) -> torch.Tensor:
    """Corners [..., 4, 2] of boxes in NAVSIM's order: front-left, rear-left, rear-right,
    front-right (so corners 0 and 3 form the front bumper).

    Args:
        centre: [..., 2] box centres; heading: [...]; length, width: floats or [...] (m).
    """
    c, s = torch.cos(heading), torch.sin(heading)
    hl = torch.as_tensor(length, dtype=centre.dtype, device=centre.device) / 2
    hw = torch.as_tensor(width, dtype=centre.dtype, device=centre.device) / 2
    fx, fy = hl * c, hl * s  # half-length along the heading
    lx, ly = -hw * s, hw * c  # half-width to the left
    x, y = centre[..., 0], centre[..., 1]
    xs = torch.stack([x + fx + lx, x - fx + lx, x - fx - lx, x + fx - lx], dim=-1)
    ys = torch.stack([y + fy + ly, y - fy + ly, y - fy - ly, y + fy - ly], dim=-1)
    return torch.stack([xs, ys], dim=-1)


def boxes_intersect(
    c1: torch.Tensor, h1: torch.Tensor, l1, w1, c2: torch.Tensor, h2: torch.Tensor, l2, w2
) -> torch.Tensor:
    """Separating-axis test of two oriented boxes (centre [..., 2], heading [...], length,
    width); True when they overlap or touch."""
    u1 = torch.stack([torch.cos(h1), torch.sin(h1)], dim=-1)
    u2 = torch.stack([torch.cos(h2), torch.sin(h2)], dim=-1)
    return boxes_intersect_u(c1, u1, l1, w1, c2, u2, l2, w2)


def boxes_intersect_u(c1: torch.Tensor, u1: torch.Tensor, l1, w1, c2: torch.Tensor, u2: torch.Tensor, l2, w2) -> torch.Tensor:
    """:func:`boxes_intersect` with unit heading vectors u1, u2 [..., 2] instead of angles."""
    dx, dy = c2[..., 0] - c1[..., 0], c2[..., 1] - c1[..., 1]
    ax, ay, bx, by = u1[..., 0], u1[..., 1], u2[..., 0], u2[..., 1]
    a1, b1 = (torch.as_tensor(v, dtype=dx.dtype, device=dx.device) / 2 for v in (l1, w1))
    a2, b2 = (torch.as_tensor(v, dtype=dx.dtype, device=dx.device) / 2 for v in (l2, w2))
    # |u1.u2|, |u1.v2|, with v = u rotated by +90 deg; |v1.u2| = |u1.v2|, |v1.v2| = |u1.u2|.
    cuu = (ax * bx + ay * by).abs()
    cuv = (ay * bx - ax * by).abs()
    sep = (dx * ax + dy * ay).abs() > a1 + a2 * cuu + b2 * cuv
    sep |= (dy * ax - dx * ay).abs() > b1 + a2 * cuv + b2 * cuu
    sep |= (dx * bx + dy * by).abs() > a2 + a1 * cuu + b1 * cuv
    sep |= (dy * bx - dx * by).abs() > b2 + a1 * cuv + b1 * cuu
    return ~sep


def segment_intersects_box(p: torch.Tensor, q: torch.Tensor, centre: torch.Tensor, heading: torch.Tensor, length, width) -> torch.Tensor:
    """True where segment p-q ([..., 2]) intersects or touches the oriented box."""
    m = (p + q) / 2 - centre
    half = (q - p) / 2
    u = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    v = torch.stack([-u[..., 1], u[..., 0]], dim=-1)
    a = torch.as_tensor(length, dtype=m.dtype, device=m.device) / 2
    b = torch.as_tensor(width, dtype=m.dtype, device=m.device) / 2
    sep = (m * u).sum(-1).abs() > a + (half * u).sum(-1).abs()
    sep |= (m * v).sum(-1).abs() > b + (half * v).sum(-1).abs()
    n = torch.stack([-half[..., 1], half[..., 0]], dim=-1)
    sep |= (m * n).sum(-1).abs() > a * (u * n).sum(-1).abs() + b * (v * n).sum(-1).abs()
    return ~sep


def points_in_polygons(points: torch.Tensor, vertices: torch.Tensor, vertex_valid: torch.Tensor) -> torch.Tensor:
    """Crossing-number test of points against simple polygons.

    Args:
        points: [..., 2]; vertices: [..., V, 2] (broadcast against points[..., None, :]);
        vertex_valid: [..., V] valid prefix (the polygon closes from the last valid vertex
            back to the first).

    Returns:
        [...] True inside (boundary points may go either way, as for shapely).
    """
    nxt_idx = _next_valid_index(vertex_valid)  # [..., V]
    vj = torch.gather(vertices, -2, nxt_idx[..., None].expand_as(vertices))
    vi = vertices
    px, py = points[..., None, 0], points[..., None, 1]
    yi, yj = vi[..., 1], vj[..., 1]
    xi, xj = vi[..., 0], vj[..., 0]
    straddle = (yi > py) != (yj > py)
    denom = torch.where(yj == yi, torch.ones_like(yj), yj - yi)
    x_cross = xi + (py - yi) * (xj - xi) / denom
    hit = straddle & (px < x_cross) & vertex_valid
    return (hit.sum(-1) % 2) == 1


def _next_valid_index(vertex_valid: torch.Tensor) -> torch.Tensor:
    """Index of the next vertex along a valid-prefix polygon (last valid -> 0)."""
    v = vertex_valid.shape[-1]
    idx = torch.arange(v, device=vertex_valid.device)
    count = vertex_valid.long().sum(-1, keepdim=True)  # [..., 1]
    nxt = idx + 1
    return torch.where(nxt >= count, torch.zeros_like(nxt), nxt).expand(vertex_valid.shape)


def polygon_edges(vertices: torch.Tensor, vertex_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Edges of valid-prefix polygons: start [..., V, 2], end [..., V, 2], valid [..., V]."""
    nxt_idx = _next_valid_index(vertex_valid)
    end = torch.gather(vertices, -2, nxt_idx[..., None].expand_as(vertices))
    valid = vertex_valid & (vertex_valid.long().sum(-1, keepdim=True) >= 3)
    return vertices, end, valid


def box_intersects_polygon(
    centre: torch.Tensor, heading: torch.Tensor, length, width, vertices: torch.Tensor, vertex_valid: torch.Tensor
) -> torch.Tensor:
    """True where an oriented box (centre [..., 2], heading [...], length, width) meets a
    simple polygon (vertices [..., V, 2], valid prefix [..., V]); touching counts."""
    # The box is convex: it meets the polygon iff a polygon edge meets the box (this covers
    # a polygon vertex inside the box and crossing edges) or, with no edge meeting it, the
    # box lies wholly inside, which its centre tells.
    start, end, valid = polygon_edges(vertices, vertex_valid)  # [..., V, 2]
    edge_hit = (segment_intersects_box(start, end, centre[..., None, :], heading[..., None], length, width) & valid).any(-1)
    inside = points_in_polygons(centre, vertices, vertex_valid)
    return edge_hit | inside


def angle_to(origin: torch.Tensor, heading: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Unsigned angle (rad, in [0, pi]) between the heading direction at ``origin`` and the
    vector origin -> target (nuPlan's ``get_agent_relative_angle``)."""
    d = target - origin
    norm = torch.linalg.vector_norm(d, dim=-1).clamp_min(1e-12)
    dot = (torch.cos(heading) * d[..., 0] + torch.sin(heading) * d[..., 1]) / norm
    return torch.arccos(dot.clamp(-1.0, 1.0))
