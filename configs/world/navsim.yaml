# The NAVSIM world (idol_rl.worlds.navsim): OpenScene log pickles and nuPlan GeoPackage maps
# read into the scene contract.  Needs `pip install 'idol-rl[navsim]'` (pyogrio, shapely).
#   idol-rl generate world=navsim split=test num_scenes=null out=runs/datasets/navtest \
#     world.scene_filter=$NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/scene_filter/navtest.yaml
# With world=navsim, generate reads split (meta.split and the default log folder), num_scenes
# (at most that many scenes; null = all), out, overwrite and progress; seed and workers are
# the highway world's (scenes are read in one process).
name: navsim
data_root: ${oc.env:OPENSCENE_DATA_ROOT,null}   # holds navsim_logs/<log_folder>/*.pkl
maps_root: ${oc.env:NUPLAN_MAPS_ROOT,null}      # holds <location>/<version>/map.gpkg
log_folder: null      # navsim_logs/<log_folder>; null = the split name (NAVSIM's are trainval, test, mini)
scene_filter: null    # a NAVSIM scene-filter YAML (frame_interval, has_route, max_scenes, log_names, tokens); its keys win
frame_interval: null  # frames between scene starts; null = NAVSIM's default, the window length (14)
has_route: true       # drop scenes whose current frame has no roadblock ids (NAVSIM's default)
on_error: raise       # raise | skip: a bad log or scene (missing, truncated, unknown map id) stops the read, or is skipped and listed in the manifest
sensors: ignore       # ignore | require: the current frame's LiDAR and CAM_L0 / F0 / R0 files (TransFuser's) must exist under <data_root>/sensor_blobs/<log_folder> (not read yet)
scene:                # idol_rl.worlds.navsim.Sizes: array sizes and map crop (the highway world's defaults)
  max_objects: 32
  max_lane_segments: 256
  segment_points: 41
  point_spacing: 0.5
  max_areas: 24
  area_vertices: 64
  max_lights: 12
  route_points: 640
  route_behind: 30.0
  map_behind: 60.0
  map_ahead: 200.0
  map_side: 100.0
