"""Closed-loop episodes as animations: the ego replanning every 0.5 s while the traffic reacts.

:func:`record_episode` drives one episode of :class:`idol_rl.envs.DriveClosedLoopEnv` (made
with ``render_mode="rgb_array"``) with a policy and keeps the environment's own render after
the reset and after every plan (:func:`idol_rl.viz.drive_frame`: the world as it really is,
and what remains of the last plan); :func:`write_animation` writes frames as a GIF
(imageio), atomically; :func:`episode_animation` does both. :func:`planner_policy` turns an
:class:`idol_rl.modules.IDOLPlanner` into such a policy.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from idol_rl.viz.common import write_public

Policy = Callable[[dict[str, np.ndarray]], np.ndarray]


@dataclass
class Episode:
    """One recorded episode: ``frames`` (RGB [H, W, 3] uint8: after the reset, then after each
    plan), ``rewards`` (the step rewards, one per plan), ``info`` (the last step's info: the
    sub-metrics, and at the end ``route_completion`` and ``collisions``), ``terminated``."""

    frames: list[np.ndarray]
    rewards: list[float] = field(default_factory=list)
    info: dict = field(default_factory=dict)
    terminated: bool = False


def planner_policy(planner) -> Policy:
    """An observation -> plan [8, 3] policy of a planner: its selected trajectory
    ("plan", "selected") in eval mode, without gradients."""
    planner.eval()

    def policy(obs: dict[str, np.ndarray]) -> np.ndarray:
        batch = TensorDict({"obs": {k: torch.as_tensor(np.asarray(obs[k]))[None] for k in ("camera", "lidar", "ego_status")}},
                           batch_size=[1])
        with torch.no_grad():
            return planner(batch).get(("plan", "selected"))[0].float().numpy()

    return policy


def record_episode(env, policy: Policy, *, scene_index: int | None = None, seed: int | None = None) -> Episode:
    """Drive one episode of a closed-loop environment with ``policy`` until it terminates or
    truncates, rendering after the reset and after every plan. ``scene_index`` starts it from
    that scene's seed (else the environment draws one with ``seed``)."""
    if getattr(env, "render_mode", None) != "rgb_array":
        raise ValueError(f"record_episode: the environment must be made with render_mode='rgb_array', "
                         f"got render_mode={getattr(env, 'render_mode', None)!r}")
    options = None if scene_index is None else {"scene_index": int(scene_index)}
    obs, info = env.reset(seed=seed, options=options)
    episode = Episode(frames=[env.render()], info=dict(info))
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        episode.frames.append(env.render())
        episode.rewards.append(float(reward))
        episode.info, episode.terminated = dict(info), bool(terminated)
        done = terminated or truncated
    return episode


def write_animation(frames: list[np.ndarray], path: str | os.PathLike, *, fps: float = 2.0) -> Path:
    """Write RGB frames [H, W, 3] uint8 (all of one size) as a looping GIF at ``fps`` frames per
    second (2: real time for one plan per 0.5 s), atomically; returns the path."""
    import imageio.v3 as iio

    if not frames:
        raise ValueError("write_animation: no frames")
    shapes = {np.asarray(f).shape for f in frames}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[2] != 3:
        raise ValueError(f"write_animation: frames must be RGB [H, W, 3] of one size, got shapes {sorted(shapes)}")
    if fps <= 0:
        raise ValueError(f"write_animation: fps must be positive, got {fps}")
    buf = io.BytesIO()
    iio.imwrite(buf, np.stack([np.asarray(f, dtype=np.uint8) for f in frames]), extension=".gif", duration=1000.0 / fps, loop=0)
    return write_public(path, buf.getvalue())


def episode_animation(env, policy: Policy, path: str | os.PathLike, *, scene_index: int | None = None, seed: int | None = None,
                      fps: float | None = None) -> tuple[Path, Episode]:
    """:func:`record_episode` then :func:`write_animation` at the environment's
    ``metadata["render_fps"]`` (unless ``fps``); returns the GIF's path and the episode."""
    episode = record_episode(env, policy, scene_index=scene_index, seed=seed)
    rate = float(fps if fps is not None else env.metadata.get("render_fps", 2))
    return write_animation(episode.frames, path, fps=rate), episode
