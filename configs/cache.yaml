# idol-rl cache: score every anchor of the vocabulary on every scene of a dataset (the metric
# cache): [N, K, metrics] labels, memory-mapped next to the dataset, built in a .partial
# folder and renamed when complete; an interrupted run continues where it stopped. Every key
# is read; an unknown key is an error. Example:
#   idol-rl cache dataset=runs/datasets/highway_train anchors=runs/datasets/highway_train/anchors_k256_seed0.pt
dataset: ???          # dataset folder written by `idol-rl generate`
anchors: ???          # anchor file: `idol-rl anchors` output or any torch.save'd [K, 8, 3] tensor
version: v2           # v1 (PDMS: nc dac ep ttc comfort) or v2 (EPDMS: nc dac ddc tlc ep ttc lk hc ec)
human_filter: null    # v2: lift sub-metrics the logged human fails (NAVSIM's EPDMS filter); null: NAVSIM's default (on for v2, off for v1)
traffic: log          # NC / TTC against the logged objects (log: NAVSIM v1, NAVSIM v2 one-stage default) or NAVSIM v2's reactive IDM traffic (reactive: v2 only, NAVSIM's two-stage default)
batch_size: 8         # scenes per scoring call (x K anchors proposals) and per shard (the unit of work, retry and resumption)
out: null             # cache folder; null: DATASET/metric_cache_<anchors file stem>_<version> (+ _reactive)
overwrite: false      # rebuild a finished cache of the same name
progress: true        # one line per batch
threads: 0            # torch CPU threads (of each worker); 0 keeps torch's default (1 in a Ray worker)
workers: 1            # local: processes scoring shards (1: this process); ray with ray.address=null: the CPUs of the local Ray
backend: local        # local (this machine's processes) | ray (one Ray task per shard; pip install 'idol-rl[ray]')
ray:
  address: null       # null: start a local Ray with `workers` CPUs; auto: join the running cluster (`ray start`); or ray://HOST:10001
  max_retries: 3      # reruns of a shard whose worker died (killed, out of memory); an error in the scoring is not retried
