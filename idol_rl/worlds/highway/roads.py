"""Road networks of the embedded world, taken from highway-env's own environments.

Each scenario family starts from the road network that a highway-env environment builds
(``HighwayEnv``, ``MergeEnv``, ``IntersectionEnv``, ``RoundaboutEnv``, ``RacetrackEnv``)
and adds what NAVSIM's metrics need and highway-env does not model: junction polygons,
curvature-aware speed limits, shoulders, signalised approaches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.racetrack_env import RacetrackEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import RoadNetwork

from idol_rl.data.keys import AreaKind, Family

LaneIndex = tuple[str, str, int]

#: Lateral acceleration the traffic accepts in curves [m/s^2]; NAVSIM's comfort bound is 4.89.
COMFORT_LATERAL_ACC = 2.5


@dataclass
class Signal:
    """A traffic signal guarding one approach lane; its connectors are the lanes behind it."""

    approach: LaneIndex  # the incoming lane whose end is the stop line
    connectors: list[LaneIndex]
    phase: int  # index of the green phase of this approach


@dataclass
class RoadLayout:
    """A road network plus the annotations the scene export needs."""

    family: Family
    network: RoadNetwork
    #: edges (from, to) whose lanes are junction connectors (LaneKind.CONNECTOR)
    connector_edges: set[tuple[str, str]] = field(default_factory=set)
    #: extra drivable polygons (N x 2 arrays, counter-clockwise) with their AreaKind
    areas: list[tuple[np.ndarray, AreaKind]] = field(default_factory=list)
    signals: list[Signal] = field(default_factory=list)
    #: roundabout entries: (entry lane, ring lanes that end where it merges); entering traffic yields
    yields: list[tuple[LaneIndex, list[LaneIndex]]] = field(default_factory=list)
    #: lanes where the ego may start: (lane index, longitudinal range)
    ego_starts: list[tuple[LaneIndex, tuple[float, float]]] = field(default_factory=list)
    #: lanes where traffic is spawned: (lane index, longitudinal range)
    spawn_lanes: list[tuple[LaneIndex, tuple[float, float]]] = field(default_factory=list)
    #: nodes the ego and traffic may be routed to (None = follow the road)
    destinations: list[str] = field(default_factory=list)
    #: right-hand shoulder strips where parked vehicles and signs may stand: (outer lane, s range)
    shoulders: list[tuple[LaneIndex, tuple[float, float]]] = field(default_factory=list)
    #: crosswalks: (a lane they cross, longitudinal position on it, how many lane widths to cross)
    crosswalks: list[tuple[LaneIndex, float, float]] = field(default_factory=list)


def lane_indices(network: RoadNetwork) -> list[LaneIndex]:
    return [(f, t, i) for f, tos in network.graph.items() for t, lanes in tos.items() for i in range(len(lanes))]


def max_curvature(lane: AbstractLane, step: float = 1.0) -> float:
    """Largest curvature [1/m] of a lane centreline, from sampled headings (cached on the lane)."""
    cached = getattr(lane, "_idol_max_curvature", None)
    if cached is not None:
        return cached
    if type(lane) is StraightLane:
        kappa = 0.0
    elif isinstance(lane, CircularLane):
        kappa = 1.0 / lane.radius
    else:
        s = np.arange(0.0, max(lane.length, step), step)
        h = np.unwrap(np.array([lane.heading_at(x) for x in s]))
        kappa = float(np.max(np.abs(np.diff(h))) / step) if len(h) >= 2 else 0.0
    lane._idol_max_curvature = kappa
    return kappa


def limit_speed_in_curves(network: RoadNetwork, scale: float = 1.0) -> None:
    """Cap each lane's speed limit so that curves are driven below COMFORT_LATERAL_ACC."""
    for index in lane_indices(network):
        lane = network.get_lane(index)
        limit = (lane.speed_limit or 20.0) * scale
        kappa = max_curvature(lane)
        if kappa > 1e-4:
            limit = min(limit, math.sqrt(COMFORT_LATERAL_ACC / kappa))
        lane.speed_limit = float(limit)


def _square(half: float) -> np.ndarray:
    return np.array([[-half, -half], [half, -half], [half, half], [-half, half]], dtype=np.float64)


