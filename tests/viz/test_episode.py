"""Closed-loop episode animations: frames from the environment's own render, a GIF of one
frame per plan (plus the start), written atomically; bad input refused before anything is written."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from idol_rl.envs import DriveClosedLoopEnv
from idol_rl.viz.episode import episode_animation, record_episode, write_animation
from tests.envs.test_closed_loop import _cv_plan
from tests.envs.test_drive import SMALL


def test_episode_animation_has_a_frame_per_plan(tmp_path):
    env = DriveClosedLoopEnv(sensors=SMALL, max_steps=2, families=["highway_dense"], render_mode="rgb_array")
    path, episode = episode_animation(env, _cv_plan, tmp_path / "episode.gif", scene_index=2)
    assert len(episode.rewards) == 2 and not episode.terminated and "route_completion" in episode.info
    frames = iio.imread(path, index=None)
    assert frames.shape == (3, 480, 400, 3)  # after the reset and after each plan
    assert np.array_equal(frames[0], episode.frames[0]) or np.abs(frames[0].astype(int) - episode.frames[0]).mean() < 3  # palette
    assert not np.array_equal(frames[1], frames[2])  # the world moved
    assert iio.immeta(path)["duration"] == 500 and iio.immeta(path)["loop"] == 0  # real time: one plan per 0.5 s, looping
    assert [p.name for p in tmp_path.iterdir()] == ["episode.gif"] and path.stat().st_mode & 0o044 == 0o044


def test_bad_input_is_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        record_episode(DriveClosedLoopEnv(sensors=SMALL, max_steps=1), _cv_plan)
    frame = np.zeros((8, 6, 3), np.uint8)
    for frames, fps, says in (([], 2, "no frames"), ([frame, frame[:4]], 2, "of one size"), ([frame[..., 0]], 2, "RGB"),
                              ([frame], 0, "fps must be positive")):
        with pytest.raises(ValueError, match=says):
            write_animation(frames, tmp_path / "x.gif", fps=fps)
    assert list(tmp_path.iterdir()) == []
