# idol-rl finetune: reward fine-tuning of a pretrained planner. The collector runs the
# current planner over the pretraining run's train split, its candidates (and, with
# exploration, samples around them) are scored online and written to the replay buffer,
# which feeds the objective; the learner's weights reach the collector every
# collector.update_every steps. PDMS and every sub-metric before / after on the same test
# split (report.md, report.json in run_dir), weight_change.json. Every key is read; an
# unknown key is an error. The default trains the selection head alone with the simulator's
# scores (group_selection, KL to the pretrained selection); README "Reward fine-tuning" has
# the current figures and the other recipes (group-relative offsets, supervised terms), and
# docs/experiments.md the earlier measurements.
#   idol-rl finetune checkpoint=runs/pretrain/default
defaults:
  - loss: idol
  - buffer: memmap
  - _self_

checkpoint: ???                  # a pretraining run folder (or its checkpoint.pt)
run_dir: runs/finetune/default
resume: false                    # continue the run in run_dir from its checkpoint
resume_changes: false            # resume although training keys differ from the checkpoint's (refused otherwise, naming them);
                                 #   the new values apply from the resumed step on, recorded in run_dir/resumes.json
seed: 0
threads: 1                       # torch CPU threads of the learner (and of each collector worker); 0 keeps torch's default
device: auto                     # where the learner, its batches, the loss and the val / test scoring run (the collector stays on the cpu);
                                 #   auto (cuda if torch sees a GPU, else cpu) | cpu | cuda | cuda:N;
                                 #   data and checkpoints stay on the CPU (a GPU run's checkpoint loads anywhere)
progress: true
logger: wandb                    # wandb (offline unless WANDB_MODE=online) | csv | tensorboard (RUN/tensorboard) | none
# What the reward heads score: anchor (as pretrained: the closed-loop rollout of anchor k; the
# label of k is the online score of candidate k = anchor k + offset k, the trajectory selecting k
# executes) | candidate (re-encode anchor + offset and roll out again: features the pretrained
# heads never saw; it lowered PDMS before any update and after 40 steps: docs/experiments.md,
# "Figures from configs/finetune.yaml comments").
reward_candidates: anchor

data:
  train_scenes: 800              # scenes the collector drives: N = the first N of the pretraining world's train split (a superset of the
                                 #   pretraining scenes when N >= theirs; generated with its features if missing; no metric cache needed);
                                 #   null = the pretraining run's train split. Why 800: the selection learns on scenes the reward heads
                                 #   were not fitted on (on the 400 pretraining scenes alone it lowered test PDMS; docs/experiments.md)

collector:
  workers: 1                     # collector processes (MultiCandidateCollector, batches sharded round-robin); 0: in the training process (1 is faster on 2 cores: docs/experiments.md)
  backend: local                 # local (worker processes of this machine) | ray (the workers are Ray actors, 1 CPU each: RayCandidateCollector,
                                 #   the same batches bit for bit; needs workers >= 1 and pip install 'idol-rl[ray]')
  ray:
    address: null                # null: start a local Ray with `workers` CPUs; auto: join the running cluster (`ray start --head`); or ray://HOST:10001
    max_retries: 3               # restarts of a collector actor that died (killed, out of memory), its batches redone; 0: an error naming the worker
  batch_size: 8                  # scenes per collection (x K candidates scored)
  collect_every: 4               # training steps per collected batch (1000 steps: 2,000 scored rows, 2.5 visits of each of 800 scenes)
  update_every: 5                # training steps between weight pushes to the collector
  noise_std: 0.0                 # Gaussian perturbation of candidate poses (m, rad); > 0 needs loss.sim.match_atol null
  exploration:                   # G samples around each explored candidate, scored with the candidates (idol_rl/modules/exploration.py)
    samples: 0                   # G per candidate (e.g. 4 with loss.weights.group_offset > 0); 0: no exploration
    top_m: null                  # explore the M candidates of highest fused score; null: all K
    sigma: [0.5, 0.5, 0.05]      # std of x (m), y (m), heading (rad) at t = 4 s
    degree: 2                    # the samples are smooth polynomial bends of this degree in time (0 at t = 0)