def _annulus_sectors(r_in: float, r_out: float, n: int = 16, per_arc: int = 4) -> list[np.ndarray]:
    """Split a ring into ``n`` simple polygons (counter-clockwise)."""
    polys = []
    for k in range(n):
        a0, a1 = 2 * np.pi * k / n, 2 * np.pi * (k + 1) / n
        ang = np.linspace(a0, a1, per_arc + 1)
        outer = np.stack([r_out * np.cos(ang), r_out * np.sin(ang)], -1)
        inner = np.stack([r_in * np.cos(ang[::-1]), r_in * np.sin(ang[::-1])], -1)
        polys.append(np.concatenate([outer, inner]))
    return polys


def _env_network(env_cls) -> RoadNetwork:
    """The road network an environment class builds, without instantiating the environment.

    Instantiating a highway-env environment resets it, and some ``_make_vehicles`` change
    class attributes of ``IDMVehicle`` for the whole process (IntersectionEnv sets its jam
    distance and comfort accelerations); building the road alone keeps scenes independent.
    """

    class _Builder:
        config = env_cls.default_config()
        np_random = np.random.default_rng(0)  # road construction is deterministic
        road = None

    builder = _Builder()
    make = getattr(env_cls, "_make_road", None) or env_cls._create_road
    make(builder)
    return builder.road.network


def highway(rng: np.random.Generator, family: Family) -> RoadLayout:
    lanes = int(rng.integers(3, 5))
    speed = float(rng.uniform(22.0, 30.0))
    network = RoadNetwork.straight_road_network(lanes, length=4000.0, speed_limit=speed)
    layout = RoadLayout(family, network)
    right = ("0", "1", lanes - 1)
    layout.ego_starts = [(("0", "1", i), (600.0, 900.0)) for i in range(lanes)]
    layout.spawn_lanes = [(("0", "1", i), (200.0, 1600.0)) for i in range(lanes)]
    # a 3 m shoulder on the right of the rightmost lane, drivable (car-park kind)
    w = StraightLane.DEFAULT_WIDTH
    y0 = (lanes - 1) * w + w / 2
    layout.areas.append((np.array([[0.0, y0 + 3.0], [4000.0, y0 + 3.0], [4000.0, y0], [0.0, y0]])[::-1].copy(), AreaKind.CARPARK))
    layout.shoulders = [(right, (300.0, 1500.0))]
    return layout


def merge(rng: np.random.Generator) -> RoadLayout:
    network = _env_network(MergeEnv)
    # extend the highway after the merge so the horizon never runs off the map
    for i in range(2):
        end = network.get_lane(("c", "d", i)).end
        network.add_lane("d", "e", StraightLane(end, end + np.array([600.0, 0.0]), speed_limit=20.0))
    limit_speed_in_curves(network, scale=float(rng.uniform(0.8, 1.1)))
    layout = RoadLayout(Family.MERGE, network)
    layout.ego_starts = [(("j", "k", 0), (20.0, 140.0)), (("a", "b", 0), (60.0, 220.0)), (("a", "b", 1), (60.0, 220.0))]
    layout.spawn_lanes = [(("a", "b", 0), (0.0, 230.0)), (("a", "b", 1), (0.0, 230.0)), (("j", "k", 0), (0.0, 150.0)),
                          (("b", "c", 0), (0.0, 80.0)), (("b", "c", 1), (0.0, 80.0)), (("c", "d", 0), (0.0, 150.0)),
                          (("c", "d", 1), (0.0, 150.0))]
    layout.destinations = ["e"]
    return layout


def intersection(rng: np.random.Generator) -> RoadLayout:
    network = _env_network(IntersectionEnv)
    limit_speed_in_curves(network, scale=float(rng.uniform(0.9, 1.2)))
    layout = RoadLayout(Family.INTERSECTION, network)
    lane_width = AbstractLane.DEFAULT_WIDTH
    outer = lane_width + 5 + lane_width / 2  # highway-env's outer_distance: the junction's half size
    layout.areas.append((_square(outer), AreaKind.INTERSECTION))
    for c in range(4):
        conns = [(f"ir{c}", f"il{k}", 0) for k in range(4) if k != c]
        layout.connector_edges.update((a, b) for a, b, _ in conns)
        layout.signals.append(Signal(approach=(f"o{c}", f"ir{c}", 0), connectors=conns, phase=c))
        layout.ego_starts.append(((f"o{c}", f"ir{c}", 0), (30.0, 95.0)))
        layout.spawn_lanes.append(((f"o{c}", f"ir{c}", 0), (0.0, 95.0)))
        layout.spawn_lanes.append(((f"il{c}", f"o{c}", 0), (5.0, 90.0)))
        # crosswalk across both lanes of arm c, between the stop line (4 m before the
        # junction, traffic.STOP_LINE_SETBACK) and the junction
        layout.crosswalks.append(((f"o{c}", f"ir{c}", 0), 100.0 - 1.8, 2.0))
    layout.destinations = [f"o{c}" for c in range(4)]
    return layout


