"""Gymnasium environments of idol-rl (registered on import) and their TorchRL wrappers.

- ``idol_rl/Drive-v0``: one-step NAVSIM-style non-reactive evaluation (:class:`DriveEnv`).
- ``idol_rl/DriveClosedLoop-v0``: reactive closed loop with replanning every 0.5 s
  (:class:`DriveClosedLoopEnv`).

Both take ``render_mode="rgb_array"``: ``render()`` returns the bird's-eye frame [H, W, 3]
uint8 (:func:`idol_rl.viz.drive_frame`), so gymnasium's RecordVideo and TorchRL's
``GymEnv(..., from_pixels=True)`` / VideoRecorder can record episodes.
"""

import gymnasium as gym

from idol_rl.envs.closed_loop import DriveClosedLoopEnv
from idol_rl.envs.drive import DriveEnv, check_plan, observation_space, plan_space
from idol_rl.envs.torchrl import make_drive_env

DRIVE_ID = "idol_rl/Drive-v0"
CLOSED_LOOP_ID = "idol_rl/DriveClosedLoop-v0"

if DRIVE_ID not in gym.registry:
    gym.register(id=DRIVE_ID, entry_point="idol_rl.envs.drive:DriveEnv")
if CLOSED_LOOP_ID not in gym.registry:
    gym.register(id=CLOSED_LOOP_ID, entry_point="idol_rl.envs.closed_loop:DriveClosedLoopEnv")

__all__ = ["CLOSED_LOOP_ID", "DRIVE_ID", "DriveClosedLoopEnv", "DriveEnv", "check_plan", "make_drive_env", "observation_space", "plan_space"]
