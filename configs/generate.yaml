# idol-rl generate: simulate scenes of a world into an on-disk dataset (memory-mapped).
# Every key is read; an unknown key is an error.  Example:
#   idol-rl generate split=test num_scenes=500 out=runs/datasets/test workers=2
defaults:
  - world: highway
  - _self_

split: train          # train | val | test | hard (seeds are disjoint across splits)
num_scenes: 200
seed: 0               # base seed; scene i of a split is a pure function of (seed, split, i)
out: runs/datasets/${world.name}_${split}
workers: 2            # parallel simulation processes
overwrite: false      # replace an existing dataset folder
progress: true        # tqdm progress bar
