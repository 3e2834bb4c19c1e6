# Root configuration of `python train.py`. One group per swappable part; stage presets only
# override. `task=train` (default) trains the network of `stage`; `task=joint_regressor` fits the
# joint regressor J(beta, theta) on its own and saves it to model.joint_regressor.path.
defaults:
  - paths: default
  - data: synthetic
  - model: hoenet
  - losses: default
  - trainer: default
  - callbacks: default
  - logger: default
  - stage: s1
  - _self_

task: train
seed: 0
# Resume an interrupted run of this stage: null (start anew), "latest" (the newest run of this
# stage that has a last.ckpt) or a checkpoint path. The run continues in its own folder.
resume: null

hydra:
  run:
    dir: ${paths.output_dir}/${task}/${stage.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
