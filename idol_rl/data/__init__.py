"""Scene contract (keys, shapes, validation) and on-disk datasets."""

from idol_rl.data.dataset import DatasetError, atomic_write, atomic_write_text, load_manifest, load_scenes, save_scenes
from idol_rl.data.keys import (
    ALL_KEYS,
    ALL_METRICS,
    CANDIDATE_KEYS,
    CURRENT_INDEX,
    DT,
    KEY_SPECS,
    METRICS_V1,
    METRICS_V2,
    NUM_BEV_CLASSES,
    NUM_LOG,
    PLAN_KEYS,
    PLAN_STEPS,
    SCENE_KEYS,
    SENSOR_KEYS,
    AreaKind,
    DrivingCommand,
    Family,
    KeySpec,
    LaneKind,
    ObjectClass,
    Split,
    describe,
)
from idol_rl.data.validate import SceneValidationError, validate

__all__ = [
    "ALL_KEYS", "ALL_METRICS", "NUM_BEV_CLASSES", "CANDIDATE_KEYS", "CURRENT_INDEX", "DT", "KEY_SPECS", "METRICS_V1", "METRICS_V2",
    "NUM_LOG", "PLAN_KEYS", "PLAN_STEPS", "SCENE_KEYS", "SENSOR_KEYS", "AreaKind", "DatasetError",
    "DrivingCommand", "Family", "KeySpec", "LaneKind", "ObjectClass", "SceneValidationError", "Split",
    "atomic_write", "atomic_write_text", "describe", "load_manifest", "load_scenes", "save_scenes", "validate",
]

from idol_rl.data.anchors import (  # noqa: E402
    AnchorError,
    anchor_coverage,
    anchor_tensor,
    build_anchors,
    kmeans,
    load_anchors,
    save_anchors,
)

__all__ += ["AnchorError", "anchor_coverage", "anchor_tensor", "build_anchors", "kmeans", "load_anchors", "save_anchors"]
