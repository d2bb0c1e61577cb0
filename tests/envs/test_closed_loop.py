"""idol_rl/DriveClosedLoop-v0: reactive closed loop with replanning, gymnasium and TorchRL."""

from __future__ import annotations

import gc

import gymnasium as gym
import numpy as np
import pytest

from idol_rl.envs import CLOSED_LOOP_ID, DriveClosedLoopEnv, make_drive_env
from tests.envs.test_drive import SMALL


def _cv_plan(obs, scale: float = 1.0) -> np.ndarray:
    v = float(obs["ego_status"][4]) * scale
    return np.stack([np.arange(1, 9) * 0.5 * v, np.zeros(8), np.zeros(8)], 1).astype(np.float32)


def test_registered_and_steps_until_truncation():
    env = gym.make(CLOSED_LOOP_ID, sensors=SMALL, max_steps=3, families=["highway_sparse"], disable_env_checker=True)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(_cv_plan(obs))
        assert 0.0 <= reward <= 1.0 and set(info) >= {"nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms"}
        if terminated:
            break
    assert terminated or truncated
    assert "route_completion" in info and 0.0 <= info["route_completion"] <= 1.0 and info["collisions"] >= 0


def test_ego_executes_the_plan_and_traffic_reacts():
    """Braking to a stop vs keeping speed: the ego ends where its plan says, and the car
    behind it (IDM) brakes too, which a log replay could not do."""
    runs = {}
    for name, scale in (("keep", 1.0), ("stop", 0.0)):
        env = DriveClosedLoopEnv(sensors=SMALL, max_steps=6, families=["highway_dense"])
        obs, _ = env.reset(seed=0, options={"scene_index": 2})
        start = env.live.ego.position.copy()
        for _ in range(6):
            plan = _cv_plan(obs, scale) if name == "keep" else np.zeros((8, 3), np.float32)
            obs, _, terminated, truncated, _ = env.step(plan)
            if terminated:
                break
        runs[name] = (np.linalg.norm(env.live.ego.position - start), env.live.state()[0][1:].copy())
    assert runs["stop"][0] < 0.5 * runs["keep"][0]
    moved = np.linalg.norm(runs["keep"][1] - runs["stop"][1], axis=1)
    assert moved.max() > 0.5, "no other vehicle reacted to the ego"


def test_same_seed_same_episode():
    rewards = []
    for _ in range(2):
        env = DriveClosedLoopEnv(sensors=SMALL, max_steps=2)
        obs, _ = env.reset(seed=5)
        rewards.append([env.step(_cv_plan(obs))[1] for _ in range(1)])
    assert rewards[0] == rewards[1]


def test_bad_input():
    env = DriveClosedLoopEnv(sensors=SMALL, max_steps=2)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros((8, 3), np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"got shape \[8\]"):
        env.step(np.zeros(8, np.float32))
    with pytest.raises(ValueError, match="max_steps must be positive"):
        DriveClosedLoopEnv(max_steps=0)


def test_gymnasium_checker_and_torchrl_specs():
    from gymnasium.utils.env_checker import check_env
    from torchrl.envs.utils import check_env_specs

    check_env(DriveClosedLoopEnv(sensors=SMALL, max_steps=2, families=["curved"]), skip_render_check=True)
    env = make_drive_env(CLOSED_LOOP_ID, sensors=SMALL, max_steps=2, families=["curved"])
    check_env_specs(env, seed=0)
    env.close()


def test_collector_with_two_workers():
    from functools import partial

    from torchrl.collectors import MultiSyncCollector

    make = partial(make_drive_env, CLOSED_LOOP_ID, sensors=SMALL, max_steps=2, families=["merge"])
    collector = MultiSyncCollector([make, make], policy=None, frames_per_batch=4, total_frames=4)
    try:
        td = next(iter(collector))
    finally:
        collector.shutdown()
        del collector
        gc.collect()
    rewards = td["next", "reward"].flatten()
    assert rewards.numel() == 4 and (rewards >= 0).all() and (rewards <= 1).all()


def test_rgb_array_render_shows_the_world_now():
    """The closed loop's render after the reset and after a plan: frames of one size that
    gymnasium's render check accepts, the second showing the world 0.5 s later."""
    from gymnasium.utils.passive_env_checker import env_render_passive_checker

    env = DriveClosedLoopEnv(sensors=SMALL, max_steps=2, families=["highway_dense"], render_mode="rgb_array")
    assert env.metadata["render_fps"] == 2  # one plan per 0.5 s
    with pytest.raises(RuntimeError, match="before reset"):
        env.render()
    obs, _ = env.reset(seed=0, options={"scene_index": 2})
    first = env_render_passive_checker(env)
    env.step(_cv_plan(obs))
    second = env.render()
    assert first.shape == second.shape == (480, 400, 3) and first.dtype == second.dtype == np.uint8
    assert not np.array_equal(first, second)
    with pytest.raises(ValueError, match="render_mode"):
        DriveClosedLoopEnv(sensors=SMALL, render_mode="human")
