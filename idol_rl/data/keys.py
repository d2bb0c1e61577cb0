"""The scene TensorDict contract: every key, its shape, dtype, unit and frame.

This module is the single place where the keys exchanged between the parts of idol-rl are
named (DESIGN.md, "TensorDict keys"). Worlds write them, sensors add ``obs`` and
``target``, the scorer reads ``world``, the planner reads ``obs`` only (the leakage
boundary of the NAVSIM devkit: nothing in ``obs`` may come from the map, the object list or
the future), and the objectives read ``expert``, ``candidates`` and ``plan``.

Conventions
-----------
* Units: metres, radians, seconds, metres per second.
* Frame: every pose, point and velocity is expressed in the *current rear-axle frame* of
  the ego (origin at the ego rear axle at t = 0, x forward, y to the left, heading 0 along
  x), unless the entry says otherwise. Velocities and accelerations of the ego are in its
  own body frame at that time (``body``).
* Time: logs run at 10 Hz from ``-PAST_S`` to ``+FUTURE_S``; index ``CURRENT_INDEX`` is
  t = 0. Plans and the expert trajectory hold 8 poses at 0.5 s steps (t = 0.5 .. 4.0 s).
* Padding: variable-length sets (objects, lane segments, polygons, lights) are padded to a
  fixed size per dataset and come with a boolean mask; padded entries hold zeros.

Map semantics (how the scorer reads ``world.map``; SCORER.md "Our world")
-------------------------------------------------------------------------
* A lane segment's *corridor* is the set of points within ``lane_width / 2`` of its valid
  centreline polyline, with flat ends at the first and last point and round joins at the
  interior points: exactly ``shapely.LineString(pts).buffer(w / 2, cap_style="flat",
  join_style="round")``. Consecutive segments of one lane share their last / first *two*
  points, so the union of a lane's segment corridors is the corridor of the whole lane.
* A *lane polygon* (for ``multiple_lanes``) is the union of the corridors of all segments
  with one ``lane_id``, of either kind (lanes and connectors).
* The *drivable area* is the union of the corridors of ``LaneKind.LANE`` segments and of
  every valid ``area_polygon`` (intersections, roundabout sectors, car parks); connector
  corridors alone do not count.
* *On-route* lane polygons are the corridors of segments with ``lane_on_route``; a centre
  in none of them is ``oncoming``.
* *In an intersection* means inside an area polygon of kind INTERSECTION or ROUNDABOUT.
* A *red-light polygon* at log step t (t = 0..40, 10 Hz) is ``lights.polygon`` of a valid,
  on-route light whose ``red[t // 5]`` is set (2 Hz states held for 5 steps).
* Progress is measured along ``route.centerline``: the arc length of a point's nearest
  point on the polyline. Lane keeping uses the distance to the same polyline.
* Objects: ``pose`` is the box centre; a padded / absent object has ``valid`` False and is
  ignored. An object is an agent iff ``is_agent``; static objects have ``is_agent`` False.

Shapes are written with symbolic sizes (``"M"`` objects, ``"S"`` lane segments, ...).
:func:`idol_rl.data.validate` checks that each symbol takes one value throughout a
TensorDict.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch

# ----------------------------------------------------------------------------------------
# Time axis
# ----------------------------------------------------------------------------------------
LOG_HZ = 10
DT = 1.0 / LOG_HZ
PAST_S = 1.5
FUTURE_S = 5.0
NUM_PAST = int(round(PAST_S * LOG_HZ))  # 15 samples before t = 0
NUM_FUTURE = int(round(FUTURE_S * LOG_HZ))  # 50 samples after t = 0
NUM_LOG = NUM_PAST + 1 + NUM_FUTURE  # 66 samples, t = -1.5 .. +5.0 s
CURRENT_INDEX = NUM_PAST  # log index of t = 0

PLAN_DT = 0.5
PLAN_STEPS = 8  # plan poses at t = 0.5 .. 4.0 s
PLAN_STRIDE = int(round(PLAN_DT * LOG_HZ))  # 5 log samples per plan step
HISTORY_STEPS = 4  # obs history: ego poses at t = -1.5, -1.0, -0.5, 0.0 s
LIGHT_HZ = 2
NUM_LIGHT_STEPS = int(round(FUTURE_S * LIGHT_HZ)) + 1  # 11 light states, t = 0 .. 5.0 s

EGO_STATUS_DIM = 8  # command one-hot (4), velocity (2), acceleration (2)

# Ego vehicle: nuPlan's Chrysler Pacifica, as in NAVSIM (SCORER.md section 0).
EGO_WIDTH = 2.297
EGO_LENGTH = 5.176
EGO_FRONT_LENGTH = 4.049  # rear axle -> front bumper
EGO_REAR_LENGTH = 1.127  # rear axle -> rear bumper
EGO_WHEELBASE = 3.089
EGO_REAR_AXLE_TO_CENTER = 1.461  # box centre = rear axle + this, forward
EGO_HEIGHT = 1.777


class ObjectClass(enum.IntEnum):
    """Tracked object types, numbered as NAVSIM / nuPlan's ``TrackedObjectType``."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6


