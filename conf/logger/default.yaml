# Per-term losses and validation metrics to TensorBoard and CSV, in the run folder.
tensorboard: true
csv: true
