# idol-rl pretrain: imitation pretraining of the IDOL planner, end to end on the embedded
# world (generate train / test, anchors, metric cache, feature caches, train, evaluate and
# print the PDMS table; report.md / report.json in run_dir). Every key is read; an unknown
# key is an error. With no arguments it is sized for a 2-core CPU (<= 15 minutes). Examples:
#   idol-rl pretrain
#   idol-rl pretrain logger=csv train.steps=50 run_dir=runs/pretrain/short
#   idol-rl pretrain run_dir=runs/pretrain/default resume=true      # continue a killed run
defaults:
  - world: highway
  - model: idol_small
  - loss: idol
  - buffer: memmap
  - _self_

run_dir: runs/pretrain/default   # checkpoint.pt, buffer, logs, report.md, report.json
resume: false                    # continue the run in run_dir from its checkpoint
seed: 0                          # model init and sampling seed
threads: 1                       # torch CPU threads (1 measured fastest on a shared 2-core machine); 0 keeps torch's default
progress: true                   # tqdm bars with running losses
logger: wandb                    # wandb (offline unless WANDB_MODE=online) | csv | none
scorer_version: v1               # PDMS (v1) or EPDMS (v2); must equal model.reward.metric_set

data:
  root: runs/pretrain_data       # datasets, anchors, caches: reused by later runs with the same sizes
  seed: 0                        # world seed (scene i of a split is a pure function of it)
  train_scenes: 160
  test_scenes: 48
  workers: 2                     # scene simulation / rendering processes
  cache_batch_size: 8            # scenes per metric-cache scoring call

train:
  steps: 300
  # AdamW. The paper's lr is 2e-4 (for its ~100-epoch schedule); the embedded 300-step
  # default uses 2e-3: measured on the default world, 2e-4 for 160 steps leaves the reward
  # heads flat (PDMS 0.0, every plan off-road) while 2e-3 for 300 steps gives PDMS 81.3
  # against constant velocity 74.7. Pass train.lr=2e-4 for the paper's setting.
  lr: 2.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 10
  min_lr_ratio: 0.1              # cosine decay to lr x this
  grad_clip: 1.0                 # max gradient norm; 0 disables
  log_every: 10                  # steps between logger writes
  checkpoint_every: 100          # steps between atomic checkpoints

eval:
  batch_size: 16                 # test scenes per scoring call
  baselines: true                # also score constant velocity, the ego-status MLP, PDM-Closed and the human log
  ego_mlp_steps: 400             # full-batch Adam steps of the ego-status MLP baseline
