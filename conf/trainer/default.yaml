# Lightning Trainer settings. precision "auto": bf16-mixed on a GPU, 32-bit on the CPU;
# channels_last "auto": on a GPU only.
accelerator: auto
devices: 1
strategy: auto
max_epochs: 2
max_steps: -1
max_time: null      # e.g. "00:00:07:00" (DD:HH:MM:SS): stop after that wall time
precision: auto
channels_last: auto
gradient_clip_val: 1.0
log_every_n_steps: 10
val_check_interval: 1.0
limit_val_batches: 1.0
num_sanity_val_steps: 1
deterministic: false
sync_batchnorm: false  # auto | true | false; see ddp.yaml (several processes only)
# torch.compile of the step: none | loss (joint regressor and every loss term, forward and
# backward: eager, they are thousands of small kernels per step) | step (the network too).
# compile_mode: torch.compile's mode (null: default; reduce-overhead adds CUDA graphs).
compile: none
compile_mode: null
compile_backend: inductor
lr_scaling: none       # none | linear | sqrt: optim.lr scaled to the global batch (see ddp.yaml)
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 100
  final_ratio: 0.05
  reference_batch: 32  # the global batch optim.lr is meant for (used by lr_scaling)
