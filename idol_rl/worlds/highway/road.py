"""highway-env's ``Road`` with the quadratic loops of dense traffic made cheap, exactly.

Profiling scene generation (2026-12-17, 12 scenes of every family) put two thirds of the
time in highway-env's IDM / MOBIL drivers: a third in ``Road.neighbour_vehicles`` (each
query projects every entity onto up to three lanes), a fifth in
``RoadNetwork.get_closest_lane_index`` (every vehicle, every step, against every lane) and
15% in ``Road.step``'s pairwise collision check. The shortcuts below return what the
originals return, bit for bit (``tests/worlds/test_road.py`` generates scenes of every family
with highway-env's own ``Road`` and with this one and compares them):

- While ``Road.act()`` runs, no entity moves (vehicles only choose actions), so the
  projection of every entity onto a lane is computed once per step, for all entities at
  once, and reused by every neighbour query of that step. Outside ``act()`` nothing is
  cached.
- Straight lanes are projected in numpy with the elementwise form of ``np.dot`` (for two
  components, ``a0 * b0 + a1 * b1`` is the value ``np.dot`` gives, rounding included;
  a matrix product is not); other lanes go through their own ``local_coordinates``.
- ``get_closest_lane_index`` evaluates ``distance_with_heading`` of every straight lane at
  once in the network's iteration order, so ``argmin`` picks the same first minimum.
- ``RoadObject._is_colliding`` starts with a spherical pre-check (centre distance against
  half the diagonals plus the distance travelled in ``dt``) and returns "no contact" when it
  fails. ``step()`` evaluates that pre-check for all pairs at once (with a 1 nm margin) and
  calls ``handle_collisions``, which repeats it exactly, only for the pairs that pass, in the
  original order.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.objects import Landmark


def _coordinates(kind: str, a: dict, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``local_coordinates`` of positions [N, 2] on lanes of one kind at once, bit for bit:
    a holds each lane's fields as arrays broadcasting against [N] (straight: start,
    direction, direction_lateral; circular: center, radius, start_phase, direction).
    Returns (s, lateral), each broadcast to the lanes' shape by [N]."""
    if kind == "straight":
        dx, dy = pos[..., 0] - a["start"][..., 0], pos[..., 1] - a["start"][..., 1]
        u, v = a["direction"], a["direction_lateral"]
        return dx * u[..., 0] + dy * u[..., 1], dx * v[..., 0] + dy * v[..., 1]
    dx, dy = pos[..., 0] - a["center"][..., 0], pos[..., 1] - a["center"][..., 1]
    phase = a["start_phase"]
    phi = phase + wrap_to_pi(np.arctan2(dy, dx) - phase)
    r = np.sqrt(dx * dx + dy * dy)  # np.linalg.norm of a 2-vector, rounding included
    return a["direction"] * (phi - phase) * a["radius"], a["direction"] * (a["radius"] - r)


def _heading_at(kind: str, a: dict, s: np.ndarray) -> np.ndarray:
    """``lane.heading_at(s)`` for lanes of one kind at once."""
    if kind == "straight":
        return a["heading"]
    return a["direction"] * s / a["radius"] + a["start_phase"] + np.pi / 2 * a["direction"]


#: the lane classes computed in numpy (exact type: a subclass may change the geometry), and the fields each reads
_KINDS = {StraightLane: ("straight", ("start", "direction", "direction_lateral", "heading", "length", "width")),
          CircularLane: ("circular", ("center", "radius", "start_phase", "direction", "length", "width"))}


