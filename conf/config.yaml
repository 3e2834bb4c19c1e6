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
# Resume an interrupted run of this stage: null (start anew), "latest" (the run of this stage
# that saved its last.ckpt last) or a checkpoint path. The run continues in its own folder, with
# its saved config.yaml and any keys given beside resume= on top (recorded in resume-<time>.yaml).
resume: null

hydra:
  run:
    # a new OUTPUT_DIR/<task>/<stage>/<time>, or the folder of the run that `resume` continues
    # (hoe_train/training/folders.py)
    dir: ${hoe_run_dir:${paths.output_dir},${task},${stage.name},${resume}}
  output_subdir: ${hoe_hydra_subdir:${resume}}
  job:
    chdir: false
  job_logging:  # the console gets the message alone; train.log keeps time, source and level
    formatters:
      message:
        format: '%(message)s'
    handlers:
      console:
        formatter: message
        stream: ext://sys.stderr
