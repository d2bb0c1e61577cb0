"""Reference PDM-Closed proposals: NAVSIM's IDM unroll, one path at a time, for tests only.

A line-by-line transcription of NAVSIM's ``PDMGenerator.generate_proposals`` and its helpers
``_initialize_states``, ``_update_leading_agents``, ``_update_idm_states``,
``_get_driving_corridor`` (navsim/planning/simulation/planner/pdm_planner/proposal/
pdm_generator.py), of ``BatchIDMPolicy.propagate`` (proposal/batch_idm_policy.py) and of
``PDMPath`` (utils/pdm_path.py), identical in NAVSIM v1.1 and v2.2, with the shapely geometry
NAVSIM uses (the corridor is a square-capped buffer, lead distances are polygon distances).
Parameters as NAVSIM's metric cache sets them (metric_caching/metric_cache_processor.py).
It shares no code with ``idol_rl.sim``.

Kept from NAVSIM's code on purpose, as it runs: the lead row is refreshed at even steps only
and step 1 reads the row never filled; with nothing ahead the lead is the path's end with a
rear length of half the ego; one lead row is reused across the proposals of a path within a
step (fields a proposal does not set keep the previous proposal's value); the IDM speed is
not clamped.

Where idol-rl's world differs (documented, not NAVSIM's): the path is the scene's route
centreline (and its parallels at -1 / +1 m, NAVSIM's ``parallel_discrete_path``), with a
vertex heading along its outgoing edge.

The objects, as NAVSIM's PDM-Closed observes them (``PDMObservation.update``,
observation/pdm_observation.py, fed by metric_cache_processor.py ``_get_planner_inputs`` with
the objects of t = 0 only): each agent's box corners at t = 0 moved by t x its speed along its
heading (turned by pi when it drives backwards, observation/pdm_object_manager.py
``add_object``), static boxes held, the forecast sampled at 0.2 s and step t reading sample
t // 2 (``observation_sample_res`` 2, ``__getitem__``); objects farther than 100 m from the
ego's centre dropped (``_get_object_manager``); of the others, the nearest 50 vehicles, 25
pedestrians, 10 bicycles and 50 static objects kept (``PDMObjectManager.get_nearest_objects``,
``MAX_DYNAMIC_OBJECTS``, ``MAX_STATIC_OBJECTS``: per type, ``np.argsort`` of the centre's
distance to the ego's centre); those whose box at t = 0 intersects the ego's footprint
(``collided_track_ids``, ``PDMObservation.update``) are skipped by the lead search
(``_update_leading_agents``). A lead's velocity is its speed at t = 0 along its heading at
t = 0, projected on the ego's heading (``_get_leading_agent_velocity`` reads
``unique_objects``, the objects of t = 0). With ``logged_future`` (idol-rl's privileged
option): each step's logged box, speed and heading instead, no caps, nothing skipped.

Red lights, as NAVSIM's PDM-Closed observes them (``PDMObservation._get_traffic_light_geometries``
and ``update``): each red light of t = 0 (the planner is given ``get_traffic_light_status_at_
iteration(0)``, metric_cache_processor.py ``_get_planner_inputs``) on an on-route lane connector
is that connector's polygon, appended after the objects to every sample of the observation
(held over the horizon); a light whose polygon holds the ego's footprint at t = 0 (shapely
``within``) joins ``collided_track_ids``, one the footprint only touches does not. The lead
search treats a light like an object (the corridor ``intersects`` it, its centroid projects
ahead of the ego's progress, the gap is the ego box's ``distance`` to the polygon, 0 inside),
except that the lead row's velocity is not written for it. With ``logged_future``: the lights
of each step (the 2 Hz state of step // 5), the same rules.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import substring

from idol_rl.data import keys

from .geometry import _prefix_polygon, box_corners, scene_arrays

SPEED_LIMIT_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
LATERAL_OFFSETS = (-1.0, 1.0)  # after the centreline
FALLBACK_TARGET_VELOCITY = 15.0
MIN_GAP = 1.0
HEADWAY = 1.5
ACCEL_MAX = 1.5
DECEL_MAX = 3.0
EXPONENT = 10  # batch_idm_policy.py: acceleration_exponent
DT = 0.1
PROPOSAL_POSES = 40
TRAJECTORY_POSES = 50  # the driving corridor reaches this many steps at the highest target
LEADING_AGENT_UPDATE_RATE = 2  # PDMGenerator default
PROGRESS, VELOCITY, LENGTH_REAR = 0, 1, 2  # LeadingAgentIndex


def _normalize(angle):
    return np.arctan2(np.sin(angle), np.cos(angle))


class Path:
    """NAVSIM's ``PDMPath`` of discrete (x, y, heading) states."""

    def __init__(self, states: np.ndarray):
        self.states = states.copy()
        self.states[:, 2] = np.unwrap(self.states[:, 2])
        self.progress = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1))])
        self.linestring = LineString(states[:, :2])
        self.length = float(self.progress[-1])

    def interpolate(self, distances) -> np.ndarray:
        d = np.clip(np.asarray(distances, float), 1e-5, self.length)
        out = np.stack([np.interp(d, self.progress, self.states[:, i]) for i in range(3)], axis=-1)
        out[..., 2] = _normalize(out[..., 2])
        return out

    def substring(self, start: float, end: float) -> LineString:
        start, end = np.clip(start, 0.0, self.length), np.clip(end, 0.0, self.length)
        inside = (start <= self.progress) & (self.progress <= end)
        if inside.sum() > 1:
            return LineString(self.states[inside, :2])
        return substring(self.linestring, start, end)


