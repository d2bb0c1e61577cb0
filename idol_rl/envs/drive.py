"""``idol_rl/Drive-v0``: one-step, NAVSIM-style non-reactive evaluation as a gymnasium env.

``reset()`` picks a scene (from a dataset folder, or generated on the fly by the embedded
highway world), and returns what the car sees: the front camera, the LiDAR histogram and
the ego status. The action is a plan: 8 rear-axle poses (x, y, heading) at t = 0.5 .. 4.0 s
in the current rear-axle frame. ``step()`` scores it with :class:`idol_rl.sim.PDMScorer`
against the logged (non-reactive) world and ends the episode: reward = PDMS (v1) or EPDMS
(v2), ``terminated=True``, ``info`` = every sub-metric.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDictBase

from idol_rl.data import keys as K
from idol_rl.data.keys import Split

#: Bounds of the action box: generous, a plan beyond them is not a plan of this horizon.
PLAN_LOW = np.array([-100.0, -100.0, -2 * np.pi], dtype=np.float32)
PLAN_HIGH = np.array([200.0, 100.0, 2 * np.pi], dtype=np.float32)


def observation_space(sensors) -> spaces.Dict:
    """The Dict space of camera [3, H, W] uint8, lidar [1, H, W] float and ego_status [8]."""
    h_cam, w_cam = sensors.camera.size
    side = int(round(2 * sensors.lidar.range_m * sensors.lidar.pixels_per_m))
    return spaces.Dict({
        "camera": spaces.Box(0, 255, (3, h_cam, w_cam), np.uint8),
        "lidar": spaces.Box(0.0, 1.0, (1, side, side), np.float32),
        # command one-hot in [0, 1]; velocity and acceleration unbounded (a wild plan in
        # closed loop can produce any of them)
        "ego_status": spaces.Box(np.array([0, 0, 0, 0, -np.inf, -np.inf, -np.inf, -np.inf], np.float32),
                                 np.array([1, 1, 1, 1, np.inf, np.inf, np.inf, np.inf], np.float32), dtype=np.float32),
    })


def observe(scene: TensorDictBase, sensors, features: TensorDictBase | None = None) -> dict[str, np.ndarray]:
    """The observation dict of one scene: camera and LiDAR from its feature-cache row when
    given, else rendered (``idol_rl.sensors.render_observation``); the ego status the world
    wrote. Arrays are copies: TorchRL's GymEnv rewrites the dict it is handed."""
    if features is None:
        from idol_rl.sensors import render_observation

        features = render_observation(scene, sensors)
    return {"camera": np.array(features["obs", "camera"], dtype=np.uint8),
            "lidar": np.array(features["obs", "lidar"], dtype=np.float32),
            "ego_status": np.array(scene["obs", "ego_status"], dtype=np.float32)}


#: what both environments render: ``rgb_array`` (the bird's-eye frame of :func:`idol_rl.viz.drive_frame`),
#: at the replanning rate of the closed loop (one plan per 0.5 s)
RENDER_METADATA = {"render_modes": ["rgb_array"], "render_fps": 2}


def check_render_mode(render_mode: str | None) -> str | None:
    """``render_mode`` if the environments know it (None or "rgb_array"), else a ValueError."""
    if render_mode is not None and render_mode not in RENDER_METADATA["render_modes"]:
        raise ValueError(f"render_mode={render_mode!r}: expected None or one of {RENDER_METADATA['render_modes']}")
    return render_mode


def render_frame(scene: TensorDictBase | None, plans: dict[str, torch.Tensor], title: str, *, tracks: bool) -> np.ndarray:
    """The ``rgb_array`` render of a scene: [H, W, 3] uint8 (:func:`idol_rl.viz.drive_frame_rgb`)."""
    if scene is None:
        raise RuntimeError("render() called before reset(): there is no scene to draw")
    from idol_rl.viz.frame import drive_frame_rgb

    return drive_frame_rgb(scene, plans, title=title, tracks=tracks)


def plan_space() -> spaces.Box:
    return spaces.Box(np.tile(PLAN_LOW, (K.PLAN_STEPS, 1)), np.tile(PLAN_HIGH, (K.PLAN_STEPS, 1)), dtype=np.float32)


def check_plan(action, space: spaces.Box) -> torch.Tensor:
    """The action as a float tensor [8, 3]; a clear error for a wrong shape or NaN / inf."""
    plan = np.asarray(action, dtype=np.float32)
    if plan.shape != space.shape:
        raise ValueError(f"action: expected a plan of shape {list(space.shape)} (x, y, heading at t = 0.5 .. 4.0 s), "
                         f"got shape {list(plan.shape)}")
    bad = ~np.isfinite(plan)
    if bad.any():
        raise ValueError(f"action: {int(bad.sum())} non-finite values (NaN or inf) in the plan")
    return torch.from_numpy(plan.copy())


