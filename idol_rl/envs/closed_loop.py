"""``idol_rl/DriveClosedLoop-v0``: reactive closed loop on the embedded highway world, which
NAVSIM does not offer.

Each step the policy sees the camera, LiDAR and ego status and returns a plan (8 poses at
0.5 s, current rear-axle frame). The plan is tracked by the scorer's own LQR + bicycle
tracker; the ego executes the first 0.5 s of it in highway-env while IDM/MOBIL traffic
reacts to where it actually is; then it replans. The step reward is the plan's EPDMS (v2,
EC against the previous plan) scored on the world as it then unfolds with the ego following
that plan (a copy of the world is rolled 5 s ahead), so traffic reactions are part of the
score. The episode ends on contact or leaving the drivable area (``terminated``) or after
``max_steps`` plans (``truncated``); ``info`` carries every sub-metric, and at the end the
collision count and the route completion.
"""

from __future__ import annotations

import copy
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from idol_rl.data import keys as K
from idol_rl.data.keys import Family, Split
from idol_rl.envs.drive import (
    RENDER_METADATA,
    check_plan,
    check_render_mode,
    observation_space,
    observe,
    plan_space,
    render_frame,
)


class DriveClosedLoopEnv(gym.Env):
    """Reactive closed-loop driving in the embedded highway world.

    Args:
        split: split whose scene seeds start the episodes.
        families: restrict to these scenario families (names or Family values).
        world_seed: base seed of the scenes.
        num_scenes: episodes start from scene indices 0 .. num_scenes - 1.
        max_steps: plans per episode (0.5 s each).
        sensors: an ``idol_rl.sensors.SensorConfig``.
        version: scorer version of the step reward ("v2": EPDMS with EC; "v1": PDMS).
        render_mode: None or "rgb_array": :meth:`render` returns the bird's-eye frame [H, W, 3]
            uint8 of the world now (the traffic where it really is) with what remains of the
            last plan; one frame per 0.5 s (``metadata["render_fps"]`` 2).
    """

    metadata = RENDER_METADATA

    def __init__(self, split: str = "test", families=None, world_seed: int = 0, num_scenes: int = 100_000,
                 max_steps: int = 16, sensors=None, version: str = "v2", render_mode: str | None = None):
        from idol_rl.sensors import SensorConfig
        from idol_rl.sim import PDMScorer
        from idol_rl.worlds.highway import SceneConfig

        self.render_mode = check_render_mode(render_mode)
        if max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        self.split = Split[split.upper()] if isinstance(split, str) else Split(split)
        self.families = None if families is None else [Family[f.upper()] if isinstance(f, str) else Family(f) for f in families]
        self.world_seed, self.num_scenes, self.max_steps = int(world_seed), int(num_scenes), int(max_steps)
        self.sensors = (sensors or SensorConfig()).validate()
        self.version = version
        self.scorer = PDMScorer(version)
        self.scene_config = SceneConfig()
        self.observation_space = observation_space(self.sensors)
        self.action_space = plan_space()
        self.live = None
        self._obs_scene = None
        self._last_reward: float | None = None

    # -- logs ---------------------------------------------------------------------------
    def _record(self) -> None:
        pos, head, vel = self.live.state()
        self._history.append((pos, head, vel))
        self._targets.append(self.live.ego.target_lane_index)

    def _scene(self, future: list | None) -> tuple[dict[str, np.ndarray], Any]:
        """Scene arrays at the current time: the recorded past, and either a simulated
        future (list of states) or a constant-velocity one (for observations only)."""
        from idol_rl.worlds.highway.scene import export_scene

        past = list(self._history)
        if future is None:
            pos, head, vel = past[-1]
            future = [(pos + vel * K.DT * (i + 1), head, vel) for i in range(K.NUM_FUTURE)]
        log = past + future
        pos = np.stack([p for p, _, _ in log], 1)
        head = np.stack([h for _, h, _ in log], 1)
        vel = np.stack([v for _, _, v in log], 1)
        return export_scene(self.live, pos, head, vel, list(self._targets), list(self.live.ego.route or []), self.live.time)

    def _observe(self, arrays) -> dict[str, np.ndarray]:
        from idol_rl.worlds.highway import to_tensordict

        self._obs_scene = scene = to_tensordict(arrays)
        return observe(scene, self.sensors)

    # -- gymnasium ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        from idol_rl.worlds.highway import scene_family, scene_seed
        from idol_rl.worlds.highway.scene import LiveWorld

        super().reset(seed=seed)
        options = options or {}
        index = int(options["scene_index"]) if "scene_index" in options else int(self.np_random.integers(self.num_scenes))
        family = scene_family(self.world_seed, self.split, index, self.families)
        self.live = LiveWorld(scene_seed(self.world_seed, self.split, index), family, self.split, self.scene_config)
        self._history = deque(maxlen=K.NUM_PAST + 1)
        self._targets: list[tuple] = []
        warm = int(round(self.scene_config.warmup_s / K.DT))
        for k in range(warm + K.NUM_PAST + 1):
            if k >= warm:
                self._record()
            else:
                self._targets.append(self.live.ego.target_lane_index)
            if k < warm + K.NUM_PAST:
                self.live.advance()
        arrays, ctx = self._scene(None)
        self._frame = ctx.frame
        self._previous_plan_world = None
        self._last_reward = None
        self._steps = 0
        self._collisions = 0
        route = arrays["world.route.centerline"][arrays["world.route.valid"]].astype(np.float64)
        self._route_world = route @ ctx.frame.rot + ctx.frame.origin  # back to world coordinates
        self._route_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self._route_world, axis=0), axis=1))])
        self._route_start = self._arc_of(self._rear_world())
        limit = float(arrays["world.route.speed_limit"][arrays["world.route.valid"]][0])
        self._route_goal = min(self._route_arc[-1] - self._route_start, limit * self.max_steps * K.PLAN_DT)
        obs = self._observe(arrays)
        info = {"scene_index": index, "family": int(family)}
        return {k: v.copy() for k, v in obs.items()}, info

    def _rear_world(self) -> np.ndarray:
        ego = self.live.ego
        return ego.position - K.EGO_REAR_AXLE_TO_CENTER * np.array([np.cos(ego.heading), np.sin(ego.heading)])

    def _arc_of(self, p: np.ndarray) -> float:
        return float(self._route_arc[int(np.argmin(np.linalg.norm(self._route_world - p, axis=1)))])

    def _to_world(self, states: np.ndarray, frame) -> np.ndarray:
        """Tracker states [T, 11] (current frame) -> world (x, y, heading, speed) [T, 4]."""
        xy = states[:, :2] @ frame.rot + frame.origin
        heading = states[:, 2] + frame.heading
        return np.concatenate([xy, heading[:, None], states[:, 3:4]], 1)

    @staticmethod
    def _in_frame(poses_world: np.ndarray, frame) -> torch.Tensor:
        """World poses (x, y, heading) [T, 3] in a scene's current rear-axle frame: [T, 3] float32."""
        xy = frame.points(poses_world[:, :2])
        return torch.as_tensor(np.concatenate([xy, (poses_world[:, 2] - frame.heading)[:, None]], 1), dtype=torch.float32)

    def render(self):
        """With ``render_mode="rgb_array"``, the bird's-eye frame [H, W, 3] uint8 of the world now:
        the map, every object where it really is (no tracks: the future is not known yet), and
        the last plan from where the ego now is (its first 0.5 s executed); None without a
        render mode."""
        if self.render_mode is None:
            return None
        if self._obs_scene is None:
            return render_frame(None, {}, "", tracks=False)  # the error of a render before reset
        plans = {} if self._previous_plan_world is None else {"last plan": self._in_frame(self._previous_plan_world, self._frame)}
        title = f"t = {self._steps * K.PLAN_DT:.1f} s, plan {self._steps}"
        if self._last_reward is not None:
            title += f", {self.scorer.aggregate_key.upper()} {self._last_reward:.2f}"
        return render_frame(self._obs_scene, plans, title, tracks=False)

    def step(self, action):
        if self.live is None:
            raise RuntimeError("DriveClosedLoopEnv.step() called before reset()")
        plan = check_plan(action, self.action_space)
        frame = self._frame
        # track the plan from the ego's logged state, exactly as the scorer does
        states = self.scorer.simulate(self._obs_scene.unsqueeze(0), plan[None, None].to(torch.float32))[0, 0]
        world_states = self._to_world(states.double().numpy(), frame)  # [41, 4], t = 0 .. 4 s
        tail = [world_states[-1]]
        for _ in range(K.NUM_FUTURE - 40):  # beyond the plan: hold heading and speed
            x, y, h, v = tail[-1]
            tail.append(np.array([x + v * K.DT * np.cos(h), y + v * K.DT * np.sin(h), h, v]))
        replay = [tuple(s) for s in world_states[1:]] + [tuple(s) for s in tail[1:]]
        # score on a copy of the world rolled 5 s ahead with the ego following the plan
        ahead = copy.deepcopy(self.live)
        ahead.ego.replay = deque(replay)
        future = []
        for _ in range(K.NUM_FUTURE):
            ahead.advance()
            future.append(ahead.state())
        arrays, _ = self._scene(future)
        from idol_rl.worlds.highway import expert_quality, to_tensordict

        scene = to_tensordict(arrays)
        previous = None
        if self._previous_plan_world is not None and self.version == "v2":
            previous = self._in_frame(self._previous_plan_world, frame)[None]  # at t = 0.0 .. 3.5 s now
        out = self.scorer(scene.unsqueeze(0), plan[None, None], previous_trajectory=previous)[0, 0]
        info = {name: float(out[name]) for name in self.scorer.metric_keys}
        info[self.scorer.aggregate_key] = reward = float(out[self.scorer.aggregate_key])
        flags = expert_quality(arrays, horizon_steps=K.PLAN_STRIDE)  # what the ego really drives next
        # execute the first 0.5 s in the real world (the copy did the same, deterministically)
        self.live.ego.replay = deque(replay[: K.PLAN_STRIDE])
        for _ in range(K.PLAN_STRIDE):
            self.live.advance()
            self._record()
        self.live.ego.replay = None
        plan_world = np.concatenate([plan.double().numpy()[:, :2] @ frame.rot + frame.origin,
                                     (plan.double().numpy()[:, 2] + frame.heading)[:, None]], 1)
        self._previous_plan_world = plan_world
        self._last_reward = reward
        self._steps += 1
        self._collisions += int(flags["collision"])
        terminated = bool(flags["collision"] or flags["offroad"])
        truncated = not terminated and self._steps >= self.max_steps
        arrays, ctx = self._scene(None)
        self._frame = ctx.frame
        obs = self._observe(arrays)
        info.update(collision=flags["collision"], offroad=flags["offroad"], step=self._steps)
        if terminated or truncated:
            done_m = self._arc_of(self._rear_world()) - self._route_start
            info["route_completion"] = float(np.clip(done_m / max(self._route_goal, 1.0), 0.0, 1.0))
            info["collisions"] = self._collisions
        return {k: v.copy() for k, v in obs.items()}, reward, terminated, truncated, info
