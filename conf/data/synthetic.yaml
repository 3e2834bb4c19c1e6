# The built-in synthetic dataset (hoe-synth), generated on first use into the cache and reused.
name: synthetic
cache_dir: ${paths.data_dir}/cache
n: 2048
seed: 0
hand_only: 0.1
object_only: 0.1
workers: 1