#: Classes whose at-fault collision costs NC = 0 (the others cost 0.5).
AGENT_CLASSES = (ObjectClass.VEHICLE, ObjectClass.PEDESTRIAN, ObjectClass.BICYCLE)


class DrivingCommand(enum.IntEnum):
    """Driving command, derived from the route ahead as NAVSIM does."""

    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2
    UNKNOWN = 3


class LaneKind(enum.IntEnum):
    """What a lane segment belongs to."""

    LANE = 0  # an ordinary lane: part of the drivable area
    CONNECTOR = 1  # a lane connector inside a junction: not drivable area on its own


class AreaKind(enum.IntEnum):
    """Drivable-area polygons other than lanes."""

    INTERSECTION = 0
    ROUNDABOUT = 1  # one sector of a roundabout ring (counts as an intersection)
    CARPARK = 2  # shoulders, lay-bys, parking strips: drivable, not an intersection


class Family(enum.IntEnum):
    """Scenario families of the embedded highway world."""

    HIGHWAY_DENSE = 0
    HIGHWAY_SPARSE = 1
    MERGE = 2
    INTERSECTION = 3
    ROUNDABOUT = 4
    CURVED = 5


class Split(enum.IntEnum):
    TRAIN = 0
    VAL = 1
    TEST = 2
    HARD = 3


# ----------------------------------------------------------------------------------------
# Key specifications
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeySpec:
    """One entry of the contract.

    ``shape`` is the per-scene shape (without the batch dimensions); ints are fixed sizes,
    strings are symbols that must agree across keys. ``finite`` asks that a floating entry
    holds no NaN or inf.
    """

    key: tuple[str, ...]
    shape: tuple[int | str, ...]
    dtype: torch.dtype
    unit: str
    frame: str
    doc: str
    finite: bool = True

    @property
    def name(self) -> str:
        return ".".join(self.key)


_F = torch.float32
_B = torch.bool
_L = torch.int64
_U8 = torch.uint8

T = NUM_LOG

