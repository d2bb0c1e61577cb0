"""Sensors and targets: what the car sees (front camera, roof LiDAR histogram, ego status)
and the BEV semantic maps the planner is supervised with, rendered from a scene's world.

The sensors read ``world`` (they simulate what the car would see); the planner reads only
the ``obs`` they write. Image axes: see :mod:`idol_rl.sensors.config`.
"""

from idol_rl.sensors.bev import bev_grid, bev_targets, box_mask, future_steps, map_layer, scene_layer, stamp_ego
from idol_rl.sensors.blobs import SyntheticBlobs
from idol_rl.sensors.camera import camera_rays, render_camera
from idol_rl.sensors.config import BEVConfig, CameraConfig, LidarConfig, SensorConfig, SensorConfigError
from idol_rl.sensors.ego_status import ego_status
from idol_rl.sensors.features import (
    build_feature_cache,
    load_features,
    render_features,
    render_observation,
    sensor_config,
)
from idol_rl.sensors.grid import Grid, SensorInputError
from idol_rl.sensors.lidar import LidarScan, lidar_histogram, render_lidar, simulate_lidar

__all__ = [
    "BEVConfig", "CameraConfig", "Grid", "LidarConfig", "LidarScan", "SensorConfig", "SensorConfigError", "SensorInputError",
    "bev_grid", "bev_targets", "box_mask", "build_feature_cache", "camera_rays", "ego_status", "future_steps",
    "lidar_histogram", "load_features", "map_layer", "render_camera", "render_features", "render_lidar", "render_observation", "scene_layer",
    "sensor_config", "simulate_lidar", "stamp_ego", "SyntheticBlobs",
]
