# idol-rl pretrain: imitation pretraining of the IDOL planner, end to end on the embedded
# world (generate train / test, anchors, metric cache, feature caches, train, evaluate and
# print the PDMS table; report.md / report.json in run_dir). Every key is read; an unknown
# key is an error. With no arguments it is sized for a 2-core CPU (README "Quick start" has the measured time). Examples:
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
resume_changes: false            # resume although training keys differ from the checkpoint's (refused otherwise, naming them);
                                 #   the new values apply from the resumed step on, recorded in run_dir/resumes.json
seed: 0                          # model init and sampling seed
threads: 1                       # torch CPU threads (1 measured fastest on a shared 2-core machine); 0 keeps torch's default
device: auto                     # where the model, its batches, the loss and the test scoring run (the metric cache is scored on the cpu);
                                 #   auto (cuda if torch sees a GPU, else cpu) | cpu | cuda | cuda:N;
                                 #   data and checkpoints stay on the CPU (a GPU run's checkpoint loads anywhere)
progress: true                   # tqdm bars with running losses
logger: wandb                    # wandb (offline unless WANDB_MODE=online) | csv | tensorboard (RUN/tensorboard) | none
scorer_version: v1               # PDMS (v1) or EPDMS (v2); must equal model.reward.metric_set
scorer_traffic: log              # what NC / TTC are measured against: log (replayed objects; NAVSIM v1, v2's one-stage default) |
                                 #   reactive (v2 only: NAVSIM v2's IDM traffic, rolled out per candidate; metric cache, training, eval)

data:
  root: runs/pretrain_data       # datasets, anchors, caches: reused by later runs with the same sizes
  seed: 0                        # world seed (scene i of a split is a pure function of it)
  train_scenes: 400              # why 400 (160 before): README "Training"
  test_scenes: 200              # one scene is 0.5 PDMS points
  train_dataset: null            # an existing dataset folder as the train split (e.g. NAVSIM scenes read by `idol-rl generate
                                 #   world=navsim`); its scene count must equal train_scenes; anchors and caches are built inside it.
                                 #   null: generate the world's split under root
  test_dataset: null             # the same for the test split (its count must equal test_scenes)
  workers: 2                     # scene simulation / rendering processes
  cache_batch_size: 8            # scenes per metric-cache scoring call

train:
  steps: 300
  lr: 2.0e-4                     # AdamW, the paper's lr (trainable at 300 steps thanks to init below)
  reward_lr: 2.0e-3              # lr of the reward model (heads, path features, per-anchor priors); null: lr
  planning_lr: null              # lr of the planning decoder (offset head, offset imitation head); null: lr
  weight_decay: 1.0e-4
  warmup_steps: 10
  min_lr_ratio: 0.1              # cosine decay to lr x this
  grad_clip: 1.0                 # max gradient norm; 0 disables
  log_every: 10                  # steps between logger writes
  checkpoint_every: 100          # steps between atomic checkpoints

reward_stage:                    # after the end-to-end steps: the reward model alone on the frozen trunk's outputs (trainers/reward_stage.py)
  steps: 0                       # AdamW steps on the metric cache's labels with L_sim; 0: off. It gave better calibrated heads, not better picks
                                 #   (docs/experiments.md, "The reward stage")
  lr: 1.0e-3
  batch_size: 16                 # train scenes per step

init:                            # head initialisation from the metric cache (idol_rl/trainers/pretrain.py: init_heads)
  anchor_prior: true             # each head's per-anchor bias starts at its label prior: logit of the anchor's mean metric label, log of its mean imitation target
  zero_output: false            # true: the heads' last layers start at zero (an untrained planner scores by the prior alone); it also blocks their gradient into the features until the last layer grows
  zero_offsets: true             # the offset head's last layer starts at zero: candidates start at the scored anchors
  evidence_prior: true           # refit the metric priors jointly with the path-evidence read-out on the train split's BEV targets (trainers/pretrain.py fit_evidence_prior; needs model.reward.path_features=semantic; off with anchor_prior=false)

eval:
  batch_size: 16                 # test scenes per scoring call
  baselines: true                # also score constant velocity, the ego-status MLP, PDM-Closed and the human log
  ego_mlp_steps: 400             # full-batch Adam steps of the ego-status MLP baseline

report:                          # report.html beside report.md (idol_rl/viz/report.py): its tables, the training curves, the
                                 #   sub-metric bars and a scene gallery, every picture embedded (opens offline); logged as images too
  html: true                     # false: no report.html (and no pictures drawn or logged)
  gallery: 2                     # scenes per gallery row (best, worst, largest regret; after finetune: most improved); 0: none
  dpi: 72                        # resolution of the report's pictures (a scene: 864 x 612 pixels at 72)
