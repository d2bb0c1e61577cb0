"""Agents of the embedded world: signal-, yield- and curve-aware IDM/MOBIL drivers on
highway-env, crossing pedestrians, and static objects.

highway-env's ``IDMVehicle`` does car following (IDM) and lane changes (MOBIL) and follows
a route through the road graph. What it lacks for NAVSIM-like scenes is added here, as
constraints on the IDM acceleration: stopping at red / amber signals, yielding at
roundabout entries, slowing before curves, never reversing. Pedestrians and static objects
are highway-env ``RoadObject``s so that IDM treats anything standing on a lane as a leader.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import RoadObject

from idol_rl.data.keys import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH, ObjectClass
from idol_rl.worlds.highway.roads import RoadLayout, Signal, max_curvature

GREEN, AMBER, RED = 0, 1, 2

#: The stop line lies this far before the junction; the crosswalk lies between the two.
STOP_LINE_SETBACK = 4.0


@dataclass
class SignalPlan:
    """Fixed-time signal plan: each approach gets its own green in turn (no conflicting
    movements), then a pedestrian scramble during which every approach is red."""

    num_phases: int
    green: float = 9.0
    amber: float = 3.0
    all_red: float = 1.5
    scramble: float = 7.0
    offset: float = 0.0

    @property
    def cycle(self) -> float:
        return self.num_phases * (self.green + self.amber + self.all_red) + self.scramble

    def state(self, phase: int, t: float) -> int:
        """GREEN, AMBER or RED for the approach whose green phase is ``phase`` at time t [s]."""
        tau = (t + self.offset) % self.cycle
        start = phase * (self.green + self.amber + self.all_red)
        if start <= tau < start + self.green:
            return GREEN
        if start + self.green <= tau < start + self.green + self.amber:
            return AMBER
        return RED

    def walk(self, t: float) -> bool:
        """Pedestrians may start crossing (the first part of the scramble)."""
        tau = (t + self.offset) % self.cycle
        start = self.num_phases * (self.green + self.amber + self.all_red)
        return start + 0.5 <= tau < start + 1.5


class World:
    """Shared state the drivers read: clock, signals, roundabout yields."""

    def __init__(self, layout: RoadLayout, plan: SignalPlan | None):
        self.layout = layout
        self.plan = plan
        self.time = 0.0
        self.signal_of: dict[tuple, Signal] = {s.approach: s for s in layout.signals}
        self.yield_of: dict[tuple, list[tuple]] = {lane: ring for lane, ring in layout.yields}

    def signal_state(self, signal: Signal) -> int:
        return GREEN if self.plan is None else self.plan.state(signal.phase, self.time)


def idm_stop_acceleration(v: float, v0: float, gap: float, a_max: float = 3.0, b: float = 5.0,
                          s0: float = 2.0, t_gap: float = 1.5, delta: float = 4.0) -> float:
    """IDM acceleration towards a stopped virtual leader at ``gap`` metres (bumper to line)."""
    if gap <= 0.1:
        return -8.0
    s_star = s0 + v * t_gap + v * v / (2.0 * math.sqrt(a_max * b))
    return a_max * (1.0 - (max(v, 0.0) / max(v0, 0.1)) ** delta - (s_star / gap) ** 2)


class Driver(IDMVehicle):
    """highway-env IDM + MOBIL driver that obeys signals, yields at roundabouts and slows
    before curves. ``world`` is set by the scene builder."""

    # IDM / MOBIL parameters pinned here: highway-env environments overwrite IDMVehicle's
    # class attributes when they build their own traffic, which would leak across scenes.
    ACC_MAX = 6.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    TIME_WANTED = 1.5
    DELTA = 4.0
    POLITENESS = 0.0
    LANE_CHANGE_MIN_ACC_GAIN = 0.2
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
    LANE_CHANGE_DELAY = 1.0

    world: World | None = None
    object_class = ObjectClass.VEHICLE
    height = 1.6
    #: lateral deceleration used to anticipate the speed limit of the lanes ahead [m/s^2]
    ANTICIPATION_DECEL = 2.0

    def __init__(self, *args, length: float | None = None, width: float | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        if length is not None:
            self.LENGTH = length
        if width is not None:
            self.WIDTH = width
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))
        self.DISTANCE_WANTED = 4.0 + self.LENGTH
        self.committed: set[tuple] = set()

    # -- helpers ----------------------------------------------------------------------
    def _front_distance_to_end(self) -> float:
        lane = self.road.network.get_lane(self.lane_index)
        s, _ = lane.local_coordinates(self.position)
        return lane.length - s - self.LENGTH / 2

    def _next_lanes(self, horizon: float):
        """Lanes ahead along the route and the distance to their start [m]."""
        out = []
        index = self.lane_index
        lane = self.road.network.get_lane(index)
        dist = lane.length - lane.local_coordinates(self.position)[0]
        route = list(self.route or [])
        for _ in range(3):
            if dist > horizon:
                break
            try:
                nxt = self.road.network.next_lane(index, route=route, position=self.position,
                                                  np_random=self.road.np_random)
            except (KeyError, IndexError, ValueError):
                break
            if nxt == index or nxt is None:
                break
            out.append((nxt, dist))
            index = nxt
            dist += self.road.network.get_lane(index).length
        return out

    def _constraints(self, acc: float) -> float:
        v = max(self.speed, 0.0)
        world = self.world
        lane = self.road.network.get_lane(self.lane_index)
        v0 = min(self.target_speed, lane.speed_limit or self.target_speed)
        # curves ahead: decelerate so as to enter each lane below its speed limit
        for index, dist in self._next_lanes(horizon=v * v / (2 * self.ANTICIPATION_DECEL) + 10.0):
            limit = self.road.network.get_lane(index).speed_limit
            if limit is not None and v > limit:
                gap = max(dist - self.LENGTH / 2, 0.5)
                acc = min(acc, (limit * limit - v * v) / (2.0 * gap))
        if world is None:
            return acc
        # signals: stop at the stop line of a signalised approach unless committed
        signal = world.signal_of.get(self.lane_index)
        if signal is not None:
            state = world.signal_state(signal)
            d = self._front_distance_to_end() - STOP_LINE_SETBACK
            key = (signal.approach, int(world.time // world.plan.cycle) if world.plan else 0)
            if state == GREEN:
                self.committed.discard(key)
            elif d > -0.5 and key not in self.committed:
                if state == AMBER and v * v / (2 * max(d, 0.1)) > 3.5:
                    self.committed.add(key)  # too close to stop comfortably: clear the junction
                else:
                    acc = min(acc, idm_stop_acceleration(v, v0, d - 1.0))
        # roundabout entries: yield to ring traffic that reaches the merge point within 3.5 s
        ring = world.yield_of.get(self.lane_index)
        if ring is not None:
            d = self._front_distance_to_end()
            if d < 25.0 and self._ring_busy(ring, d):
                acc = min(acc, idm_stop_acceleration(v, v0, d - 1.0))
        return acc

    def _ring_busy(self, ring: list[tuple], my_dist: float) -> bool:
        my_time = max(my_dist, 0.0) / max(self.speed, 1.0)
        for other in self.road.vehicles:
            if other is self or other.lane_index not in ring:
                continue
            lane = self.road.network.get_lane(other.lane_index)
            dist = lane.length - lane.local_coordinates(other.position)[0]
            t_other = dist / max(other.speed, 0.5)
            if -1.0 < t_other < my_time + 3.5 and dist < 40.0:
                return True
        return False

    # -- highway-env hooks -------------------------------------------------------------
    def change_lane_policy(self) -> None:
        """MOBIL, but no new lane change in a tight curve or just before one (radius < 80 m):
        tracking lags there and the car would swing wide over the outer edge."""
        if self.lane_index == self.target_lane_index:
            ahead = [self.lane_index] + [i for i, _ in self._next_lanes(horizon=max(self.speed, 0.0) * 3.0)]
            if any(max_curvature(self.road.network.get_lane(i)) > 1 / 80.0 for i in ahead):
                return
        super().change_lane_policy()

    def act(self, action=None):
        if self.crashed:
            return
        super().act(action)
        acc = self._constraints(float(self.action["acceleration"]))
        # never reverse: a stopped car stays stopped
        if self.speed + acc * 0.1 < 0.0:
            acc = -self.speed / 0.1
        self.action["acceleration"] = float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))

    def step(self, dt: float):
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


class ExpertDriver(Driver):
    """The ego: a Driver with nuPlan's Pacifica footprint; its log is the human trajectory.

    In closed loop the ego executes a plan instead: ``replay`` holds the states a tracker
    produced (world frame: rear-axle x, y, heading, speed, one per 0.1 s step); while it is
    not empty the ego takes them one by one and the traffic reacts to where it is.
    """

    replay = None

    height = 1.777
    # tighter lateral tracking than highway-env's default traffic (tau 0.6 s): a careful
    # driver holds the lane centre through the curvature jumps of the racetrack
    KP_LATERAL = 1 / 0.35
    POLITENESS = 0.3
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 1.5

    def __init__(self, *args, **kwargs):
        super().__init__(*args, length=EGO_LENGTH, width=EGO_WIDTH, **kwargs)
        self.replay = None

    def act(self, action=None):
        if self.replay:
            return  # the plan decides
        super().act(action)

    def step(self, dt: float):
        if not self.replay:
            super().step(dt)
            return
        x, y, heading, speed = self.replay.popleft()
        self.heading = float(heading)
        self.position = np.array([x, y]) + EGO_REAR_AXLE_TO_CENTER * np.array([math.cos(heading), math.sin(heading)])
        self.speed = float(speed)
        self.on_state_update()


class Cyclist(Driver):
    object_class = ObjectClass.BICYCLE
    height = 1.7

    def __init__(self, *args, **kwargs):
        super().__init__(*args, length=1.8, width=0.7, **kwargs)
        self.enable_lane_change = False


class SceneObject(RoadObject):
    """A static object or pedestrian. Not collidable in highway-env's physics (collisions are
    measured by the scorer); IDM drivers still brake for it when it stands on their lane."""

    def __init__(self, road: Road, position, heading: float, object_class: ObjectClass,
                 length: float, width: float, height: float, speed: float = 0.0):
        super().__init__(road, position, heading, speed)
        self.LENGTH, self.WIDTH = length, width
        self.diagonal = float(np.hypot(length, width))
        self.object_class = ObjectClass(object_class)
        self.height = height
        self.collidable = False
        self.solid = False
        self.check_collisions = False

    @property
    def is_agent(self) -> bool:
        return self.object_class in (ObjectClass.VEHICLE, ObjectClass.PEDESTRIAN, ObjectClass.BICYCLE)

    def advance(self, world: World, dt: float) -> None:
        """Static objects do not move."""


class Pedestrian(SceneObject):
    """Walks a straight crossing path once its start condition holds."""

    def __init__(self, road: Road, start, end, speed: float, wait_for_walk_signal: bool,
                 delay: float = 0.0):
        start, end = np.asarray(start, float), np.asarray(end, float)
        direction = end - start
        super().__init__(road, start, float(math.atan2(direction[1], direction[0])), ObjectClass.PEDESTRIAN,
                         length=0.6, width=0.6, height=1.75)
        self.start, self.end = start, end
        self.walk_speed = speed
        self.wait_for_walk_signal = wait_for_walk_signal
        self.delay = delay
        self.walking = False
        self.done = False

    def _gap_ok(self) -> bool:
        """No vehicle would reach the crossing line within 6 s (mid-block crossing)."""
        for v in self.road.vehicles:
            rel = self.position - v.position
            along = float(np.dot(rel, v.direction))
            lateral = abs(float(np.cross(v.direction, rel)))
            if 0.0 < along < max(v.speed, 1.0) * 6.0 + 10.0 and lateral < 12.0:
                return False
        return True

    def advance(self, world: World, dt: float) -> None:
        if self.done:
            self.speed = 0.0
            return
        if not self.walking:
            if world.time < self.delay:
                return
            ok = world.plan.walk(world.time) if (self.wait_for_walk_signal and world.plan) else self._gap_ok()
            if not ok:
                return
            self.walking = True
        step = self.end - self.position
        dist = float(np.linalg.norm(step))
        if dist <= self.walk_speed * dt:
            self.position = self.end.copy()
            self.done, self.walking, self.speed = True, False, 0.0
        else:
            self.position = self.position + step / dist * self.walk_speed * dt
            self.speed = self.walk_speed