#: Keys every scene of a world has (written by ``idol-rl generate``).
SCENE_KEYS: tuple[KeySpec, ...] = (
    # --- meta -------------------------------------------------------------------------
    KeySpec(("meta", "scene_id"), (), _L, "-", "-", "Unique integer id of the scene in its split (strings do not survive memory-mapped storage)."),
    KeySpec(("meta", "seed"), (), _L, "-", "-", "Seed the scene was generated from (bit-identical regeneration)."),
    KeySpec(("meta", "family"), (), _L, "-", "-", "Scenario family, an idol_rl.data.Family value."),
    KeySpec(("meta", "split"), (), _L, "-", "-", "Split, an idol_rl.data.Split value."),
    # --- ego log --------------------------------------------------------------------
    KeySpec(("world", "ego", "pose"), (T, 3), _F, "m, m, rad", "current rear-axle", "Ego rear-axle pose (x, y, heading) at 10 Hz, t = -1.5 .. +5.0 s; index 15 is the origin."),
    KeySpec(("world", "ego", "velocity"), (T, 2), _F, "m/s", "body", "Ego rear-axle velocity (longitudinal, lateral) in its own body frame."),
    KeySpec(("world", "ego", "acceleration"), (T, 2), _F, "m/s^2", "body", "Ego rear-axle acceleration (longitudinal, lateral) in its own body frame."),
    KeySpec(("world", "ego", "yaw_rate"), (T,), _F, "rad/s", "-", "Ego yaw rate."),
    KeySpec(("world", "ego", "steering_angle"), (T,), _F, "rad", "-", "Ego front-wheel steering angle (kinematic bicycle)."),
    # --- objects --------------------------------------------------------------------
    KeySpec(("world", "objects", "pose"), ("M", T, 3), _F, "m, m, rad", "current rear-axle", "Object box centre (x, y) and heading at 10 Hz."),
    KeySpec(("world", "objects", "velocity"), ("M", T, 2), _F, "m/s", "current rear-axle", "Object centre velocity (vx, vy)."),
    KeySpec(("world", "objects", "size"), ("M", 3), _F, "m", "-", "Object box length, width, height."),
    KeySpec(("world", "objects", "class"), ("M",), _L, "-", "-", "Object type, an idol_rl.data.ObjectClass value."),
    KeySpec(("world", "objects", "is_agent"), ("M",), _B, "-", "-", "True for agents (vehicles, pedestrians, bicycles), False for static objects."),
    KeySpec(("world", "objects", "valid"), ("M", T), _B, "-", "-", "Object present at that log step; False for padding."),
    # --- map: lane segments (corridors around centrelines) --------------------------
    KeySpec(("world", "map", "lane_centerline"), ("S", "P", 2), _F, "m", "current rear-axle", "Lane centreline pieces, points <= 0.5 m apart, ordered along the driving direction."),
    KeySpec(("world", "map", "lane_point_valid"), ("S", "P"), _B, "-", "-", "Valid points of each centreline piece (a prefix)."),
    KeySpec(("world", "map", "lane_width"), ("S",), _F, "m", "-", "Corridor width of the lane."),
    KeySpec(("world", "map", "lane_id"), ("S",), _L, "-", "-", "Lane a segment belongs to (pieces of one lane share it); -1 for padding."),
    KeySpec(("world", "map", "lane_kind"), ("S",), _L, "-", "-", "An idol_rl.data.LaneKind value."),
    KeySpec(("world", "map", "lane_on_route"), ("S",), _B, "-", "-", "Segment belongs to a roadblock (same road, same direction) on the route."),
    KeySpec(("world", "map", "lane_speed_limit"), ("S",), _F, "m/s", "-", "Speed limit of the lane."),
    KeySpec(("world", "map", "lane_valid"), ("S",), _B, "-", "-", "Segment exists; False for padding."),
    # --- map: polygons (intersections, roundabout sectors, car parks) ------------------
    KeySpec(("world", "map", "area_polygon"), ("G", "V", 2), _F, "m", "current rear-axle", "Simple polygons of drivable area beyond the lanes, vertices counter-clockwise."),
    KeySpec(("world", "map", "area_vertex_valid"), ("G", "V"), _B, "-", "-", "Valid vertices of each polygon (a prefix)."),
    KeySpec(("world", "map", "area_kind"), ("G",), _L, "-", "-", "An idol_rl.data.AreaKind value."),
    KeySpec(("world", "map", "area_valid"), ("G",), _B, "-", "-", "Polygon exists; False for padding."),
    # --- route ------------------------------------------------------------------------
    KeySpec(("world", "route", "centerline"), ("R", 2), _F, "m", "current rear-axle", "Route centreline followed by the expert, points <= 0.5 m apart, starting behind the ego."),
    KeySpec(("world", "route", "valid"), ("R",), _B, "-", "-", "Valid route points (a prefix)."),
    KeySpec(("world", "route", "speed_limit"), ("R",), _F, "m/s", "-", "Speed limit along the route."),
    KeySpec(("world", "route", "command"), (), _L, "-", "-", "Driving command, an idol_rl.data.DrivingCommand value."),
    # --- traffic lights ---------------------------------------------------------------
    KeySpec(("world", "lights", "polygon"), ("C", "V", 2), _F, "m", "current rear-axle", "Polygon of the lane connector behind each signal."),
    KeySpec(("world", "lights", "vertex_valid"), ("C", "V"), _B, "-", "-", "Valid vertices of each light polygon (a prefix)."),
    KeySpec(("world", "lights", "red"), ("C", NUM_LIGHT_STEPS), _B, "-", "-", "Signal is red at t = 0, 0.5, .., 5.0 s (2 Hz)."),
    KeySpec(("world", "lights", "on_route"), ("C",), _B, "-", "-", "The connector lies on the route."),
    KeySpec(("world", "lights", "valid"), ("C",), _B, "-", "-", "Light exists; False for padding."),
    # --- expert and observation available without rendering -------------------------
    KeySpec(("expert", "trajectory"), (PLAN_STEPS, 3), _F, "m, m, rad", "current rear-axle", "Logged (human / expert) rear-axle poses at t = 0.5 .. 4.0 s."),
    KeySpec(("obs", "ego_status"), (EGO_STATUS_DIM,), _F, "-, m/s, m/s^2", "body", "Command one-hot (left, straight, right, unknown), velocity (2), acceleration (2)."),
    KeySpec(("obs", "history"), (HISTORY_STEPS, 3), _F, "m, m, rad", "current rear-axle", "Past ego poses at t = -1.5, -1.0, -0.5, 0.0 s (what the car knows of itself)."),
)

