# Replay buffer in RAM (torchrl LazyTensorStorage); same keys as buffer/memmap.yaml.
storage: tensor
capacity: 4096
sampler: uniform
alpha: 0.7
beta: 0.5
batch_size: 8
dir: null
