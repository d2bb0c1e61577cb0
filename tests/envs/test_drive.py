"""idol_rl/Drive-v0: gymnasium contract, TorchRL wrapper, reward = the scorer's PDMS."""

from __future__ import annotations

import gc

import gymnasium as gym
import numpy as np
import pytest
import torch

import idol_rl.envs  # noqa: F401  (registers the ids)
from idol_rl.envs import DRIVE_ID, DriveEnv, make_drive_env
from idol_rl.sensors import BEVConfig, CameraConfig, LidarConfig, SensorConfig
from idol_rl.sim import PDMScorer

SMALL = SensorConfig(lidar=LidarConfig(pixels_per_m=1.0, azimuth_resolution_deg=2.0, num_beams=16),
                     camera=CameraConfig(size=(32, 96)), bev=BEVConfig())


@pytest.fixture(scope="module")
def env(small_dataset):
    env = gym.make(DRIVE_ID, dataset=str(small_dataset[0]), sensors=SMALL, disable_env_checker=True)
    yield env
    env.close()


def test_registered_on_import_and_spaces(env):
    assert DRIVE_ID in gym.registry
    obs, info = env.reset(seed=0)
    assert set(obs) == {"camera", "lidar", "ego_status"}
    assert obs["camera"].shape == (3, 32, 96) and obs["camera"].dtype == np.uint8
    assert obs["lidar"].shape == (1, 64, 64) and 0.0 <= obs["lidar"].min() and obs["lidar"].max() <= 1.0
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (8, 3)
    assert 0 <= info["scene_index"] < 24


def test_reward_is_the_scorers_pdms_for_the_same_plan(env):
    obs, info = env.reset(options={"scene_index": 4})
    scene = env.unwrapped.scene(4)
    plan = scene["expert", "trajectory"].numpy()
    _, reward, terminated, truncated, step_info = env.step(plan)
    expected = PDMScorer("v1")(scene.unsqueeze(0), torch.as_tensor(plan)[None, None])[0, 0]
    assert terminated and not truncated
    assert reward == pytest.approx(float(expected["pdms"]), abs=1e-6)
    for name in ("nc", "dac", "ep", "ttc", "comfort"):
        assert step_info[name] == pytest.approx(float(expected[name]), abs=1e-6)
    assert reward > 0.5, "the expert's own plan should score well"


def test_same_seed_same_scene(small_dataset):
    a = DriveEnv(dataset=small_dataset[0], sensors=SMALL)
    b = DriveEnv(dataset=small_dataset[0], sensors=SMALL)
    oa, ia = a.reset(seed=7)
    ob, ib = b.reset(seed=7)
    assert ia == ib and all(np.array_equal(oa[k], ob[k]) for k in oa)


@pytest.mark.parametrize("action,match", [
    (np.zeros((6, 3), np.float32), r"expected a plan of shape \[8, 3\].*got shape \[6, 3\]"),
    (np.full((8, 3), np.nan, np.float32), "24 non-finite values"),
])
def test_bad_actions_are_clear_errors(env, action, match):
    env.reset(seed=1)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_step_before_reset_and_bad_index(small_dataset):
    e = DriveEnv(dataset=small_dataset[0], sensors=SMALL)
    with pytest.raises(RuntimeError, match="before reset"):
        e.step(np.zeros((8, 3), np.float32))
    with pytest.raises(IndexError, match="scene_index 99"):
        e.reset(options={"scene_index": 99})


def test_gymnasium_env_checker(small_dataset):
    from gymnasium.utils.env_checker import check_env

    check_env(DriveEnv(dataset=small_dataset[0], sensors=SMALL, render_mode="rgb_array"))  # with its render check


def test_on_the_fly_scenes_without_a_dataset():
    e = DriveEnv(sensors=SMALL, split="val", num_scenes=10)
    obs, info = e.reset(seed=3)
    assert e.observation_space.contains(obs) and 0 <= info["scene_index"] < 10


def test_torchrl_wrapper_passes_check_env_specs(small_dataset):
    from torchrl.envs.utils import check_env_specs

    env = make_drive_env(dataset=str(small_dataset[0]), sensors=SMALL)
    check_env_specs(env, seed=0)
    td = env.rollout(3, break_when_any_done=False)
    assert td["next", "reward"].shape == (3, 1) and td["next", "done"].all()
    env.close()


def test_collector_with_two_workers_gathers_scored_steps(small_dataset):
    from functools import partial

    from torchrl.collectors import MultiSyncCollector

    make = partial(make_drive_env, dataset=str(small_dataset[0]), sensors=SMALL)
    collector = MultiSyncCollector([make, make], policy=None, frames_per_batch=4, total_frames=4)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
        del collector
        gc.collect()
    td = batches[0]
    rewards = td["next", "reward"].flatten()
    assert rewards.numel() == 4 and (rewards >= 0).all() and (rewards <= 1).all()
    assert td["next", "done"].all()


def test_rgb_array_render_draws_the_scene_and_the_plan(small_dataset):
    """render_mode="rgb_array": the scene's bird's-eye frame [H, W, 3] uint8 (the plan drawn after
    the step) that gymnasium's render check accepts (test_gymnasium_env_checker runs the whole
    checker with it), and TorchRL's GymEnv reads it as ``pixels`` (what its VideoRecorder records)."""
    from gymnasium.utils.passive_env_checker import env_render_passive_checker
    from matplotlib.colors import to_rgb

    from idol_rl.viz.frame import PLAN_COLOURS

    env = gym.make(DRIVE_ID, dataset=str(small_dataset[0]), sensors=SMALL, render_mode="rgb_array", disable_env_checker=True)
    assert env.metadata["render_modes"] == ["rgb_array"] and env.metadata["render_fps"] > 0
    env.reset(options={"scene_index": 4})
    env_render_passive_checker(env.unwrapped)
    before = env.render()
    assert before.shape == (480, 400, 3) and before.dtype == np.uint8
    env.step(env.unwrapped.scene(4)["expert", "trajectory"].numpy())
    after = env.render()
    plan = np.array(to_rgb(PLAN_COLOURS[0])) * 255
    count = [int((np.abs(f.astype(int) - plan) < 10).all(-1).sum()) for f in (before, after)]
    assert count[1] > count[0] + 100, count  # the plan (in the ego box's colour) is drawn after the step
    env.close()
    assert DriveEnv(dataset=small_dataset[0], sensors=SMALL).render() is None  # no render mode: nothing drawn
    with pytest.raises(RuntimeError, match="before reset"):
        DriveEnv(dataset=small_dataset[0], sensors=SMALL, render_mode="rgb_array").render()
    with pytest.raises(ValueError, match=r"render_mode='human': expected None or one of \['rgb_array'\]"):
        DriveEnv(dataset=small_dataset[0], sensors=SMALL, render_mode="human")
    pixels = make_drive_env(dataset=str(small_dataset[0]), sensors=SMALL, from_pixels=True, pixels_only=False)
    assert pixels.reset()["pixels"].shape == (480, 400, 3)
    pixels.close()
