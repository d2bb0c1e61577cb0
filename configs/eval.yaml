# idol-rl eval: score a trained planner (a pretrain / finetune run folder or checkpoint.pt)
# on the test split of the run that trained it, next to the baselines; report.md and
# report.json in out. Every key is read; an unknown key is an error.
#   idol-rl eval checkpoint=runs/pretrain/default
checkpoint: ???          # run folder or checkpoint.pt
out: null                # report folder; null: RUN/eval
baselines: true          # also constant velocity, the ego-status MLP, PDM-Closed and the human log
reward_candidates: null  # anchor | candidate; null: the checkpoint's model.reward.eval_candidates (else candidates)
batch_size: 16           # test scenes per scoring call
ego_mlp_steps: 400       # full-batch Adam steps of the ego-status MLP baseline
threads: 0               # torch CPU threads; 0 keeps torch's default
device: auto             # where the planner and the scorer run: auto (cuda if torch sees a GPU, else cpu) | cpu | cuda | cuda:N;
                         #   data and checkpoints stay on the CPU (a GPU run's checkpoint loads anywhere)
progress: false
report:                  # report.html in out beside report.md (idol_rl/viz/report.py): tables, curves, sub-metric bars, scene gallery
  html: true             # false: no report.html
  gallery: 2             # scenes per gallery row (best, worst, largest regret); 0: none
  dpi: 72                # resolution of the report's pictures
