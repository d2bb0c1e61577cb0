# Replay buffer on disk (torchrl LazyMemmapStorage): memory-mapped, persisted with the run
# (dumps / loads on checkpoint and resume). Read by idol_rl.collectors.make_replay_buffer;
# every key is read.
storage: memmap       # memmap | tensor (LazyTensorStorage, in RAM)
capacity: 4096        # rows (scenes) kept; pretraining sizes it to the train split (all metric-cache rows)
sampler: uniform      # uniform | prioritized (priority = reward-head error of the row)
alpha: 0.7            # prioritized: priority exponent
beta: 0.5             # prioritized: importance-weight exponent
batch_size: 8         # rows per training step
dir: null             # memmap folder; null: RUN_DIR/buffer; relative paths are under the run folder
