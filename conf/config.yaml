# Root configuration of `python train.py`. One group per swappable part; stage presets only
# override. Groups for model, losses, trainer, callbacks and logger arrive with training.
defaults:
  - paths: default
  - data: synthetic
  - stage: s1
  - _self_

seed: 0

hydra:
  run:
    dir: ${paths.output_dir}/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
