"""highway-env's ``Road`` with the two quadratic loops of dense traffic made cheap, exactly.

Profiling a dense highway scene (about 40 vehicles) showed 40% of the time in
``Road.neighbour_vehicles`` (each query projects every entity onto up to three lanes) and
15% in ``Road.step``'s pairwise collision check. Both shortcuts below return what the
originals return, bit for bit (``tests/worlds`` compares generated scenes):

- While ``Road.act()`` runs, no entity moves (vehicles only choose actions), so the
  projection of an entity onto a lane is computed once per step and reused by every
  neighbour query of that step. Outside ``act()`` nothing is cached.
- ``RoadObject._is_colliding`` starts with a spherical pre-check (centre distance against
  half the diagonals plus the distance travelled in ``dt``) and returns "no contact" when it
  fails. ``step()`` evaluates that pre-check for all pairs at once (with a 1 nm margin) and
  calls ``handle_collisions``, which repeats it exactly, only for the pairs that pass, in the
  original order.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.objects import Landmark


class FastRoad(Road):
    """A ``Road`` whose neighbour search and collision check scale to dense traffic."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._projections: dict | None = None  # (lane id, entity id) -> (s, on lane); only inside act()
        self._search_lanes: dict = {}  # lane index -> [(lane, offset)]; the network never changes

    # -- neighbour search ----------------------------------------------------------------
    def act(self) -> None:
        self._projections = {}
        try:
            super().act()
        finally:
            self._projections = None

    def _project(self, lane, entity) -> tuple[float, bool]:
        key = (id(lane), id(entity))
        hit = self._projections.get(key)
        if hit is None:
            s, lat = lane.local_coordinates(entity.position)
            hit = self._projections[key] = (s, lane.on_lane(entity.position, s, lat, margin=1))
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
        if self._projections is None:  # positions may move between calls: no cache
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        searched = self._lanes_searched(lane_index)
        s = self._project(searched[0][0], vehicle)[0]
        front = rear = None  # (s, entity): the nearest ahead (ties: the later one), behind (ties: the first)
        for other in self.vehicles + self.objects:
            if other is vehicle or isinstance(other, Landmark):
                continue
            for lane, offset in searched:
                s_other, on_lane = self._project(lane, other)
                if not on_lane:
                    continue
                s_other += offset
                if s <= s_other and (front is None or s_other <= front[0]):
                    front = (s_other, other)
                if s_other < s and (rear is None or s_other > rear[0]):
                    rear = (s_other, other)
                break
        return (front[1] if front else None), (rear[1] if rear else None)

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