def _route_path(arrays: dict) -> Path:
    route = arrays["world"]["route"]
    xy = route["centerline"][route["valid"]]
    d = np.diff(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.concatenate([heading, heading[-1:]])  # a vertex looks along its outgoing edge
    return Path(np.concatenate([xy, heading[:, None]], axis=1))


def _parallel(path: Path, offset: float) -> Path:
    """NAVSIM's ``parallel_discrete_path``: each state moved by ``offset`` to its left."""
    s = path.states
    theta = s[:, 2] + np.pi / 2
    return Path(np.stack([s[:, 0] + np.cos(theta) * offset, s[:, 1] + np.sin(theta) * offset, s[:, 2]], axis=1))


def _ego_polygon(state_se2: np.ndarray) -> Polygon:
    """``CarFootprint.build_from_rear_axle(...).oriented_box.geometry``."""
    x, y, h = state_se2
    cx, cy = x + keys.EGO_REAR_AXLE_TO_CENTER * np.cos(h), y + keys.EGO_REAR_AXLE_TO_CENTER * np.sin(h)
    return Polygon(box_corners(cx, cy, h, keys.EGO_LENGTH, keys.EGO_WIDTH))


MAP_RADIUS = 100.0  # metric_cache_processor.py: _map_radius
OBSERVATION_SAMPLE_RES = 2  # PDMObservation default, as PDMClosedPlanner builds it
# pdm_object_manager.py: MAX_DYNAMIC_OBJECTS per agent type, MAX_STATIC_OBJECTS for the rest
MAX_DYNAMIC_OBJECTS = {int(keys.ObjectClass.VEHICLE): 50, int(keys.ObjectClass.PEDESTRIAN): 25, int(keys.ObjectClass.BICYCLE): 10}
MAX_STATIC_OBJECTS = 50


def _logged_objects_at(arrays: dict, step: int) -> dict[int, tuple[Polygon, float, float, bool]]:
    """Valid logged objects at horizon ``step``: index -> (box, speed, heading, is an agent)."""
    obj = arrays["world"]["objects"]
    t = keys.CURRENT_INDEX + step
    out = {}
    for i in np.flatnonzero(obj["valid"][:, t]):
        x, y, h = obj["pose"][i, t]
        box = Polygon(box_corners(x, y, h, obj["size"][i, 0], obj["size"][i, 1]))
        out[int(i)] = (box, float(np.linalg.norm(obj["velocity"][i, t])), float(h), bool(obj["is_agent"][i]))
    return out


def _nearest_objects(arrays: dict, ego_centre: np.ndarray) -> list[int]:
    """``_get_object_manager`` then ``get_nearest_objects``: the objects of t = 0 within the
    map radius, filed by type in the scene's order (agents by their type, the rest in one
    list), each list ``np.argsort``-ed by the centre's distance to the ego's centre and cut at
    its cap; vehicles, pedestrians, bicycles, then the static objects."""
    obj = arrays["world"]["objects"]
    t0 = keys.CURRENT_INDEX
    lists: dict[int | None, list[tuple[int, float]]] = {c: [] for c in MAX_DYNAMIC_OBJECTS}
    lists[None] = []
    for i in np.flatnonzero(obj["valid"][:, t0]):
        x, y, _ = obj["pose"][i, t0]
        distance = float(np.hypot(x - ego_centre[0], y - ego_centre[1]))
        if distance > MAP_RADIUS:
            continue
        cls = int(obj["class"][i])
        lists[cls if cls in MAX_DYNAMIC_OBJECTS else None].append((int(i), distance))
    kept = []
    for cls, members in lists.items():
        cap = MAX_STATIC_OBJECTS if cls is None else MAX_DYNAMIC_OBJECTS[cls]
        order = np.argsort(np.array([d for _, d in members], dtype=np.float64))
        kept += [members[j][0] for j in order][:cap]
    return kept


def _forecast_objects(arrays: dict, ego_centre: np.ndarray) -> list[dict[int, tuple[Polygon, float, float, bool]]]:
    """``PDMObservation.update``: the objects of t = 0 at every step 0 .. 40, index -> (box,
    speed at t = 0, heading at t = 0, is an agent)."""
    obj = arrays["world"]["objects"]
    t0 = keys.CURRENT_INDEX
    corners, dxy, info = {}, {}, {}
    for i in _nearest_objects(arrays, ego_centre):
        x, y, h = obj["pose"][i, t0]
        corners[int(i)] = np.asarray(box_corners(x, y, h, obj["size"][i, 0], obj["size"][i, 1]), float)
        vx, vy = obj["velocity"][i, t0]
        speed = float(np.hypot(vx, vy))
        agent = bool(obj["is_agent"][i])
        forward = abs(_normalize(h - np.arctan2(vy, vx))) < np.pi / 2
        track = h if forward else _normalize(h + np.pi)
        dxy[int(i)] = np.array([np.cos(track) * speed, np.sin(track) * speed]) if agent else np.zeros(2)
        info[int(i)] = (speed, float(h), agent)
    samples = []
    for sample in range(0, PROPOSAL_POSES + OBSERVATION_SAMPLE_RES, OBSERVATION_SAMPLE_RES):
        delta_t = sample * DT
        samples.append({i: (Polygon(c + delta_t * dxy[i]), *info[i]) for i, c in corners.items()})
    return [samples[step // OBSERVATION_SAMPLE_RES] for step in range(PROPOSAL_POSES + 1)]


RED_LIGHT = "red_light"  # NAVSIM's token prefix; a lead whose key holds it has no velocity


def _red_lights(arrays: dict, logged_future: bool) -> list[dict[tuple[str, int], Polygon]]:
    """``_get_traffic_light_geometries`` at every step 0 .. 40: (RED_LIGHT, light index) ->
    the polygon of each valid on-route light red in the 2 Hz state the step reads (t = 0's
    by default, NAVSIM's planner input; each step's with ``logged_future``)."""
    li = arrays["world"]["lights"]
    polygons = {}
    for c in np.flatnonzero(li["valid"] & li["on_route"]):
        poly = _prefix_polygon(li["polygon"][c], li["vertex_valid"][c])
        if poly is not None:
            polygons[int(c)] = poly
    out = []
    for step in range(PROPOSAL_POSES + 1):
        state = step // 5 if logged_future else 0
        out.append({(RED_LIGHT, c): poly for c, poly in polygons.items() if li["red"][c, state]})
    return out


def pdm_closed_proposals_reference(scene, logged_future: bool = False) -> np.ndarray:
    """The 15 PDM-Closed proposals of one scene, [15, 41, 3] rear-axle poses at t = 0 .. 4.0 s
    (centreline, -1 m, +1 m; within a path the targets 0.2 .. 1.0 of the speed limit); the
    objects forecast from t = 0 as NAVSIM's, or with ``logged_future`` their logged future."""
    arrays = scene_arrays(scene)
    centreline = _route_path(arrays)
    paths = [centreline] + [_parallel(centreline, o) for o in LATERAL_OFFSETS]
    ego = arrays["world"]["ego"]
    rear_axle = ego["pose"][keys.CURRENT_INDEX]
    ego_velocity = float(ego["velocity"][keys.CURRENT_INDEX, 0])  # rear_axle_velocity_2d.x
    # The speed limit of the route point nearest the ego (NAVSIM: the starting lane's).
    route = arrays["world"]["route"]
    nearest = np.argmin(np.linalg.norm(route["centerline"][route["valid"]] - rear_axle[:2], axis=1))
    limit = float(route["speed_limit"][route["valid"]][nearest])
    limit = limit if limit > 0 else FALLBACK_TARGET_VELOCITY
    targets = np.array(SPEED_LIMIT_FRACTIONS) * limit
    n_long = len(targets)
    h0 = rear_axle[2]
    ego_centre = rear_axle[:2] + keys.EGO_REAR_AXLE_TO_CENTER * np.array([np.cos(h0), np.sin(h0)])
    footprint = Polygon(box_corners(*ego_centre, h0, keys.EGO_LENGTH, keys.EGO_WIDTH))  # ego_state.car_footprint.geometry
    collided: set = set()
    if logged_future:
        observation = [_logged_objects_at(arrays, t) for t in range(PROPOSAL_POSES + 1)]
    else:
        observation = _forecast_objects(arrays, ego_centre)
        # PDMObservation.update: the boxes of t = 0 that the ego's footprint intersects
        collided = {i for i, o in observation[0].items() if footprint.intersects(o[0])}
    # The red lights join each step's occupancy map after the objects; a light enters
    # collided_track_ids only when the footprint at t = 0 lies within its polygon.
    lights = _red_lights(arrays, logged_future)
    collided |= {key for key, poly in lights[0].items() if footprint.within(poly)}
    observation = [{**objects, **{key: (poly, 0.0, 0.0, False) for key, poly in lights[t].items()}}
                   for t, objects in enumerate(observation)]

    out = np.zeros((len(paths) * n_long, PROPOSAL_POSES + 1, 3))
    for lateral, path in enumerate(paths):
        # _initialize_states
        state = np.zeros((n_long, PROPOSAL_POSES + 1, 3))
        idm = np.zeros((n_long, PROPOSAL_POSES + 1, 2))  # progress, velocity
        lead = np.zeros((n_long, PROPOSAL_POSES + 1, 3))  # progress, velocity, rear length
        progress0 = path.linestring.project(Point(*rear_axle[:2]))
        idm[:, 0] = progress0, ego_velocity
        state[:, 0] = path.interpolate([progress0])[0]
        # _get_driving_corridor
        reach = progress0 + abs(targets.max()) * TRAJECTORY_POSES * DT
        corridor = path.substring(progress0, reach).buffer(keys.EGO_WIDTH / 2, cap_style="square")
        for time_idx in range(1, PROPOSAL_POSES + 1):
            # _update_leading_agents
            if time_idx % LEADING_AGENT_UPDATE_RATE != 0:
                lead[:, time_idx] = lead[:, time_idx - 1]
            else:
                row = np.zeros(3)  # one row for every proposal of the path, as NAVSIM's
                objects = {i: o for i, o in observation[time_idx].items() if o[0].intersects(corridor)}
                object_progress = {i: path.linestring.project(o[0].centroid) for i, o in objects.items() if i not in collided}
                for p in range(n_long):
                    ego_progress = idm[p, time_idx - 1, 0]
                    ahead = [i for i, prog in object_progress.items() if prog > ego_progress]
                    if ahead:
                        ego_state = state[p, time_idx - 1]
                        ego_box = _ego_polygon(ego_state)
                        distances = [ego_box.distance(objects[i][0]) for i in ahead]
                        nearest_obj = ahead[int(np.argmin(distances))]
                        row[PROGRESS] = ego_progress + min(distances)
                        _, speed, heading, is_agent = objects[nearest_obj]
                        if not (isinstance(nearest_obj, tuple) and nearest_obj[0] == RED_LIGHT):
                            row[VELOCITY] = speed * np.cos(_normalize(heading - ego_state[2])) if is_agent else 0.0
                    else:
                        row[PROGRESS] = path.length
                        row[LENGTH_REAR] = keys.EGO_LENGTH / 2
                    lead[p, time_idx] = row
            # _update_idm_states: BatchIDMPolicy.propagate
            x, v = idm[:, time_idx - 1, 0], idm[:, time_idx - 1, 1]
            x_lead, v_lead, rear = lead[:, time_idx, PROGRESS], lead[:, time_idx, VELOCITY], lead[:, time_idx, LENGTH_REAR]
            s_star = MIN_GAP + v * HEADWAY + (v * (v - v_lead)) / (2 * np.sqrt(ACCEL_MAX * DECEL_MAX))
            s_alpha = np.maximum(x_lead - x - rear, MIN_GAP)
            v_dot = ACCEL_MAX * (1 - (v / targets) ** EXPONENT - (s_star / s_alpha) ** 2)
            v_dot = np.clip(v_dot, -DECEL_MAX, ACCEL_MAX)
            idm[:, time_idx, 0] = x + DT * v
            idm[:, time_idx, 1] = v + DT * v_dot
            # _update_states_se2
            state[:, time_idx] = path.interpolate(idm[:, time_idx, 0])
        out[lateral * n_long : (lateral + 1) * n_long] = state
    return out
