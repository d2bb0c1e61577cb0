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
threads: 0               # torch CPU threads (of each worker); 0 keeps torch's default (1 in a Ray worker)
device: auto             # where the planner and the scorer run: auto (cuda if torch sees a GPU, else cpu) | cpu | cuda | cuda:N;
                         #   data and checkpoints stay on the CPU (a GPU run's checkpoint loads anywhere)
progress: false          # a bar of the scenes scored, across workers
shard_size: 64           # test scenes per shard (the unit of work, retry and resumption): a multiple of batch_size; the report does not depend on it
workers: 1               # local: processes scoring shards (1: this process); ray with ray.address=null: the CPUs of the local Ray
backend: local           # local (this machine's processes) | ray (one Ray task per shard, 1 CPU each, on the CPU; pip install 'idol-rl[ray]')
ray:
  address: null          # null: start a local Ray with `workers` CPUs; auto: join the running cluster (`ray start`); or ray://HOST:10001
  max_retries: 3         # reruns of a shard whose worker died (killed, out of memory); an error in the scoring is not retried
report:                  # report.html in out beside report.md (idol_rl/viz/report.py): tables, curves, sub-metric bars, scene gallery
  html: true             # false: no report.html
  gallery: 2             # scenes per gallery row (best, worst, largest regret); 0: none
  dpi: 72                # resolution of the report's pictures
