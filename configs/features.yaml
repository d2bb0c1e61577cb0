# idol-rl features: render camera, LiDAR and BEV targets of every scene of a dataset into
# DATASET/features (memory-mapped), so that training never renders. Every key is read
# (idol_rl/sensors/config.py documents each field); an unknown key is an error. Example:
#   idol-rl features dataset=runs/datasets/highway_train
# Sizes are the paper's (NAVSIM TransFuser); for model/idol_small use
#   camera.size=[32,128] lidar.pixels_per_m=1.0 bev.resolution_m=1.0
# NAVSIM scenes (`idol-rl generate world=navsim`): camera and LiDAR from their JPEG / PCD files
# (TransFuser's crop, stitch and histogram: README "The NAVSIM world"); partial downloads:
#   source.missing=synthetic
dataset: ???          # dataset folder written by `idol-rl generate`
overwrite: false      # replace an existing DATASET/features
progress: true        # tqdm progress bar
workers: 1            # local: rendering processes (1: this process); ray with ray.address=null: the CPUs of the local Ray
shard_size: 8         # scenes per shard (the unit of work, retry and resumption); results do not depend on it
backend: local        # local (this machine's processes) | ray (one Ray task per shard; pip install 'idol-rl[ray]')
ray:
  address: null       # null: start a local Ray with `workers` CPUs; auto: join the running cluster (`ray start`); or ray://HOST:10001
  max_retries: 3      # reruns of a shard whose worker died (killed, out of memory); an error in the rendering is not retried

lidar:
  position: [1.461, 0.0, 1.9]     # roof, above the ego box centre (rear-axle frame, m)
  azimuth_resolution_deg: 0.25
  elevation_min_deg: -25.0
  elevation_max_deg: 5.0
  num_beams: 64
  elevation_angles_deg: null      # or an explicit list of beam elevations, e.g. [-15.0, -5.0, 0.0]
  max_range_m: 80.0
  kerb_height_m: 0.3              # kerb wall along the drivable-area outline
  range_m: 32.0                   # histogram x, y in [-32, 32] m
  center_x_m: 0.0                 # x of the histogram's centre: x in [center - range, center + range]
  pixels_per_m: 4.0               # 256 x 256
  min_height_m: 0.2               # points above this count
  max_count: 5                    # clip, then divide

camera:
  size: [256, 1024]               # [H, W] of the stitched image
  horizontal_fov_deg: 150.0       # three stitched front views
  num_views: 3
  position: [1.5, 0.0, 1.6]
  pitch_deg: 0.0
  max_distance_m: 120.0
  fog_distance_m: 60.0
  map_resolution_m: 0.1
  marking_width_m: 0.15

bev:
  x_range_m: [0.0, 32.0]          # rows: 32 m ahead
  y_range_m: [-32.0, 32.0]        # columns: +/- 32 m sideways
  resolution_m: 0.25              # 128 x 256
  walkway_width_m: 3.0            # band outside the drivable area (our maps have no sidewalks)
  centerline_width_m: 0.5
  future_steps: 4                 # U, as model world_model.steps
  object_classes: [5, 6, 5, 4, 4, 4, 4]   # BEV class of vehicle, pedestrian, bicycle, cone, barrier, czone sign, generic

source:
  camera_lidar: auto              # synthetic (rendered from the scene) | files (the NAVSIM JPEG / PCD files the scenes name) | auto (files for world=navsim datasets, else synthetic)
  blobs_root: null                # the sensor_blobs/<split> folder, if the data moved since `generate world=navsim` recorded it
  missing: error                  # with files, a scene whose files are missing or unreadable: error (naming them) | synthetic (rendered, listed in the manifest)
