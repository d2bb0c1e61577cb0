"""("obs", "ego_status"): what the car knows of its own state, NAVSIM's 8 numbers."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from idol_rl.data.keys import CURRENT_INDEX, EGO_STATUS_DIM, NUM_LOG, DrivingCommand
from idol_rl.sensors.grid import SensorInputError


def ego_status(scenes: TensorDictBase) -> torch.Tensor:
    """Driving command one-hot (left, straight, right, unknown), rear-axle velocity (2, m/s)
    and acceleration (2, m/s^2) in the ego body frame at t = 0, as NAVSIM's TransFuser
    feature builder stacks them.

    Reads ("world", "route", "command") and ("world", "ego", "velocity" / "acceleration") at
    log index CURRENT_INDEX, for scenes of any batch shape [*B]; returns [*B, 8] float32.
    """
    batch = tuple(scenes.batch_size)
    need = {("world", "route", "command"): (), ("world", "ego", "velocity"): (NUM_LOG, 2), ("world", "ego", "acceleration"): (NUM_LOG, 2)}
    for key, shape in need.items():
        if key not in scenes.keys(include_nested=True, leaves_only=True):
            raise SensorInputError(f"ego_status: scene lacks key '{'.'.join(key)}' (expected shape {list(batch + shape)})")
        got = tuple(scenes.get(key).shape)
        if got != batch + shape:
            raise SensorInputError(f"ego_status: key '{'.'.join(key)}' expected shape {list(batch + shape)}, got {list(got)}")
    command = scenes.get(("world", "route", "command")).as_subclass(torch.Tensor).long()
    if ((command < 0) | (command >= len(DrivingCommand))).any():
        raise SensorInputError(f"ego_status: ('world', 'route', 'command') must hold DrivingCommand values 0..{len(DrivingCommand) - 1}")
    onehot = F.one_hot(command, len(DrivingCommand)).float()  # [*B, 4]
    v = scenes.get(("world", "ego", "velocity"))[..., CURRENT_INDEX, :].float()  # [*B, 2]
    a = scenes.get(("world", "ego", "acceleration"))[..., CURRENT_INDEX, :].float()  # [*B, 2]
    out = torch.cat([onehot, v.as_subclass(torch.Tensor), a.as_subclass(torch.Tensor)], -1)  # [*B, 8]
    assert out.shape[-1] == EGO_STATUS_DIM
    return out
