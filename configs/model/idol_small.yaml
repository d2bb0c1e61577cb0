# The IDOL planner graph of idol_paper.yaml at CPU size (CI, the default embedded run):
# thin ResNet-18 branches (dilated to output stride 8 so a 64 x 64 LiDAR grid still gives
# 8 x 8 BEV tokens), camera 32 x 128, d 32, K 16, BEV map 32 x 64 (1 m/px). Same steps,
# same switches; every key is read (idol_rl/modules/config.py).
num_anchors: 16
d_model: 32
dropout: 0.0
geometry:
  lidar_range_m: 32.0
  lidar_center_x_m: 0.0         # x of the LiDAR square's centre: 0 = NAVSIM's [-32, 32]
  bev_x_range_m: [0.0, 32.0]
  bev_y_range_m: [-32.0, 32.0]
  bev_size: [32, 64]
backbone:
  architecture: resnet18
  channels: [16, 32, 64, 128]
  output_stride: 8
  camera_size: [32, 128]
  lidar_size: [64, 64]
  camera_anchors: [4, 16]
  lidar_anchors: [8, 8]
  fusion_layers: 1
  fusion_heads: 4
  fusion_mlp_ratio: 2
  camera_weights: null
  lidar_weights: null
ego_encoder:
  hidden: 32
anchor_encoder:
  hidden: 32
  attention_layers: 1
  heads: 4
  ffn: 64
  position_scale_m: 32.0
ego_query:
  hidden: 32
world_model:
  steps: 4
  layers: 1
  heads: 4
  ffn: 64
idm:
  enabled: true
  frames: 2
  transition: idm
  hidden: 64
  residual_blocks: 1
refinement:
  iterations: 2
  heads: 4
  spatial_branch: true
  global_branch: true
  global_fusion: mln
planning:
  layers: 1
  heads: 4
  ffn: 64
  hidden: 32
reward:
  candidates: anchor
  eval_candidates: null
  metric_set: v1
  conv_channels: 16
  conv_layers: 1
  hidden: 32
  path_features: semantic      # also read along each scored trajectory: none | latent (BEV tokens) | semantic (own BEV prediction under the ego box)
  path_tracking: true          # semantic: read the path the scorer's tracker drives (from the ego status), not the 8 planned poses
  path_far_read_m: null        # semantic: poses beyond this x (m) read the BEV map at this x (the road continues as at the far edge); null: nothing beyond the map
  score:
    imitation: 0.1
    log: {nc: 0.5, dac: 0.5}
    sum_weight: 1.0
    sum: {ttc: 5.0, comfort: 2.0, ep: 5.0}
    selection: 1.0               # weight of the selection head's logit (zero until reward fine-tuning trains it); 0: no head
bev_decoder:
  channels: [16, 8]
