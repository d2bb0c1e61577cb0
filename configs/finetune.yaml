# idol-rl finetune: reward fine-tuning of a pretrained planner. The collector runs the
# current planner over the pretraining run's train split, its candidates are scored online
# and written to the replay buffer, which feeds the objective; the learner's weights reach
# the collector every collector.update_every steps. PDMS before / after on the same test
# split (report.md, report.json in run_dir). Every key is read; an unknown key is an error.
#   idol-rl finetune checkpoint=runs/pretrain/default
defaults:
  - loss: idol
  - buffer: memmap
  - _self_

checkpoint: ???                  # a pretraining run folder (or its checkpoint.pt)
run_dir: runs/finetune/default
resume: false
seed: 0
threads: 0
progress: true
logger: wandb                    # wandb (offline unless WANDB_MODE=online) | csv | none
reward_candidates: candidate     # the reward heads score the planner's own candidates (L_sim labels are theirs)

collector:
  batch_size: 8                  # scenes per collection (x K candidates scored)
  collect_every: 1               # training steps per collected batch
  update_every: 5                # training steps between weight pushes to the collector
  noise_std: 0.0                 # Gaussian perturbation of candidate poses (m, rad); > 0 needs loss.sim.match_atol null

train:
  steps: 40
  lr: 5.0e-5
  weight_decay: 1.0e-4
  warmup_steps: 0
  min_lr_ratio: 1.0
  grad_clip: 1.0
  log_every: 5
  checkpoint_every: 20

eval:
  batch_size: 16

loss:
  weights:
    policy: 0.1                  # selection-policy term on
  "off":
    winner: best_score           # L_off pulls the best-scoring candidate towards the expert
  im:
    candidates: candidate
  off_im:
    candidates: anchor
  sim:
    candidates: candidate        # online labels of anchor + offset
    match_atol: null             # labels lag the learner by <= update_every steps (see idol_rl/trainers/finetune.py)
