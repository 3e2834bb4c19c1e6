# Root configuration of `python eval.py` (paper Sec. 4): Tables 1-3 for a trained network.
defaults:
  - paths: default
  - refine: paper
  - ablations: paper
  - _self_

# The network: a stage-2 .ckpt, a bundle folder (hoe-export), or latest (the stage-2 run that
# finished last, per its status.yaml, trained with none of the training ablations' overrides).
checkpoint: latest
# name: a canonical-format folder (hoe-convert, hoe-synth), or builtin (the held-out synthetic
# set below). Add datasets with e.g. `+datasets.dexycb=/data/canonical/dexycb`.
datasets:
  synthetic: builtin
synthetic:            # the builtin set: unseen seed, every sample with hand and object
  cache_dir: ${paths.data_dir}/cache
  n: 64
  seed: 2000
  device: auto
tables: [1, 2, 3]
table3_dataset: null  # null: the first dataset
limit: 64             # samples per dataset (null: all)
device: auto          # the network's device
batch_size: 32
segments: 32          # tessellation of the ellipsoid hand's mesh (masks, intersections)
# The networks of Table 3's training ablations (null: the last finished stage-2 run with its
# override).
runs:
  no_lin: null
  no_pretrain: null
# Sim-to-real (paper Fig. 7): a CBF-form measurement file (scene_id, object_id, category, force_n,
# cost or a `state` column naming the scene's hoe-refine JSON); null: not run.
sim2real:
  measurements: null
  x: force            # Fig. 7's axes: cost against force
  min_points: 3
out: null             # null: the Hydra run folder

hydra:
  run:
    dir: ${paths.output_dir}/eval/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
