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
workers: 2            # local: parallel simulation processes (world=navsim reads in this process); ray with ray.address=null: the CPUs of the local Ray
shard_size: 8         # scenes per shard (world=navsim: logs per shard; the unit of work, retry and resumption); results do not depend on it
backend: local        # local (this machine's processes) | ray (one Ray task per shard; pip install 'idol-rl[ray]'); world=navsim: local reads every log in order here (and stops at num_scenes), ray reads shards of logs
ray:
  address: null       # null: start a local Ray with `workers` CPUs; auto: join the running cluster (`ray start`); or ray://HOST:10001
  max_retries: 3      # reruns of a shard whose worker died (killed, out of memory); an error in the simulation is not retried
overwrite: false      # replace an existing dataset folder
progress: true        # tqdm progress bar