def _fields(lanes: list, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named fields of lanes of one kind as float arrays, lanes along the first axis."""
    return {name: np.array([getattr(lane, name) for lane in lanes], dtype=float) for name in names}


class FastRoadNetwork(RoadNetwork):
    """A ``RoadNetwork`` whose closest-lane query scores the straight and circular lanes in
    numpy, all at once."""

    _table: tuple | None = None  # (lane indexes in iteration order, [(kind, rows, fields)], [(row, other lane)])

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        self._table = None
        super().add_lane(_from, _to, lane)

    def _lane_table(self) -> tuple:
        if self._table is None:
            indexes = [(a, b, i) for a, to in self.graph.items() for b, lanes in to.items() for i in range(len(lanes))]
            lanes = [self.graph[a][b][i] for a, b, i in indexes]
            groups = []
            for cls, (kind, names) in _KINDS.items():
                rows = [j for j, lane in enumerate(lanes) if type(lane) is cls]
                if rows:
                    groups.append((kind, np.array(rows), _fields([lanes[j] for j in rows], names)))
            others = [(j, lane) for j, lane in enumerate(lanes) if type(lane) not in _KINDS]
            self._table = (indexes, groups, others)
        return self._table

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None):
        """RoadNetwork.get_closest_lane_index: the first lane of least
        ``distance_with_heading`` (heading weight 1) in the graph's order."""
        indexes, groups, others = self._lane_table()
        distances = np.empty(len(indexes))
        pos = np.asarray(position, dtype=float)
        for kind, rows, a in groups:
            s, r = _coordinates(kind, a, pos)
            d = np.abs(r) + np.maximum(s - a["length"], 0.0) + np.maximum(0 - s, 0.0)
            if heading is not None:
                d = d + np.abs(wrap_to_pi(heading - _heading_at(kind, a, s)))
            distances[rows] = d
        for j, lane in others:
            distances[j] = lane.distance_with_heading(position, heading)
        return indexes[int(np.argmin(distances))]


class FastRoad(Road):
    """A ``Road`` whose neighbour search, closest-lane query and collision check scale to
    dense traffic. Its network becomes a :class:`FastRoadNetwork` (same lanes, same
    answers)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if type(self.network) is RoadNetwork:
            self.network.__class__ = FastRoadNetwork
        self._step: dict | None = None  # only inside act(): the entities, their positions, lane projections and placements
        self._search_lanes: dict = {}  # lane index -> [(lane, offset)]; the network never changes
        self._lane_fields: dict = {}  # id(lane) -> its geometry as numpy fields (:data:`_KINDS`)

    # -- neighbour search ----------------------------------------------------------------
    def act(self) -> None:
        entities = [e for e in self.vehicles + self.objects if not isinstance(e, Landmark)]
        self._step = {"entities": entities, "row": {id(e): i for i, e in enumerate(entities)},
                      "pos": np.array([e.position for e in entities], dtype=float).reshape(-1, 2), "lanes": {}, "placed": {}}
        try:
            super().act()
        finally:
            self._step = None

    def _projection(self, lane) -> tuple[np.ndarray, np.ndarray]:
        """(s [N], on lane with a 1 m margin [N]) of every entity of this step."""
        hit = self._step["lanes"].get(id(lane))
        if hit is None:
            kind = _KINDS.get(type(lane))
            if kind is not None:  # AbstractLane.on_lane with margin 1 (width_at is the constant width)
                a = self._lane_fields.get(id(lane))
                if a is None:  # a lane's geometry never changes: read its fields once
                    a = self._lane_fields[id(lane)] = {name: v[0] for name, v in _fields([lane], kind[1]).items()}
                s, lat = _coordinates(kind[0], a, self._step["pos"])
                on = (np.abs(lat) <= a["width"] / 2 + 1) & (-lane.VEHICLE_LENGTH <= s) & (s < a["length"] + lane.VEHICLE_LENGTH)
            else:
                coords = [lane.local_coordinates(e.position) for e in self._step["entities"]]
                s = np.array([c[0] for c in coords], dtype=float)
                on = np.array([lane.on_lane(e.position, c[0], c[1], margin=1)
                               for e, c in zip(self._step["entities"], coords, strict=True)], dtype=bool)
            hit = self._step["lanes"][id(lane)] = (s, on)
        return hit

    def _lanes_searched(self, lane_index) -> list:
        """The lane and, as highway-env's connected-lane search does, the lanes that follow
        and precede it (same lane id where it exists, else the first), with the offsets that
        put their longitudinal coordinates in this lane's frame."""
        found = self._search_lanes.get(lane_index)
        if found is None:
            lane = self.network.get_lane(lane_index)
            found = [(lane, 0.0)]
            if self.neighbour_vehicles_connected_lanes:
                start, end, idx = lane_index
                for successors in self.network.graph.get(end, {}).values():
                    if successors:
                        found.append((successors[idx] if idx < len(successors) else successors[0], lane.length))
                for branches in self.network.graph.values():
                    predecessors = branches.get(start)
                    if predecessors:
                        before = predecessors[idx] if idx < len(predecessors) else predecessors[0]
                        found.append((before, -before.length))
            self._search_lanes[lane_index] = found
        return found

    def neighbour_vehicles(self, vehicle, lane_index=None):
        step = self._step
        if step is None or id(vehicle) not in step["row"]:  # positions may move between calls: no cache
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        me = step["row"][id(vehicle)]
        s_own, s_other, seen = self._placed(lane_index)
        s = s_own[me]
        seen = seen.copy()
        seen[me] = False  # not its own neighbour
        front = rear = None
        ahead = np.where(seen & (s <= s_other), s_other, np.inf)
        nearest = ahead.min()
        if nearest < np.inf:  # the nearest ahead; ties: the later entity (highway-env's loop keeps updating on <=)
            front = step["entities"][len(ahead) - 1 - int(np.argmax(ahead[::-1] == nearest))]
        behind = np.where(seen & (s_other < s), s_other, -np.inf)
        nearest = behind.max()
        if nearest > -np.inf:  # the nearest behind; ties: the first
            rear = step["entities"][int(np.argmax(behind == nearest))]
        return front, rear

    def _placed(self, lane_index) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where this step's entities stand for a neighbour query on a lane: (s on the lane
        itself [N], s on the first searched lane that holds the entity, in the lane's frame
        [N], whether one holds it [N]); shared by every query of the step on that lane."""
        hit = self._step["placed"].get(lane_index)
        if hit is None:
            searched = self._lanes_searched(lane_index)
            projections = [self._projection(lane) for lane, _ in searched]
            on = np.stack([p[1] for p in projections])  # [L, N]
            first = on.argmax(axis=0)  # each entity is placed on the first searched lane that holds it
            offsets = np.array([offset for _, offset in searched], dtype=float)
            s_other = np.stack([p[0] for p in projections])[first, np.arange(on.shape[1])] + offsets[first]
            hit = self._step["placed"][lane_index] = (projections[0][0], s_other, on.any(axis=0))
        return hit

    # -- collisions ------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        entities = self.vehicles + self.objects
        n = len(self.vehicles)
        if not n:
            return
        pos = np.array([e.position for e in entities], dtype=float).reshape(-1, 2)
        diag = np.array([e.diagonal for e in entities], dtype=float)
        reach = np.array([v.speed * dt for v in self.vehicles], dtype=float)
        # The same expression as RoadObject._is_colliding's pre-check, for every (vehicle,
        # entity) pair at once; the pairs that fail it are exactly those it returns on.
        dist = np.linalg.norm(pos[None, :, :] - pos[:n, None, :], axis=-1)  # [n, n + objects]
        # A hair of margin: a pair the vectorised norm puts a rounding error beyond the
        # bound is still handed over, and handle_collisions repeats the exact pre-check.
        near = dist <= (diag[:n, None] + diag[None, :]) / 2 + reach[:, None] + 1e-9
        for i, j in zip(*np.nonzero(near), strict=True):
            if j > i:  # vehicle pairs once (i < j), then every object, as Road.step orders them
                self.vehicles[i].handle_collisions(entities[j], dt)
