"""Gymnasium environments of idol-rl (registered on import) and their TorchRL wrappers.

- ``idol_rl/Drive-v0``: one-step NAVSIM-style non-reactive evaluation (:class:`DriveEnv`).
"""

import gymnasium as gym

from idol_rl.envs.drive import DriveEnv, check_plan, observation_space, plan_space
from idol_rl.envs.torchrl import make_drive_env

DRIVE_ID = "idol_rl/Drive-v0"

if DRIVE_ID not in gym.registry:
    gym.register(id=DRIVE_ID, entry_point="idol_rl.envs.drive:DriveEnv")

__all__ = ["DRIVE_ID", "DriveEnv", "check_plan", "make_drive_env", "observation_space", "plan_space"]
