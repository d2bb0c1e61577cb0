"""NAVSIM v2's reactive IDM traffic transcribed with shapely, one scene and one ego
trajectory at a time (tests only; never imports ``idol_rl.sim``).

Follows navsim_idm_agents_builder.py (snapping, acceptance in track order),
navsim_idm_agent_manager.py (sequential propagation, occupancy map of the ego box and the
agents' geometries, nearest entry on the path to go) and nuPlan's IDMAgent / IDMPolicy
(forward Euler, projected footprints), with polygons and polygon distances as NAVSIM has
them. Lanes are the scene's lane segments, one per lane (the hand-built scenes' layout); a
lane whose last point lies beyond the map crop is continued straight by ``crop_extension``.
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

EGO_L, EGO_W = 5.176, 2.297
CURRENT = 15


def _box(x, y, h, length, width) -> Polygon:
    c, s = math.cos(h), math.sin(h)
    pts = [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2))]
    return Polygon(pts)


class _Path:
    """nuPlan's InterpolatedPath over a polyline: progress -> (x, y, heading)."""

    def __init__(self, pts: np.ndarray):
        d = np.diff(pts, axis=0)
        keep = np.concatenate([[True], np.linalg.norm(d, axis=1) > 1e-9])
        self.pts = pts[keep]
        seg = np.diff(self.pts, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        h = np.arctan2(seg[:, 1], seg[:, 0])
        self.h = np.unwrap(np.concatenate([h, h[-1:]]))  # a waypoint's heading: its outgoing edge
        self.line = LineString(self.pts)

    @property
    def end(self) -> float:
        return float(self.s[-1])

    def clamp(self, p: float) -> float:
        return max(0.0, min(p, self.end))

    def state(self, p: float):
        p = self.clamp(p)
        return float(np.interp(p, self.s, self.pts[:, 0])), float(np.interp(p, self.s, self.pts[:, 1])), float(np.interp(p, self.s, self.h))

    def trim(self, a: float, b: float) -> LineString:
        inner = [tuple(q) for q, s in zip(self.pts, self.s, strict=True) if a < s < b]
        return LineString([self.state(a)[:2], *inner, self.state(b)[:2]])

    def to_go(self, p: float) -> LineString:
        inner = [tuple(q) for q, s in zip(self.pts, self.s, strict=True) if s > p]
        if not inner:
            return LineString(self.pts[-2:])
        return LineString([self.state(p)[:2], *inner])


def reactive_reference(scene, ego_states: np.ndarray, *, radius=100.0, snap=3.0, s0=1.0, headway=1.5, a_max=1.0, b_max=2.0,
                       target=10.0, crop=(60.0, 200.0, 100.0), crop_extension=1000.0):
    """Agent poses [M, 41, 3] (NaN where an object is no IDM agent at that step) of one scene
    (TensorDict []) against one simulated ego trajectory ego_states [41, >= 4] (rear axle x,
    y, heading, vx)."""
    mp = scene["world", "map"]
    lanes = []
    ids = mp["lane_id"][mp["lane_valid"]].tolist()
    assert len(ids) == len(set(ids)), "the reference takes one segment per lane"
    for i in np.flatnonzero(mp["lane_valid"].numpy()):
        pts = mp["lane_centerline"][i][mp["lane_point_valid"][i]].double().numpy()
        last, before = pts[-1], pts[-2]
        if last[0] <= -crop[0] or last[0] >= crop[1] or abs(last[1]) >= crop[2]:
            u = (last - before) / np.linalg.norm(last - before)
            pts = np.concatenate([pts, (last + crop_extension * u)[None]])
        w = float(mp["lane_width"][i])
        exported = LineString(mp["lane_centerline"][i][mp["lane_point_valid"][i]].double().numpy())
        lanes.append(dict(path=_Path(pts), kind=int(mp["lane_kind"][i]), limit=float(mp["lane_speed_limit"][i]),
                          area=exported.buffer(w / 2, cap_style="flat")))
    inter = [Polygon(mp["area_polygon"][g][mp["area_vertex_valid"][g]].double().numpy())
             for g in range(mp["area_kind"].shape[0]) if bool(mp["area_valid"][g]) and int(mp["area_kind"][g]) in (0, 1)]
    obj = scene["world", "objects"]
    m = obj["pose"].shape[0]
    ego0 = scene["world", "ego", "pose"][CURRENT].double().numpy()
    occupancy0 = [_box(ego0[0] + 1.461 * math.cos(ego0[2]), ego0[1] + 1.461 * math.sin(ego0[2]), ego0[2], EGO_L, EGO_W)]
    agents = {}
    for i in range(m):
        if int(obj["class"][i]) != 0 or not bool(obj["valid"][i, CURRENT]):
            continue
        x, y, h = obj["pose"][i, CURRENT].double().tolist()
        length, width = float(obj["size"][i, 0]), float(obj["size"][i, 1])
        pt = Point(x, y)
        cands = [ln for ln in lanes if ln["kind"] == 0 and ln["area"].contains(pt)]
        if not cands and any(p.contains(pt) for p in inter):
            cands = [ln for ln in lanes if ln["kind"] == 1 and ln["area"].contains(pt)]
        if not cands:
            continue

        def heading_diff(ln, x=x, y=y, h=h):
            hp = ln["path"].state(ln["path"].line.project(Point(x, y)))[2]
            return abs((hp - h + math.pi) % (2 * math.pi) - math.pi)

        lane = min(cands, key=heading_diff)
        prog = lane["path"].line.project(pt)
        sx, sy, sh = lane["path"].state(prog)
        if math.hypot(sx - x, sy - y) > snap:
            continue
        box = _box(sx, sy, sh, length, width)
        if any(box.intersects(g) for g in occupancy0):
            continue
        occupancy0.append(box)
        v = float(np.hypot(*obj["velocity"][i, CURRENT].double().tolist()))
        agents[i] = dict(path=lane["path"], p=prog, v=v, L=length, W=width, v0=lane["limit"] if lane["limit"] > 0 else target, geom=box)
    out = np.full((m, 41, 3), np.nan)
    for i, ag in agents.items():
        out[i, 0] = ag["path"].state(ag["p"])
    for k in range(1, 41):
        ex, ey, eh, evx = (float(v) for v in ego_states[k - 1, :4])
        ego_box = _box(ex, ey, eh, EGO_L, EGO_W)  # NAVSIM: CarFootprint(center=rear axle)
        for i in [i for i, ag in agents.items() if math.hypot(*(np.array(ag["path"].state(ag["p"])[:2]) - (ex, ey))) > radius]:
            del agents[i]
        for i, ag in agents.items():
            path, p = ag["path"], ag["p"]
            pb = path.clamp(p)
            corridor = path.to_go(pb).buffer(ag["W"] / 2, cap_style="flat")
            heading = path.state(pb)[2]
            others = [("ego", ego_box, evx, eh)] + [(j, o["geom"], o["v"], o["path"].state(o["p"])[2]) for j, o in agents.items() if j != i]
            hits = [o for o in others if o[1].intersects(corridor)]
            if hits:
                dist = [ag["geom"].distance(o[1]) for o in hits]
                j = int(np.argmin(dist))
                rel, l_rear = dist[j], 0.0
                v_lead = hits[j][2] * math.cos(hits[j][3] - heading)
            else:
                rel, l_rear, v_lead = path.end - p, ag["L"] / 2, 0.0
            v = ag["v"]
            s_alpha = max(rel - l_rear, s0)
            s_star = s0 + v * headway + v * (v - v_lead) / (2 * math.sqrt(a_max * b_max))
            acc = a_max * (1 - (v / ag["v0"]) ** 4 - (s_star / s_alpha) ** 2)
            ag["p"] = p + 0.1 * v
            ag["v"] = max(v + 0.1 * min(max(acc, -b_max), a_max), 0.0)
            pb = path.clamp(ag["p"])
            x, y, h = path.state(pb)
            start, end = path.clamp(ag["p"] - ag["L"] / 2), path.clamp(ag["p"] + ag["L"] / 2 + ag["v"] * headway)
            ag["geom"] = unary_union([path.trim(start, end).buffer(ag["W"] / 2, cap_style="flat"), _box(x, y, h, ag["L"], ag["W"])])
        for i, ag in agents.items():
            out[i, k] = ag["path"].state(ag["p"])
    return out