class DriveEnv(gym.Env):
    """One scene per episode, one plan per scene, scored by NAVSIM's metrics.

    Args:
        dataset: a dataset folder (``idol-rl generate``); with a feature cache next to it
            (``idol-rl features``) nothing is rendered at run time. ``None``: scenes are
            generated on the fly by the highway world.
        split: split to generate on the fly (ignored with a dataset).
        version: "v1" (reward = PDMS) or "v2" (reward = EPDMS, with the human filter).
        sensors: an ``idol_rl.sensors.SensorConfig`` (default: the paper's sizes).
        world_seed: base seed of on-the-fly scenes.
        num_scenes: on-the-fly scenes are drawn from indices 0 .. num_scenes - 1.
        render_mode: None or "rgb_array": :meth:`render` returns the scene's bird's-eye frame
            [H, W, 3] uint8 with its logged object tracks and, after :meth:`step`, the plan.
    """

    metadata = RENDER_METADATA

    def __init__(self, dataset: str | os.PathLike | None = None, split: str = "test", version: str = "v1",
                 sensors=None, world_seed: int = 0, num_scenes: int = 100_000, render_mode: str | None = None):
        from idol_rl.sensors import SensorConfig
        from idol_rl.sim import PDMScorer

        self.render_mode = check_render_mode(render_mode)
        self.sensors = (sensors or SensorConfig()).validate()
        self.version = version
        self.scorer = PDMScorer(version, human_filter=version == "v2")
        self.split = Split[split.upper()] if isinstance(split, str) else Split(split)
        self.world_seed = int(world_seed)
        self.dataset = dataset
        self._scenes = self._features = None
        if dataset is not None:
            from idol_rl.data import load_scenes

            self._scenes = load_scenes(dataset)
            self._features = self._load_features(dataset)
            self.num_scenes = int(self._scenes.shape[0])
        else:
            if num_scenes <= 0:
                raise ValueError(f"num_scenes must be positive, got {num_scenes}")
            self.num_scenes = int(num_scenes)
        self.observation_space = observation_space(self.sensors)
        self.action_space = plan_space()
        self._scene: TensorDictBase | None = None
        self._obs: dict[str, np.ndarray] | None = None
        self._shown: tuple[TensorDictBase, dict[str, torch.Tensor], str] | None = None  # what render() draws

    def _load_features(self, dataset):
        from idol_rl.sensors import load_features

        try:
            return load_features(dataset, self.sensors)
        except (FileNotFoundError, ValueError):
            return None  # no cache (or another sensor configuration): render at reset

    # ----------------------------------------------------------------------------
    def scene(self, index: int) -> TensorDictBase:
        """Scene ``index`` (batch size []), from the dataset or the generator."""
        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene_index {index} is outside 0 .. {self.num_scenes - 1}")
        if self._scenes is not None:
            return self._scenes[index].to_tensordict()
        from idol_rl.worlds.highway import generate_scene

        return generate_scene(index, self.split, seed=self.world_seed)

    def _observe(self, index: int, scene: TensorDictBase) -> dict[str, np.ndarray]:
        return observe(scene, self.sensors, None if self._features is None else self._features[index])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        index = int(options["scene_index"]) if "scene_index" in options else int(self.np_random.integers(self.num_scenes))
        self._index = index
        self._scene = self.scene(index)
        self._obs = self._observe(index, self._scene)
        info = {"scene_index": index, "family": int(self._scene["meta", "family"]),
                "scene_seed": int(self._scene["meta", "seed"])}
        self._shown = (self._scene, {}, f"scene {index}")
        return {k: v.copy() for k, v in self._obs.items()}, info

    def step(self, action):
        if self._scene is None:
            raise RuntimeError("DriveEnv.step() called before reset()")
        plan = check_plan(action, self.action_space)
        out = self.scorer(self._scene.unsqueeze(0), plan[None, None])[0, 0]
        info = {name: float(out[name]) for name in self.scorer.metric_keys}
        key = self.scorer.aggregate_key
        info[key] = float(out[key])
        info["progress"] = float(out["progress"])
        info["scene_index"] = self._index
        reward = info[key]
        obs = {k: v.copy() for k, v in self._obs.items()}
        self._shown = (self._scene, {"plan": plan}, f"scene {self._index}, {key.upper()} {reward:.2f}")
        self._scene = None  # one plan per scene
        return obs, reward, True, False, info

    def render(self):
        """With ``render_mode="rgb_array"``, the bird's-eye frame [H, W, 3] uint8 of the episode's
        scene (after :meth:`step`, with the plan and its score); None without a render mode."""
        if self.render_mode is None:
            return None
        scene, plans, title = self._shown if self._shown is not None else (None, {}, "")
        return render_frame(scene, plans, title, tracks=True)
