# The built-in synthetic dataset (hoe-synth), generated on first use into the cache and reused.
# Validation uses its own seed (unseen grasps and object sizes).
name: synthetic
cache_dir: ${paths.data_dir}/cache
n: 2048
seed: 0
val_n: 256
val_seed: 1000
hand_only: 0.1
object_only: 0.1
workers: 1          # generation processes (first use only)
device: auto        # generation device: cpu, cuda[:k] or auto (CUDA when present)
gen_batch_size: 32  # generation batch; the data depend on it (part of the cache key); on a GPU
                    # 256 is several times faster
loader_workers: 2   # DataLoader processes
batch_size: 32
epoch_size: null    # samples drawn per epoch (null: the training set's size)
weight: 1.0         # mixing weight of this source
augment_on: auto    # where augmentation runs: loader (the DataLoader workers), device (batched on
                    # the training device), auto (device on a GPU, loader on the CPU)
augment:
  rotation: 0.5236  # [rad], +-30 degrees
  scale: 1.15
  shift: 16.0       # [px]
  brightness: 0.3
  contrast: 0.3
  saturation: 0.3
  p_geometric: 0.8
