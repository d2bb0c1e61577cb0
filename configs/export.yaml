# idol-rl export: write the scenes of an idol-rl dataset in NAVSIM's layout (log pickles at
# 2 Hz, a nuPlan GeoPackage map), readable by `idol-rl generate world=navsim` and by NAVSIM's
# SceneLoader. Needs `pip install 'idol-rl[navsim]'`.
# Every key is read; an unknown key is an error.  Example:
#   idol-rl export dataset=runs/datasets/highway_test out=runs/navsim_export
#   idol-rl generate world=navsim world.data_root=runs/navsim_export \
#     world.maps_root=runs/navsim_export/maps split=test num_scenes=null out=runs/datasets/highway_test_back
dataset: ???          # dataset folder written by `idol-rl generate`
out: ???              # export root: navsim_logs/<split>/, maps/<location>/<map_version>/map.gpkg
split: null           # log folder name; null = the dataset's split (train, val, test, hard)
location: us-nv-las-vegas-strip  # map location of the logs (NAVSIM accepts only nuPlan's four city names)
map_version: idol-highway-1      # the map's <version> folder, recorded in maps/nuplan-maps-v1.0.json
sensor_blobs: false   # render the current frame's LiDAR (PCD) and front cameras CAM_L0 / F0 / R0 (JPEG, what TransFuser reads) into sensor_blobs/<split>/
overwrite: false      # replace an existing export folder (only one idol-rl wrote)