#: Keys added by the sensors (issue 4); validated when present.
SENSOR_KEYS: tuple[KeySpec, ...] = (
    KeySpec(("obs", "camera"), (3, "H_cam", "W_cam"), _U8, "-", "camera", "Front camera image (stitched front cameras), RGB."),
    KeySpec(("obs", "lidar"), (1, "H_lidar", "W_lidar"), _F, "-", "current rear-axle", "LiDAR BEV histogram, counts clipped at 5 then divided by 5."),
    KeySpec(("target", "bev_semantic"), ("H_bev", "W_bev"), _L, "class", "current rear-axle", "BEV semantic classes 0..7 at t = 0."),
    KeySpec(("target", "bev_semantic_future"), ("U", "H_bev", "W_bev"), _L, "class", "current rear-axle", "BEV semantic classes at each imagined future time (expert ego box)."),
    KeySpec(("target", "bev_scene_future"), ("U", "H_bev", "W_bev"), _L, "class", "current rear-axle", "The future scene layers without the ego box (stamp any candidate's ego box on them)."),
)

#: Sub-metric names written by the scorer, lower case (SCORER.md section 2).
METRICS_V1: tuple[str, ...] = ("nc", "dac", "ep", "ttc", "comfort")
METRICS_V2: tuple[str, ...] = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")
ALL_METRICS: tuple[str, ...] = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "comfort", "lk", "hc", "ec")
NUM_BEV_CLASSES = 8  # 0 background, 1 road, 2 walkway, 3 centreline, 4 static, 5 vehicle, 6 pedestrian, 7 ego


class BEVClass(enum.IntEnum):
    """The classes of the BEV semantic maps (MODEL_AND_LOSSES.md step 8)."""

    BACKGROUND = 0
    ROAD = 1
    WALKWAY = 2
    CENTERLINE = 3
    STATIC_OBJECT = 4
    VEHICLE = 5
    PEDESTRIAN = 6
    EGO = 7


assert len(BEVClass) == NUM_BEV_CLASSES

#: Candidate sets (collectors, metric cache); K candidates per scene. Sub-metric labels
#: live at ("candidates", <metric>) for every name of ALL_METRICS a scorer version writes.
CANDIDATE_KEYS: tuple[KeySpec, ...] = (
    KeySpec(("candidates", "trajectory"), ("K", PLAN_STEPS, 3), _F, "m, m, rad", "current rear-axle", "Candidate rear-axle poses at t = 0.5 .. 4.0 s."),
    KeySpec(("candidates", "score"), ("K",), _F, "-", "-", "Aggregate simulator score (PDMS or EPDMS) of each candidate."),
    KeySpec(("candidates", "label_valid"), ("K",), _B, "-", "-", "The candidate's simulator labels exist (mask for missing labels)."),
) + tuple(
    KeySpec(("candidates", m), ("K",), _F, "-", "-", f"Simulator sub-score '{m}' of each candidate, in [0, 1].") for m in ALL_METRICS
)

