"""The ego and object logs at 10 Hz from NAVSIM's 2 Hz frames.

Times: frame k of a 14-frame window is at t_k = -1.5 + 0.5 k s; log step j of the scene
contract at t = -1.5 + 0.1 j s (66 steps), so every 5th step is a frame and the others are
interpolated linearly in time, headings unwrapped first, as NAVSIM's metric caching does
(``MetricCacheProcessor._interpolate_gt_observation`` with ``StateInterpolator``: x, y,
heading, vx, vy of each track, linear, heading unwrapped; a track seen in one frame only is
held at that state at every step; outside a track's first / last frame it is absent).

Where this differs from NAVSIM, and why:

* NAVSIM interpolates the frames of t = 0 .. 4 s only; the scene contract holds -1.5 .. 5.0 s,
  so the tracks are interpolated over all 14 frames. At the steps t = 0 .. 4 s the two agree
  except for a track that NAVSIM sees in one frame of 0 .. 4 s but that also appears in a
  history frame or at 4.5 / 5.0 s (NAVSIM holds it still, idol-rl interpolates it).
* The ego between frames: NAVSIM's scorer reads the ego only at t = 0 (its start state) and
  its history for the v2 comfort terms, interpolated from the 2 Hz poses as here; the
  contract's 10 Hz ego velocity and acceleration are interpolated from the frames'
  ``ego_dynamic_state`` the same way, and the yaw rate is the derivative of the interpolated
  heading (NAVSIM's EgoState has yaw rate 0; the scorer sets it to 0 at the start anyway).
* Objects that are not agents (cones, barriers, signs, generic objects) get velocity 0, as
  NAVSIM builds them as StaticObjects without one.
"""

from __future__ import annotations

import numpy as np

from idol_rl.data import keys as K
from idol_rl.data.keys import AGENT_CLASSES, ObjectClass
from idol_rl.worlds.navsim import layout as L

#: log step of each frame of a window: 0, 5, ..., 65
FRAME_STEPS = np.arange(L.NUM_HISTORY_FRAMES + L.NUM_FUTURE_FRAMES) * K.PLAN_STRIDE
CURRENT_FRAME = L.NUM_HISTORY_FRAMES - 1
STEPS = np.arange(K.NUM_LOG)


def global_ego_poses(frames: list[dict]) -> np.ndarray:
    """[F, 3] global rear-axle poses (x, y, yaw; float64) of the frames."""
    return np.array([[*np.asarray(f["ego2global_translation"], np.float64)[:2], L.quaternion_yaw(f["ego2global_rotation"])]
                     for f in frames])


def interpolate(steps: np.ndarray, values: np.ndarray, at: np.ndarray = STEPS) -> np.ndarray:
    """Linear interpolation of ``values`` [F, D] given at log steps ``steps`` [F] (increasing)
    to the steps ``at``: a plain ``np.interp`` per column (no extrapolation is asked for)."""
    return np.stack([np.interp(at, steps, values[:, d]) for d in range(values.shape[1])], -1)


def ego_log(frames: list[dict], origin: np.ndarray) -> dict[str, np.ndarray]:
    """The contract's ``world.ego`` entries (float64) in the frame of ``origin`` (the current
    global rear-axle pose): pose [T, 3], velocity [T, 2], acceleration [T, 2], yaw_rate [T],
    steering_angle [T] (kinematic bicycle from the yaw rate, 0 below 0.5 m/s as the highway
    world does)."""
    poses = global_ego_poses(frames)
    xy = L.to_frame(poses[:, :2], origin)
    heading = np.unwrap(poses[:, 2] - origin[2])
    heading -= 2 * np.pi * np.round(heading[CURRENT_FRAME] / (2 * np.pi))  # 0 at t = 0
    pose = interpolate(FRAME_STEPS, np.concatenate([xy, heading[:, None]], -1))
    dyn = np.array([np.asarray(f["ego_dynamic_state"], np.float64) for f in frames])  # [F, 4]
    dyn = interpolate(FRAME_STEPS, dyn)
    yaw_rate = np.gradient(pose[:, 2], K.DT)
    speed = dyn[:, 0]
    moving = np.abs(speed) > 0.5
    steer = np.where(moving, np.arctan(yaw_rate * K.EGO_WHEELBASE / np.where(moving, speed, 1.0)), 0.0)
    return {"pose": pose, "velocity": dyn[:, :2], "acceleration": dyn[:, 2:], "yaw_rate": yaw_rate, "steering_angle": steer,
            "frame_pose": np.concatenate([xy, heading[:, None]], -1)}


