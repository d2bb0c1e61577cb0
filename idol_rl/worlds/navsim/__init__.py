"""The NAVSIM world: OpenScene log pickles and nuPlan GeoPackage maps, read into the scene
contract of :mod:`idol_rl.data.keys` (``idol-rl generate world=navsim``) and written from any
idol-rl dataset (``idol-rl export``). The GeoPackage needs the optional packages pyogrio and
shapely (``pip install 'idol-rl[navsim]'``); importing this package does not."""

from idol_rl.worlds.navsim.export import export_scenes, scene_origin
from idol_rl.worlds.navsim.logs import LogError, SceneFilter, load_log
from idol_rl.worlds.navsim.map_file import MapFileError
from idol_rl.worlds.navsim.map_reader import MapDataError, NavsimMap, Sizes
from idol_rl.worlds.navsim.reader import WORLD_VERSION, ReadReport, import_dataset, iter_scenes, read_scene

__all__ = ["WORLD_VERSION", "LogError", "MapDataError", "MapFileError", "NavsimMap", "ReadReport", "SceneFilter", "Sizes",
           "export_scenes", "import_dataset", "iter_scenes", "load_log", "read_scene", "scene_origin"]