def roundabout(rng: np.random.Generator) -> RoadLayout:
    network = _env_network(RoundaboutEnv)
    limit_speed_in_curves(network, scale=float(rng.uniform(0.5, 0.7)))
    layout = RoadLayout(Family.ROUNDABOUT, network)
    radii = [20.0, 24.0]
    w = AbstractLane.DEFAULT_WIDTH
    for poly in _annulus_sectors(radii[0] - w / 2, radii[-1] + w / 2):
        layout.areas.append((poly, AreaKind.ROUNDABOUT))
    entries = [("ser", "ses", 0), ("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0)]
    for e in entries:
        layout.ego_starts.append((e, (10.0, 70.0)))
        layout.spawn_lanes.append((e, (0.0, 80.0)))
    # the sine lane after each entry joins the ring at node X; ring lanes ending at X have priority
    for merge_lane, node in [(("ses", "se", 0), "se"), (("ees", "ee", 0), "ee"), (("nes", "ne", 0), "ne"), (("wes", "we", 0), "we")]:
        ring = [(f, t, i) for f, t, i in lane_indices(network) if t == node and (f, t) != merge_lane[:2]]
        layout.yields.append((merge_lane, ring))
    for f, t in [("se", "ex"), ("ex", "ee"), ("ee", "nx"), ("nx", "ne"), ("ne", "wx"), ("wx", "we"), ("we", "sx"), ("sx", "se")]:
        for i in range(len(network.graph[f][t])):
            layout.spawn_lanes.append(((f, t, i), (0.0, network.get_lane((f, t, i)).length)))
    layout.destinations = ["exr", "sxr", "nxr", "wxr"]
    return layout


def paved_shoulders(network: RoadNetwork, width: float, spacing: float = 2.0) -> list[np.ndarray]:
    """Band polygons of ``width`` metres along the outer edges of every road: the paved
    shoulder between the outermost lane line and the verge, drivable as in nuPlan's
    roadblocks."""
    bands = []
    for tos in network.graph.values():
        for lanes in tos.values():
            for lane, side in ((lanes[0], -1.0), (lanes[-1], 1.0)):
                n = max(int(math.ceil(lane.length / spacing)), 1)
                s = np.linspace(0.0, lane.length, n + 1)
                inner = np.array([lane.position(float(x), side * lane.width_at(float(x)) / 2) for x in s])
                outer = np.array([lane.position(float(x), side * (lane.width_at(float(x)) / 2 + width)) for x in s])
                bands.append(np.concatenate([inner, outer[::-1]]))
    return bands


def curved(rng: np.random.Generator) -> RoadLayout:
    network = _env_network(RacetrackEnv)
    limit_speed_in_curves(network, scale=float(rng.uniform(1.0, 1.5)))
    # highway-env's racetrack places some adjacent lanes 5.08 m apart with 5 m widths and
    # joins some edges with a 0.7 m offset: widen its lanes so the road has no cracks
    for index in lane_indices(network):
        lane = network.get_lane(index)
        lane.width = lane.width_at(0.0) + 0.2
    layout = RoadLayout(Family.CURVED, network)
    # a rural curvy road has a paved shoulder; the racetrack's 5 m lanes have none in highway-env
    layout.areas += [(band, AreaKind.CARPARK) for band in paved_shoulders(network, width=1.0)]
    for index in lane_indices(network):
        length = network.get_lane(index).length
        layout.ego_starts.append((index, (0.0, length)))
        layout.spawn_lanes.append((index, (0.0, length)))
    # racetrack edges a->b is a long straight: a mid-block crosswalk there
    layout.crosswalks.append((("a", "b", 0), 60.0, 2.0))
    return layout


def build_layout(family: Family, rng: np.random.Generator) -> RoadLayout:
    """The road layout of one scene of ``family``."""
    family = Family(family)
    if family in (Family.HIGHWAY_DENSE, Family.HIGHWAY_SPARSE):
        return highway(rng, family)
    return {Family.MERGE: merge, Family.INTERSECTION: intersection, Family.ROUNDABOUT: roundabout,
            Family.CURVED: curved}[family](rng)
