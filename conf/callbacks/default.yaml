# Checkpoints: checkpoints/last.ckpt every `every_n_steps` optimiser steps, at the end of every
# epoch and of the run, and on Ctrl-C or SIGTERM (what resume=latest continues from); the best
# by the monitored validation value as best-epoch=NNN.ckpt. A rich progress bar.
checkpoint:
  monitor: val/mpjpe_rr_mm
  mode: min
  save_top_k: 1
  every_n_steps: 50
progress: rich   # rich | tqdm | none
lr_monitor: true
