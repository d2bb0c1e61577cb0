# idol-rl validate: check a dataset folder and the caches idol-rl wrote next to it (feature
# cache, metric caches): every file against the size and SHA-256 its manifest recorded, the
# key contract (shapes, dtypes) and finite values. Reads only; exit code 1 if anything fails,
# with one line per problem naming the file. Example:
#   idol-rl validate dataset=runs/pretrain_data/highway_train_n160_s0
dataset: ???          # dataset folder written by `idol-rl generate` (or `idol-rl pretrain`)
