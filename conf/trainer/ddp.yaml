# Multi-GPU through Lightning's DDP on all visible GPUs: per-rank data shards, logging and
# checkpoints on rank zero. data.batch_size is per GPU, so the global batch is
# batch_size x GPUs; scale trainer.optim.lr with it (linear rule) when comparing runs.
defaults:
  - default
  - _self_
devices: -1
strategy: ddp
