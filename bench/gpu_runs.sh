#!/usr/bin/env bash
# Every GPU figure the open issues ask for, in priority order, for one call on the GPU machine.
#
#   bash bench/gpu_runs.sh [GROUP...]     GROUP: synth physics train quality penetration (default:
#                                         synth physics train); logs go to $OUT (or ./gpu_logs)
#
# Expects the Python packages the GPU machine lacks under /tmp/site (warp-lang, mujoco,
# mujoco-warp and their small deps, hydra-core, omegaconf, antlr4, trimesh, manifold3d, rtree,
# pytorch-kinematics, tensorboard, pytest): `bash ../shared/gpu/prepare-wheels.sh tensorboard
# tensorboard-data-server pytest pluggy iniconfig matplotlib` packs them (check that each one's
# own dependencies are there too), one device call per chunk. Each step has its own timeout so
# that one slow step cannot eat the others' time; a failed step does not stop the rest.
set -u
out="${OUT:-gpu_logs}"
mkdir -p "$out"
export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-/tmp/wcache}" MPLCONFIGDIR="${MPLCONFIGDIR:-/tmp/mpl}"
groups=("$@")
[ ${#groups[@]} -eq 0 ] && groups=(synth physics train)

step() {  # step NAME TIMEOUT_S COMMAND...
  local name=$1 limit=$2
  shift 2
  echo "=== $name ($(date -u +%H:%M:%S), limit ${limit}s): $*"
  timeout "$limit" "$@" > "$out/$name.log" 2>&1
  echo "--- $name exit $?"
  tail -n 25 "$out/$name.log"
}

nvidia-smi -L
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"
for g in "${groups[@]}"; do
  case "$g" in
    synth)  # issue 4
      step synth_bench 120 python3 bench/synth.py --device cuda --workers 1 --n 4096
      step synth_cuda_tests 120 python3 -m pytest -q -m cuda tests/test_render.py \
        tests/test_synthetic.py -p no:cacheprovider ;;
    physics)  # issue 5 (the first call compiles mujoco-warp's kernels: 50-100 s)
      step refine_bench 300 python3 bench/refine.py --backend warp --device cuda --scenes 1 64
      step physics_validation 120 python3 bench/physics_validation.py --backends mujoco warp-cuda
      step physics_cuda_tests 180 python3 -m pytest -q -m cuda tests/test_physics_warp.py \
        -p no:cacheprovider
      step refine_caps 120 python3 bench/refine.py --backend warp --device cuda --scenes 1 \
        --iterations 10 --solver-iterations 8 --ls-iterations 4 ;;
    train)  # issue 6
      step train_step 300 python3 bench/train_step.py --batch 64 --loader-seconds 120
      step train_cuda_tests 120 python3 -m pytest -q -m cuda tests/test_network.py tests/test_cuda.py \
        -p no:cacheprovider ;;
    quality)  # issue 6, a call of its own (15 minutes of training)
      step train_synth 1080 python3 bench/train_synth.py --minutes 15 --out /tmp/train_synth
      cp /tmp/train_synth/learning_curves.png "$out/" 2>/dev/null ;;
    penetration)  # issue 3 follow-up
      step penetration_bench 240 python3 bench/penetration.py --variants tiled atomic
      step penetration_cuda_tests 120 python3 -m pytest -q -m cuda tests/test_penetration.py \
        -p no:cacheprovider ;;
    *) echo "unknown group $g (synth physics train quality penetration)"; exit 2 ;;
  esac
done