def object_tracks(frames: list[dict], ego_frame_pose: np.ndarray, max_objects: int) -> dict[str, np.ndarray]:
    """The contract's ``world.objects`` entries (float64 / bool / int64) from the frames'
    ``anns``: every track interpolated to 10 Hz in the current rear-axle frame; the
    ``max_objects`` tracks nearest to the ego centre (minimum over the log, as the highway
    world keeps them) in that order. ``ego_frame_pose`` [F, 3] is the ego's pose at each
    frame in the current frame (boxes are given in the ego frame of their own frame)."""
    obs: dict[str, list] = {}
    for k, frame in enumerate(frames):
        anns = frame["anns"]
        boxes = np.asarray(anns["gt_boxes"], np.float64).reshape(-1, 7)
        velocity = np.asarray(anns["gt_velocity_3d"], np.float64).reshape(-1, 3)
        ego = ego_frame_pose[k]
        xy = L.from_frame(boxes[:, :2], ego)
        heading = boxes[:, 6] + ego[2]
        vel = L.rotate(velocity[:, :2], ego[2])
        for n, tok in enumerate(anns["track_tokens"]):
            cls = L.CLASS_NAMES[str(anns["gt_names"][n])]
            obs.setdefault(str(tok), []).append((FRAME_STEPS[k], xy[n], heading[n], vel[n], boxes[n, 3:6], cls))
    tracks = []
    for tok, seen in obs.items():
        steps = np.array([s[0] for s in seen])
        state = np.array([[*s[1], s[2], *s[3]] for s in seen])  # [F', 5] x, y, heading, vx, vy
        state[:, 2] = np.unwrap(state[:, 2])
        cls = seen[0][5]
        pose = np.zeros((K.NUM_LOG, 5))
        if len(seen) == 1:
            pose[:] = state[0]  # NAVSIM holds a track seen once at every step
            valid = np.ones(K.NUM_LOG, bool)
        else:
            valid = (STEPS >= steps[0]) & (STEPS <= steps[-1])
            pose[valid] = interpolate(steps, state, STEPS[valid])
        if cls not in AGENT_CLASSES:
            pose[:, 3:] = 0.0
        tracks.append((tok, pose, valid, seen[0][4], cls))
    ego_centre = ego_frame_centres(ego_frame_pose)
    dmin = [float(np.min(np.linalg.norm(p[v, :2] - ego_centre[v], axis=-1))) for _, p, v, _, _ in tracks]
    keep = [tracks[i] for i in np.argsort(dmin, kind="stable")[:max_objects]]
    m = max_objects
    out = {"pose": np.zeros((m, K.NUM_LOG, 3)), "velocity": np.zeros((m, K.NUM_LOG, 2)), "size": np.zeros((m, 3)),
           "class": np.zeros(m, np.int64), "is_agent": np.zeros(m, bool), "valid": np.zeros((m, K.NUM_LOG), bool)}
    for i, (_, pose, valid, size, cls) in enumerate(keep):
        out["pose"][i, valid, :2] = pose[valid, :2]
        out["pose"][i, valid, 2] = L.wrap(pose[valid, 2])
        out["velocity"][i, valid] = pose[valid, 3:]
        out["size"][i] = size
        out["class"][i] = int(cls)
        out["is_agent"][i] = ObjectClass(cls) in AGENT_CLASSES
        out["valid"][i] = valid
    out["num_tracks"] = len(tracks)
    return out


def ego_frame_centres(ego_frame_pose: np.ndarray) -> np.ndarray:
    """[T, 2] ego box centres (rear axle + 1.461 m forward) at 10 Hz, interpolated from the frames."""
    pose = interpolate(FRAME_STEPS, ego_frame_pose)
    return pose[:, :2] + K.EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
