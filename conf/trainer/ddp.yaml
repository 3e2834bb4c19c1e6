# Multi-GPU through Lightning's DDP on all visible GPUs: `python train.py stage=2 trainer=ddp`.
# Lightning starts one process per GPU by running the same command again; every rank seeds the
# same initialisation, loads its own disjoint share of each epoch's draws and of the validation
# set (hoe_train/data/datamodule.py; Lightning's sampler replacement is off), and rank zero
# alone logs, checkpoints and writes the prediction grid.
#
# Batch and learning rate: data.batch_size is per GPU (Lightning's convention), so the global
# batch is world_size x data.batch_size, and an epoch of data.epoch_size draws has world_size
# times fewer steps. optim.lr is the rate for a global batch of optim.reference_batch (32, the
# default data.batch_size); lr_scaling scales it to the global batch:
#   none:   optim.lr as given
#   linear: optim.lr x global / reference_batch   (default here; e.g. 8 GPUs x 32: lr x 8)
#   sqrt:   optim.lr x sqrt(global / reference_batch)
# The scaled rate is printed at the start; warm-up and cosine decay apply to it. With large
# factors lengthen optim.warmup_steps (the linear rule assumes a warm-up, Goyal et al. 2017).
#
# sync_batchnorm: auto = SyncBatchNorm on GPUs, so the ResNet18's BatchNorm layers normalise
# with the global batch's statistics (training then equals one process with the global batch,
# up to float rounding); SyncBatchNorm needs CUDA, so on the CPU (trainer.accelerator=cpu, for
# tests) every rank normalises with its own shard. true / false force it (true needs CUDA).
defaults:
  - default
  - _self_
devices: -1
strategy: ddp
lr_scaling: linear
sync_batchnorm: auto
