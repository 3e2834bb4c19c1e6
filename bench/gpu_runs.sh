#!/usr/bin/env bash
# Every GPU figure the open issues ask for, in groups that each fit one device call (600 s).
#
#   bash bench/gpu_runs.sh [GROUP...]   GROUP: synth physics physics_tests train quality
#                                       quality_start quality_wait infer cuda_tests penetration
#                                       (default: synth physics); logs go to $OUT (or ./gpu_logs)
#
# Expects the Python packages the GPU machine lacks under /tmp/site (warp-lang, mujoco,
# mujoco-warp and their small deps, hydra-core, omegaconf, antlr4, trimesh, manifold3d, rtree,
# pytorch-kinematics, tensorboard, pytest): `bash ../shared/gpu/prepare-wheels.sh tensorboard
# tensorboard-data-server pytest pluggy iniconfig matplotlib` packs them (check that each one's
# own dependencies are there too), one device call per chunk. Each step has its own timeout so
# that one slow step cannot eat the others' time; a failed step does not stop the rest.
# quality_start runs the 15-minute quality run (QUALITY_MINUTES) in the background, detached,
# logging to /tmp/gpu_bg, so that correctness tests can share the machine in the same call and
# quality_wait (a later call on the same warm machine) collects it; quality runs it in the
# foreground instead (it needs a call of its own: at most 9 minutes of training fit one).
set -u
out="${OUT:-gpu_logs}"
mkdir -p "$out"
export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-/tmp/wcache}" MPLCONFIGDIR="${MPLCONFIGDIR:-/tmp/mpl}"
minutes="${QUALITY_MINUTES:-15}"
bg=/tmp/gpu_bg
groups=("$@")
[ ${#groups[@]} -eq 0 ] && groups=(synth physics)

step() {  # step NAME TIMEOUT_S COMMAND...
  local name=$1 limit=$2
  shift 2
  echo "=== $name ($(date -u +%H:%M:%S), limit ${limit}s): $*"
  timeout "$limit" "$@" > "$out/$name.log" 2>&1
  echo "--- $name exit $? ($(date -u +%H:%M:%S))"
  tail -n 25 "$out/$name.log"
}

nvidia-smi -L
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"
for g in "${groups[@]}"; do
  case "$g" in
    synth)  # issue 4
      step synth_bench 90 python3 bench/synth.py --device cuda --workers 1 --n 4096
      step synth_cuda_tests 100 python3 -m pytest -q -m cuda tests/test_render.py \
        tests/test_synthetic.py -p no:cacheprovider ;;
    physics)  # issue 5 (the first call compiles mujoco-warp's kernels: 50-100 s)
      step refine_bench 240 python3 bench/refine.py --backend warp --device cuda --scenes 1 64
      step physics_validation 100 python3 bench/physics_validation.py --backends mujoco warp-cuda ;;
    physics_tests)  # issue 5
      step physics_cuda_tests 180 python3 -m pytest -q -m cuda tests/test_physics_warp.py \
        -p no:cacheprovider ;;
    train)  # issue 6
      step train_step 240 python3 bench/train_step.py --batch 64 --loader-seconds 120
      step train_cuda_tests 90 python3 -m pytest -q -m cuda tests/test_network.py tests/test_cuda.py \
        -p no:cacheprovider ;;
    quality)  # issue 6, foreground
      step train_synth $((minutes * 60 + 240)) python3 bench/train_synth.py --minutes "$minutes" \
        --out /tmp/train_synth
      cp /tmp/train_synth/learning_curves.png "$out/" 2>/dev/null ;;
    quality_start)  # issue 6, detached; collect with quality_wait
      rm -rf "$bg" && mkdir -p "$bg"
      setsid nohup bash -c "timeout $((minutes * 60 + 300)) python3 bench/train_synth.py \
        --minutes $minutes --out /tmp/train_synth > $bg/train_synth.log 2>&1; echo \$? > $bg/rc" \
        < /dev/null > /dev/null 2>&1 &
      echo "quality run started in the background ($minutes min), log $bg/train_synth.log" ;;
    quality_wait)  # waits at most QUALITY_WAIT_S (default 540) for quality_start's run
      waited=0
      while [ ! -f "$bg/rc" ] && [ "$waited" -lt "${QUALITY_WAIT_S:-540}" ]; do
        sleep 10; waited=$((waited + 10))
      done
      cp "$bg/train_synth.log" "$out/" 2>/dev/null
      cp /tmp/train_synth/learning_curves.png "$out/" 2>/dev/null
      if [ -f "$bg/rc" ]; then echo "--- train_synth exit $(cat "$bg/rc")"
      else echo "--- train_synth still running after ${waited}s"; fi
      tail -n 30 "$out/train_synth.log" 2>/dev/null ;;
    infer)  # issue 8: network images/s (the refine rows on CUDA are refine_bench's)
      step infer_bench 120 python3 bench/infer.py --device cuda --batches 1 64 --refine-scenes 0 ;;
    cuda_tests)  # issues 4, 5, 6 in one pytest (shares the machine with quality_start's run)
      step all_cuda_tests 420 python3 -m pytest -q -m cuda tests/test_render.py \
        tests/test_synthetic.py tests/test_physics_warp.py tests/test_network.py tests/test_cuda.py \
        -p no:cacheprovider ;;
    penetration)  # issue 3 follow-up
      step penetration_bench 240 python3 bench/penetration.py --variants tiled atomic
      step penetration_cuda_tests 120 python3 -m pytest -q -m cuda tests/test_penetration.py \
        -p no:cacheprovider ;;
    *) echo "unknown group $g (synth physics physics_tests train quality quality_start"\
         "quality_wait infer cuda_tests penetration)"; exit 2 ;;
  esac
done
