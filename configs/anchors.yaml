# idol-rl anchors: the anchor vocabulary, k-means over the train split's expert trajectories
# (flattened 8 x 3 = 24-D), with a coverage report. Every key is read; an unknown key is an
# error. Example:
#   idol-rl anchors dataset=runs/datasets/highway_train k=256 out=runs/anchors/highway_k256.pt
dataset: ???          # a train-split dataset folder written by `idol-rl generate`
k: 256                # anchors (the model's num_anchors)
seed: 0               # k-means++ seeding; the same seed gives the same vocabulary
n_init: 1             # k-means runs, the lowest inertia wins
max_iterations: 300   # Lloyd iterations per run at most
tolerance: 1.0e-6     # stop when the centre shift^2 < tolerance x mean variance of the data
out: ${dataset}/anchors_k${k}_seed${seed}.pt
overwrite: false      # replace an existing anchor file
eval_dataset: null    # optional dataset (e.g. the val split) whose coverage is reported too (held out)
