# IDOL planner at the paper's sizes (MODEL_AND_LOSSES.md): ResNet-34 x 2, camera 256 x 1024,
# LiDAR 256 x 256, d 256, 8 x 8 BEV tokens, K 256, U = 4 imagined steps (1, 2, 3, 4 s), L = 2.
# Widths the paper does not state (IDM, reward conv net, BEV decoder, encoders' MLPs) are set so
# the count lands at 69.39 M (paper 69.36 M; 70.45 M with the v2 heads); bench_planner.py prints it.
# Every key is read (idol_rl/modules/config.py documents each one); unknown keys are errors.
# Ablations of the paper are overrides, e.g.
#   idm.enabled=false refinement.iterations=0      no IDM (87.3)
#   refinement.iterations=1                        IDM without closed loop (89.2); 3 -> 89.4
#   idm.frames=4                                   IDM on 4 frames (89.6)
#   refinement.spatial_branch=false / refinement.global_branch=false
#   idm.transition=latent_difference | future_state_only
#   refinement.global_fusion=additive | concat_mlp
num_anchors: 256
d_model: 256
dropout: 0.1
geometry:
  lidar_range_m: 32.0
  lidar_center_x_m: 0.0         # x of the LiDAR square's centre: 0 = NAVSIM's [-32, 32]
  bev_x_range_m: [0.0, 32.0]
  bev_y_range_m: [-32.0, 32.0]
  bev_size: [128, 256]
backbone:
  architecture: resnet34
  channels: [64, 128, 256, 512]
  output_stride: 32
  camera_size: [256, 1024]
  lidar_size: [256, 256]
  camera_anchors: [8, 32]
  lidar_anchors: [8, 8]
  fusion_layers: 2
  fusion_heads: 4
  fusion_mlp_ratio: 4
  camera_weights: null
  lidar_weights: null
ego_encoder:
  hidden: 512
anchor_encoder:
  hidden: 512
  attention_layers: 2
  heads: 8
  ffn: 2048
  position_scale_m: 32.0
ego_query:
  hidden: 512
world_model:
  steps: 4
  layers: 2
  heads: 8
  ffn: 2048
idm:
  enabled: true
  frames: 2
  transition: idm
  hidden: 512
  residual_blocks: 2
refinement:
  iterations: 2
  heads: 8
  spatial_branch: true
  global_branch: true
  global_fusion: mln
planning:
  layers: 3
  heads: 8
  ffn: 1024
  hidden: 1024
reward:
  candidates: anchor
  eval_candidates: null
  metric_set: v1
  conv_channels: 256
  conv_layers: 2
  hidden: 1024
  path_features: none          # also read along each scored trajectory: none | latent (BEV tokens) | semantic (own BEV prediction under the ego box)
  score:
    imitation: 0.1
    log: {nc: 0.5, dac: 0.5}
    sum_weight: 1.0
    sum: {ttc: 5.0, comfort: 2.0, ep: 5.0}
    selection: 1.0               # weight of the selection head's logit (zero until reward fine-tuning trains it); 0: no head
bev_decoder:
  channels: [256, 256, 128]