#: Planner outputs (issue 5). Metric-head logits live at ("plan", "metric_logit", <metric>).
PLAN_KEYS: tuple[KeySpec, ...] = (
    KeySpec(("plan", "anchor"), ("K", PLAN_STEPS, 3), _F, "m, m, rad", "current rear-axle", "The anchor vocabulary the candidates start from."),
    KeySpec(("plan", "offset"), ("K", PLAN_STEPS, 3), _F, "m, m, rad", "current rear-axle", "Per-anchor offset predicted by the planning head."),
    KeySpec(("plan", "trajectory"), ("K", PLAN_STEPS, 3), _F, "m, m, rad", "current rear-axle", "Candidates = anchor + offset."),
    KeySpec(("plan", "imitation_logit"), ("K",), _F, "-", "-", "Imitation reward logit per candidate (softmax over K)."),
    KeySpec(("plan", "offset_imitation_logit"), ("K",), _F, "-", "-", "Auxiliary offset-branch imitation logit per anchor."),
    KeySpec(("plan", "score"), ("K",), _F, "-", "-", "Fused selection score per candidate."),
    KeySpec(("plan", "selected"), (PLAN_STEPS, 3), _F, "m, m, rad", "current rear-axle", "The selected trajectory (argmax of the fused score)."),
    KeySpec(("plan", "bev_logits"), (NUM_BEV_CLASSES, "H_bev", "W_bev"), _F, "-", "current rear-axle", "BEV semantic logits decoded from the current latent BEV."),
    KeySpec(("plan", "bev_future_logits"), ("U", NUM_BEV_CLASSES, "H_bev", "W_bev"), _F, "-", "current rear-axle", "BEV semantic logits decoded from the imagined future states of one candidate."),
    KeySpec(("plan", "future_index"), (), _L, "-", "-", "Input: the candidate whose imagined futures are decoded (trainers pass the anchor nearest the expert; default: the top-scoring one)."),
    KeySpec(("plan", "decoded_future_index"), (), _L, "-", "-", "The candidate whose imagined futures were decoded."),
    KeySpec(("plan", "latent_bev_change"), ("K", "U", "G_tok", "G_tok"), _F, "-", "BEV token grid", "Norm of the change of each latent BEV token between imagined states (for pictures)."),
    KeySpec(("plan", "idm_spatial_map"), ("K", "G_tok", "G_tok"), _F, "-", "BEV token grid", "Magnitude of the inverse dynamics model's spatial map S (for pictures)."),
    KeySpec(("plan", "refinement_attention"), ("K", "G_tok", "G_tok"), _F, "-", "BEV token grid", "Cross-attention weights of the last refinement iteration over S (for pictures)."),
    KeySpec(("plan", "idm_spatial_map_iterations"), ("K", "L", "G_tok", "G_tok"), _F, "-", "BEV token grid", "Magnitude of S after each of the L refinement iterations (only after IDOLPlanner.record_iterations; for pictures)."),
    KeySpec(("plan", "latent_bev_change_iterations"), ("K", "L", "U", "G_tok", "G_tok"), _F, "-", "BEV token grid", "Latent BEV change of the world model's rollout in each refinement iteration (only after IDOLPlanner.record_iterations; for pictures)."),
) + tuple(
    KeySpec(("plan", "metric_logit", m), ("K",), _F, "-", "-", f"Logit of the sigmoid head predicting '{m}' per candidate.") for m in ALL_METRICS
)

ALL_KEYS: tuple[KeySpec, ...] = SCENE_KEYS + SENSOR_KEYS + CANDIDATE_KEYS + PLAN_KEYS
KEY_SPECS: dict[tuple[str, ...], KeySpec] = {spec.key: spec for spec in ALL_KEYS}

def describe(specs: tuple[KeySpec, ...] = ALL_KEYS) -> str:
    """A Markdown table of the contract (used by the docs and ``idol-rl generate``)."""
    rows = ["| key | shape | dtype | unit | frame | meaning |", "|---|---|---|---|---|---|"]
    for s in specs:
        shape = "[" + ", ".join(str(d) for d in s.shape) + "]"
        rows.append(f"| {s.name} | {shape} | {str(s.dtype).removeprefix('torch.')} | {s.unit} | {s.frame} | {s.doc} |")
    return "\n".join(rows)
