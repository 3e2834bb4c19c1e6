# Checkpoints: last.ckpt every epoch and the best by validation MPJPE; a rich progress bar.
checkpoint:
  monitor: val/mpjpe_rr_mm
  mode: min
  save_top_k: 1
  save_last: true
progress: rich   # rich | tqdm | none
lr_monitor: true
