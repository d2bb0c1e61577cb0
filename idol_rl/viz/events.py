"""Per-step events of simulated ego states: where a plan leaves the drivable area and where
its ego box touches an object, for pictures.

The scorer reports one value per plan (DAC, NC); these are the step-by-step facts behind
them, computed with the scorer's own geometry (:func:`idol_rl.sim.metrics.ego_boxes`,
:class:`idol_rl.sim.map_index.MapIndex`, :func:`idol_rl.sim.geometry.boxes_intersect_u`).
``off_road`` is exactly what DAC tests (a corner of the ego box off the drivable area).
``collision`` is any contact of the ego box with a valid object box at the same step;
NC's at-fault rules (rear-ended, stopped ego, not-at-fault contacts) are not applied, so a
contact can be drawn where NC stays 1.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX, EGO_LENGTH, EGO_WIDTH
from idol_rl.sim.geometry import boxes_intersect_u
from idol_rl.sim.map_index import MapIndex
from idol_rl.sim.metrics import ego_boxes, query_region


def step_events(scenes: TensorDictBase, states: torch.Tensor) -> dict[str, torch.Tensor]:
    """``off_road`` and ``collision`` [B, P, T] bool of simulated states [B, P, T, 11] of the
    scenes [B] (T <= 41 steps of 0.1 s from t = 0; see the module docstring), and
    ``off_road_corners`` [B, P, T, 4] (which ego box corners, in
    :func:`idol_rl.sim.geometry.box_corners` order, lie off the drivable area)."""
    states = states.float()
    b, p, t = states.shape[:3]
    centre, heading, corners = ego_boxes(states)  # [B, P, T, 2], [B, P, T], [B, P, T, 4, 2]
    index = MapIndex(scenes, region=query_region(states))
    scene = torch.arange(b, device=states.device)[:, None, None].expand(b, p, t).reshape(-1)
    drivable = index.query(corners.reshape(-1, 2), scene.repeat_interleave(4)).drivable
    off_corners = ~drivable.reshape(b, p, t, 4)

    obj = scenes["world", "objects"]
    pose = obj["pose"][:, :, CURRENT_INDEX : CURRENT_INDEX + t].float()  # [B, M, T, 3]
    valid = obj["valid"][:, :, CURRENT_INDEX : CURRENT_INDEX + t]  # [B, M, T]
    size = obj["size"].float()  # [B, M, 3]
    ego_u = torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # [B, P, T, 2]
    obj_u = torch.stack([torch.cos(pose[..., 2]), torch.sin(pose[..., 2])], -1)  # [B, M, T, 2]
    touch = boxes_intersect_u(centre[:, :, None], ego_u[:, :, None], EGO_LENGTH, EGO_WIDTH, pose[:, None, ..., :2],
                              obj_u[:, None], size[:, None, :, None, 0], size[:, None, :, None, 1])  # [B, P, M, T]
    collision = (touch & valid[:, None]).any(2)
    return {"off_road": off_corners.any(-1), "collision": collision, "off_road_corners": off_corners}
