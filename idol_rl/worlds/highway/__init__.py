"""The embedded default world, built on highway-env: scenario families, expert drivers,
signals, pedestrians and static objects, exported to the scene contract of idol_rl.data."""

from idol_rl.worlds.highway.generate import (
    FAMILY_WEIGHTS,
    generate_dataset,
    generate_scene,
    generate_scenes,
    scene_family,
    scene_seed,
    summarize,
    to_tensordict,
)
from idol_rl.worlds.highway.quality import expert_quality
from idol_rl.worlds.highway.scene import WORLD_VERSION, SceneConfig, SceneGenerationError, simulate_scene

__all__ = [
    "FAMILY_WEIGHTS", "WORLD_VERSION", "SceneConfig", "SceneGenerationError", "expert_quality", "generate_dataset",
    "generate_scene", "generate_scenes", "scene_family", "scene_seed", "simulate_scene", "summarize", "to_tensordict",
]
