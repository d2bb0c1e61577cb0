# idol-rl viz: pictures of a trained run (a pretrain / finetune run folder or checkpoint.pt), as
# PNG files in out: scene_<i>_bev.png and scene_<i>_inputs.png per selected test scene (and episode_<i>.gif),
# curves.png (the run's csv logs) and submetrics.png (its report.json). Every key is read; an
# unknown key is an error.
#   idol-rl viz checkpoint=runs/pretrain/default out=/tmp/viz scenes=regret:4
checkpoint: ???          # run folder or checkpoint.pt
out: null                # picture folder; null: RUN/viz
scenes: 4                # N (the first N test scenes), a list of indices [0, 7], worst:N (lowest planner aggregate)
                         # or regret:N (largest oracle best-of-K minus chosen); selectors score every test scene first
pictures: [bev, inputs, curves, submetrics]  # any of bev, inputs, episode (per scene), curves, submetrics (per run)
report: null             # report.json of submetrics.png; null: RUN/report.json, else RUN/eval/report.json
reward_candidates: null  # anchor | candidate; null: the checkpoint's model.reward.eval_candidates (else candidates)
batch_size: 8            # scenes per planner / scorer call
dpi: 150                 # PNG resolution (dots per inch)
episode_steps: 16        # plans (0.5 s each) of an episode_<i>.gif: the planner in DriveClosedLoopEnv from scene i's seed
threads: 0               # torch CPU threads; 0 keeps torch's default