train:
  steps: 1000
  lr: 0.0                        # the trunk (everything but the two heads below); 0 freezes it
  offset_lr: 0.0                 # the offset head (planning.offset_head); 0 freezes it
  selection_lr: 1.0e-3           # the selection head (modules/selection.py, zero output at step 0); 0 freezes it
  freeze_batchnorm: true         # BatchNorm in eval mode (running statistics frozen) while the rest trains
  reuse_frozen: true             # when only the selection head trains (lr and offset_lr 0): the planner's outputs upstream of it are
                                 #   computed once per collector scene and each step runs the selection head alone (FrozenUpstream in
                                 #   idol_rl/trainers/finetune.py: the same loss up to float rounding, a step ~100x cheaper); false: the whole planner every step
  ema_decay: 0.0                 # > 0: end with (and val-check) the exponential moving average of the weights, w_ema <- d w_ema + (1 - d) w
                                 #   after each step (torch.optim.swa_utils.AveragedModel); the collector drives the live weights; 0: off
  weight_decay: 1.0e-4
  warmup_steps: 0
  min_lr_ratio: 1.0
  grad_clip: 1.0
  log_every: 5
  checkpoint_every: 20

buffer:
  batch_size: 64                 # rows per step: the group-relative gradient of 8 rows was mostly noise (the head did not fit even its
                                 #   own scenes: docs/experiments.md, "The selection on a fixed table"); configs/buffer/memmap.yaml has the rest

eval:
  batch_size: 16
  train_scenes: 0                # also score the chosen candidate on this many train scenes before / after (train_split.json); 0: off
  val_scenes: 0                  # score the planner on the first N scenes of the world's val split (generated with its features if missing)
                                 #   at step 0 and every val_every steps (val.json, val/* in the logger); 0: off
  val_every: 25                  # training steps between val checks (and at the last step)
  keep: last                     # last | best_val: end with the weights of the val check of highest PDMS / EPDMS (step 0 included; the
                                 #   earliest of equal ones); the last weights stay in the checkpoint for a resume

loss:
  weights:                       # the supervised terms are off (a frozen trunk gives them nothing to train); set them > 0 with train.lr > 0
    "off": 0.0
    off_im: 0.0
    im: 0.0
    sim: 0.0
    map: 0.0
    policy: 0.0                  # selection-policy term off: it lowered PDMS (docs/experiments.md); it pushes the metric logits away from calibrated probabilities
    group_offset: 0.0            # group-relative offsets (needs collector.exploration.samples >= 1 and train.offset_lr > 0)
    group_selection: 1.0         # the selection logit, group-relative over each scene's candidates
    ref: 1.0                     # KL to the pretrained selection (and BC of the offsets when they train); 0.1 let seed 1 collapse onto the
                                 #   stopping anchor (docs/experiments.md, "Fine-tuning: a stronger KL": 3 seeds each, val and test)
  "off":
    winner: best_score           # L_off pulls the best-scoring candidate towards the expert
  im:
    candidates: candidate
  off_im:
    candidates: anchor
  sim:
    candidates: candidate        # online labels of anchor + offset
    match_atol: null             # labels lag the learner by <= update_every steps (see idol_rl/trainers/finetune.py)
  group_selection:
    temperature: 0.1             # pi = softmax(score / 0.1): near the arg-max the planner executes. At 1.0 (the loss default) pi spreads over
                                 #   mid-ranked candidates and fine-tuning lowered the chosen PDMS even on its own train scenes
                                 #   (docs/experiments.md, "The selection policy's temperature")
  group_offset:                  # the exploration Gaussian of the collector
    sigma: ${collector.exploration.sigma}
    degree: ${collector.exploration.degree}
    baseline: candidate          # a sample is praised only when it beats the candidate it was drawn around
    positive_only: true          # bounded regression toward the better samples (the plain gradient diverged on replayed rows)
    eps: 0.05                    # added to the group std: groups whose samples differ by less carry little weight

report:                          # report.html beside report.md (idol_rl/viz/report.py): its tables, the training curves, the
                                 #   sub-metric bars and a scene gallery, every picture embedded (opens offline); logged as images too
  html: true                     # false: no report.html (and no pictures drawn or logged)
  gallery: 2                     # scenes per gallery row (best, worst, largest regret; after finetune: most improved); 0: none
  dpi: 72                        # resolution of the report's pictures (a scene: 864 x 612 pixels at 72)
