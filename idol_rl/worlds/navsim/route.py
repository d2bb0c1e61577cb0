"""The route centreline from the route's roadblocks, as PDM-Closed builds its centreline.

NAVSIM's PDM-Closed (pdm_planner ``_get_discrete_centerline``) starts on the route lane the
ego is on and follows lane successors through the route's roadblocks, concatenating their
baseline paths. Here the lanes and connectors of the route's roadblocks are chained by
geometry: a successor is a route lane whose baseline starts within ``JOIN_M`` of the current
one's end, in the same direction (nuPlan's lanes and connectors meet end to start; the
highway world's lanes overlap their successor by one 0.5 m point). The start lane is
PDM-Closed's ``_get_starting_lane`` (abstract_pdm_planner.py): among the route lanes whose
polygon (here: corridor) holds the ego's rear axle, the one whose heading is nearest the
ego's; when none holds it, the route lane nearest the ego (NAVSIM: nearest to the ego's
footprint; here: its corridor nearest the ego's centre). Lanes
before it are chained the same way backwards, so the centreline starts ``route_behind``
metres behind the ego as the scene contract asks.

Where this differs from the highway world's route: that route starts on the lane the ego
left in its last lane change (its past) and follows highway-env's route plan to 290 m ahead;
this one starts on the lane the ego's rear axle is in now (NAVSIM's choice: mid lane change,
the lane it is leaving may win) and ends where the map's
route lanes end (an exported map holds the highway scene's 200 m crop).
"""

from __future__ import annotations

import numpy as np

from idol_rl.data.keys import EGO_REAR_AXLE_TO_CENTER

JOIN_M = 1.0  # a successor starts within this distance of a lane's end (m)
MIN_COS = 0.5  # and turns by less than 60 degrees there


def _direction(pts: np.ndarray, end: bool) -> np.ndarray:
    d = pts[-1] - pts[-2] if end else pts[1] - pts[0]
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _distance_to(pts: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """Distance from ``p`` to the polyline ``pts`` and the unit direction of its nearest edge."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    i = int(np.argmin(d))
    return float(d[i]), ab[i] / max(float(np.linalg.norm(ab[i])), 1e-9)


def chain(lines: list[np.ndarray], widths: list[float], ahead_m: float, behind_m: float
          ) -> tuple[np.ndarray, np.ndarray] | None:
    """Chain the route lanes ``lines`` (each [N, 2], current rear-axle frame, in driving
    order; corridor ``widths``) into one polyline through the ego (rear axle at the origin,
    heading 0). Returns the points [R', 2] and the index of the line each point came from,
    or None when no route lane's corridor comes within 10 m of the ego's centre."""
    keep = [i for i, p in enumerate(lines) if len(p) >= 2]
    lines, widths = [lines[i] for i in keep], [widths[i] for i in keep]
    if not lines:
        return None
    centre = np.array([EGO_REAR_AXLE_TO_CENTER, 0.0])
    holding, near = [], []
    for i, pts in enumerate(lines):
        d, u = _distance_to(pts, np.zeros(2))  # the rear axle
        if d <= widths[i] / 2:
            holding.append((abs(float(np.arctan2(u[1], u[0]))), i))  # heading error to the ego's (0)
        gap = _distance_to(pts, centre)[0] - widths[i] / 2
        if gap < 10.0:
            near.append((gap, i))
    if not holding and not near:
        return None
    start = min(holding)[1] if holding else min(near)[1]
    used = {start}
    pts, owner = lines[start], np.full(len(lines[start]), start)

    def step(forward: bool) -> bool:
        nonlocal pts, owner
        end = pts[-1] if forward else pts[0]
        u = _direction(pts, forward)
        best = None
        for i, cand in enumerate(lines):
            if i in used:
                continue
            tip = cand[0] if forward else cand[-1]
            gap = float(np.linalg.norm(tip - end))
            if gap < JOIN_M and float(np.dot(_direction(cand, not forward), u)) > MIN_COS and (best is None or gap < best[0]):
                best = (gap, i)
        if best is None:
            return False
        i = best[1]
        used.add(i)
        cand = lines[i]
        along = (cand - end) @ u
        if forward:
            keep = cand[along > 1e-3]
            pts, owner = np.concatenate([pts, keep]), np.concatenate([owner, np.full(len(keep), i)])
        else:
            keep = cand[along < -1e-3]
            pts, owner = np.concatenate([keep, pts]), np.concatenate([np.full(len(keep), i), owner])
        return len(keep) > 0

    def arc_ahead() -> tuple[float, float]:
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        here = int(np.argmin(np.linalg.norm(pts, axis=1)))
        return float(arc[-1] - arc[here]), float(arc[here])

    while arc_ahead()[0] < ahead_m and len(used) < len(lines) and step(True):
        pass
    while arc_ahead()[1] < behind_m and len(used) < len(lines) and step(False):
        pass
    return pts, owner


def route_arrays(lines: list[np.ndarray], widths: list[float], limits: list[float], *, points: int, behind: float,
                 spacing: float) -> dict[str, np.ndarray] | None:
    """The contract's ``world.route`` entries (centerline [R, 2], valid [R], speed_limit [R])
    of the chained route, starting ``behind`` m before the ego's nearest point (as the highway
    world crops its route); None when :func:`chain` finds no route lane at the ego."""
    found = chain(lines, widths, ahead_m=points * spacing, behind_m=behind)
    if found is None:
        return None
    pts, owner = found
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    here = int(np.argmin(np.linalg.norm(pts, axis=1)))
    first = int(np.searchsorted(arc, arc[here] - behind))
    pts, owner = pts[first:first + points], owner[first:first + points]
    out = {"centerline": np.zeros((points, 2)), "valid": np.zeros(points, bool), "speed_limit": np.zeros(points)}
    out["centerline"][: len(pts)] = pts
    out["valid"][: len(pts)] = True
    out["speed_limit"][: len(pts)] = np.asarray(limits, np.float64)[owner]
    return out
