"""idol_rl.sim: batched tracker (LQR + kinematic bicycle), PDM metrics, PDM-Closed, aggregation.

Public names: :class:`PDMScorer` (NAVSIM v1 PDMS / v2 EPDMS, against the logged objects or,
``traffic="reactive"``, NAVSIM v2's reactive traffic: :data:`TRAFFIC`), :class:`PDMClosedPlanner`
and :func:`pdm_closed_proposals` (PDM-Closed; :func:`plan_poses` takes a plan's 8 poses out of
its 0.1 s states), :func:`simulate` and :func:`track` (the tracker, of a plan or of a 0.1 s
reference), :func:`reactive_traffic` (NAVSIM v2's reactive IDM traffic for simulated ego
proposals), the aggregation functions and the Savitzky-Golay operators.
"""

from idol_rl.sim.aggregate import aggregate, ego_progress, human_filter, two_stage_score, two_stage_weights
from idol_rl.sim.map_index import MapIndex
from idol_rl.sim.pdm_closed import IDMConfig, pdm_closed_proposals, plan_poses
from idol_rl.sim.savgol import savgol_matrix
from idol_rl.sim.scorer import METRIC_KEYS, TRAFFIC, PDMClosedPlanner, PDMScorer
from idol_rl.sim.tracker import StateIndex, TrackerConfig, simulate, track
from idol_rl.sim.traffic import ReactiveTrafficConfig, reactive_traffic

__all__ = [
    "METRIC_KEYS",
    "IDMConfig",
    "MapIndex",
    "PDMClosedPlanner",
    "PDMScorer",
    "ReactiveTrafficConfig",
    "TRAFFIC",
    "StateIndex",
    "TrackerConfig",
    "aggregate",
    "ego_progress",
    "human_filter",
    "pdm_closed_proposals",
    "plan_poses",
    "reactive_traffic",
    "savgol_matrix",
    "simulate",
    "track",
    "two_stage_score",
    "two_stage_weights",
]
