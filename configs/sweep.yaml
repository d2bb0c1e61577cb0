# idol-rl sweep: N seeds of pretrain (and optionally finetune) on the same data: per agent and
# metric the mean, the half-width of the 95% Student-t interval over the seeds and every seed's
# value, plus the paired differences (planner - constant velocity, planner - ego-status MLP;
# fine-tuned - pretrained). Seed s runs in run_dir/seed_<s>/{pretrain,finetune}; finished runs
# are reused, unfinished ones resumed. Every key is read; an unknown key is an error.
# List items holding '=' are quoted for hydra (and the whole argument for the shell):
#   idol-rl sweep
#   idol-rl sweep seeds=[0,1,2,3,4] 'pretrain=["train.steps=50","model.num_anchors=32"]'
#   idol-rl sweep 'pretrain=["logger=none"]' 'finetune=["train.steps=40"]' run_dir=runs/sweep/ft
run_dir: runs/sweep/default    # report.md, report.json, seed_<s>/pretrain, seed_<s>/finetune
seeds: [0, 1, 2]               # the model / sampling seed of each run (data.seed stays shared)
pretrain: []                   # overrides of every seed's `idol-rl pretrain` (not seed, run_dir, resume: the sweep sets them)
finetune: null                 # null: pretrain only; a list ([] for the defaults) also fine-tunes each seed's checkpoint with these overrides
