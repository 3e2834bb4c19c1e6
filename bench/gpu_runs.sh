#!/usr/bin/env bash
# Every GPU figure the open issues ask for, in groups that each fit one device call (600 s).
#
#   bash bench/gpu_runs.sh [GROUP...]   GROUP: synth synth_tests physics physics_tests train
#                                       train_compile
#                                       train_compile_step quality
#                                       quality_start quality_wait infer cuda_tests penetration
#                                       multigpu multigpu_train multigpu_refine
#                                       refine19 refine19_hull refine19_paper refine19_validate
#                                       refine19_new refine19_profile refine19_old
#                                       refine20_cpu refine20_gpu refine20_validate synth20
#                                       refine20v_cpu refine20v_gpu refine20v_default
#                                       (default: synth physics); logs go to $OUT (or ./gpu_logs)
#
# Expects the Python packages the GPU machine lacks under /tmp/site (warp-lang, mujoco,
# mujoco-warp and their small deps, hydra-core, omegaconf, antlr4, trimesh, manifold3d, rtree,
# pytorch-kinematics, safetensors, tensorboard, matplotlib, pytest). bench/gpu_pack.py carries
# them in three calls of 60 MiB (xz members; see its docstring): the first call already unpacks
# everything but warp (enough for `infer`), the second warp's CUDA library (enough for `synth`'s
# benchmarks, `physics` and `train`: Warp then runs without its CPU compiler), the third
# warp-clang (needed by the CUDA tests, which compare against Warp's CPU device). Expect a machine
# to be taken back after any call: keep each call useful on its own. Each step has its own
# timeout so that one slow step cannot eat the others' time; a failed step does not stop the
# rest.
# quality_start runs the 15-minute quality run (QUALITY_MINUTES) in the background, detached,
# logging to /tmp/gpu_bg, so that correctness tests can share the machine in the same call and
# quality_wait (a later call on the same warm machine) collects it; quality runs it in the
# foreground instead (it needs a call of its own: at most 9 minutes of training fit one).
# QUALITY_GEN_WORKERS (default 1) sets the generation processes of the quality run's data,
# QUALITY_COMPILE (default loss: 1.9x the eager step on the H200, compiled in 66-161 s, which
# count against the run's time) its trainer.compile.
#
# multigpu (a machine of 2, 4 or 8 GPUs; counts above the visible GPUs are skipped with a note)
# runs bench/ddp_scaling.py (stage-2 DDP images/s on 1, 2, 4, 8 GPUs) and then
# bench/refine_scaling.py (hoe-refine scenes/s, mujoco-warp, one worker per GPU) in one call;
# multigpu_train and multigpu_refine run one of them each. Budget of the 600 s: ddp_scaling
# starts a fresh process group per count (start-up, 10 warm-up and 30 timed steps: about 20-40
# s each, 100 s at most per count, 200 s in all). refine_scaling keeps the paper's settings
# (K = 30, N = 300, T = 120), so --scenes is what fits: the synthetic scenes hold nearly one
# object per scene at these sizes (the seed-0 set: 15 distinct objects in the first 16 scenes,
# 25 in 32), mujoco-warp runs each object as its own launch at about 0.18 s per iteration of
# 300 worlds on an H100 (bench/RESULTS.md, the development run), so 1 GPU needs about
# objects x 30 x 0.18 s plus start-up: ~110 s for 16 scenes, ~175 s for 32; 2, 4 and 8 GPUs
# take roughly 0.6, 0.35 and 0.25 of that, and the untimed warm-up's cold compile of
# mujoco-warp's kernels 50-100 s. So multigpu refines 16 scenes (~350 s with the compile, limit
# 350 s, 200 s per count) and multigpu_refine, in a call of its own, 32 (~500 s, limit 560 s).
# These are estimates from one-GPU timings of another scene; the per-count lines in the logs
# keep what finished if a step runs out.
#
# refine19 (issue 19, one call): bench/refine_profile.py on the palm-up scene at 300 and 19,200
# worlds with the solver sweep (it pays the cold compile of mujoco-warp's kernels, 50-100 s;
# limit 200 s), then bench/refine_mixed.py: hoe-refine on 64 scenes of 64 distinct objects and
# on one scene, the old tree (.bench_old: `git archive OLD | tar -x -C .bench_old`, carried)
# against the working tree, after the warm-ups (limit 380 s, 200 s a run). At K = 30 the old
# tree's one launch per object needs about 64 x 30 x 0.18 s = 350 s for the 64 scenes alone,
# so refine19 runs K = 10 (N = 300, T = 120): about 120-160 s old, 10-30 s new, plus start-up
# and the warm-ups. refine19_paper: the working tree alone at the paper's K = 30 (limit 300
# s). refine19_hull: refine_profile on the 64 mixed scenes at 19,200 worlds with maxhullvert
# caps (the palm-up scene's box has 8 hull vertices: no cap bites there). refine19_validate:
# physics_validation on MuJoCo C and mujoco-warp CUDA, and the CUDA tests of
# tests/test_physics_warp.py (these need warp-clang, the third part: they compare against
# Warp's CPU device).
# The device calls of issue 19, as the package parts allow (p0 and p1 leave no room for
# .bench_old beside them: 60 MiB + the 2 MiB tree is nearly the 64 MiB limit): call 1 unpacks p0; call 2
# unpacks p1 and runs refine19_new (the profile, then the paper settings); call 3 carries p2
# and .bench_old and runs refine19_old (old against new at K = 10, then refine19_validate).
# refine20_* (issue 20 and the re-measure of issue 19, 2026-12-21, eleventh session). The
# synthetic input of 64 distinct objects is made here (generating it needs warp-clang) and
# carried: .cache/bench/mixed-g3-n64-seed0-r62-b32.json (REFINE_INPUT). Call 1 carries p0 (every
# package but warp) and runs refine20_cpu: bench/refine_held.py on MuJoCo C on the machine's
# cores, 32 scenes, both cost forms, paper settings (about 35 M world-steps a form: 2-4 min on
# 16 cores), useful alone. Call 2 carries p1 (warp's CUDA library) and runs refine20_gpu: the
# same on mujoco-warp CUDA, 64 scenes (the cold kernel compile, 50-100 s, comes first). Call 3
# carries p2 (warp-clang) and runs refine20_validate: issue 19's end-to-end figures again
# (refine19_paper: the record kernel now computes the wrench on the device), physics_validation
# on the new validation scenes, and the CUDA physics tests. Disp. (Hasson) needs pybullet, which
# the packages lack: `python bench/refine_held.py --rescore FILE` adds it on the CPU afterwards.
# refine20v_* (issue 20, twelfth session): the held form with its penetration term C_P against
# its settings, all rows with --metrics-later (the states only: Inter., Disp., SC and Disp.
# (Hasson) come from `bench/refine_held.py --rescore FILE` on the development machine, which has
# pybullet, so no device minute goes to CPU metrics). Call 1 (p0, no warp): refine20v_cpu, the
# default held form on MuJoCo C over every core, 16 scenes at paper settings (about 36 s a
# scene on 2 cores: ~1-2 min on 16), useful alone. Call 2 (p1): refine20v_gpu, 64 scenes on
# mujoco-warp CUDA: the default (held, penetration 4 mm, hand 1 cm), hand_scale 7 mm, and
# without the penetration term; the cold compile (50-100 s) and then about 110 s a row (the eleventh
# session's 106 s), so the third row may not fit: each row's states are written as it ends.
# synth20 (issue 20: generation with the physics verdicts at >= 1,000 samples/s on one GPU; needs
# p0 and p1, not warp-clang) runs bench/synth.py in one process with --stages, which prints each
# batch's seconds by named stage as the batch ends (synth.simulate.* of the verdicts,
# physics.compile / write / union / capture / run of mujoco-warp) and any stage of 5 s or more
# at once, so a step cut off by its timeout still says where the time went. Step 1
# (synth20_profile, limit 200 s): a warm-up batch of 512 (it pays the cold compile of
# mujoco-warp's and the renderer's kernels, 50-100 s, builds the catalogue's shared Model and
# captures a graph for each new world count), then the end to end at batch 512 with the verdicts
# and without. Step 2 (synth20_e2e, limit 130 s): the same at batch 1024 (2048 samples after a
# warm-up batch), the kernels then loaded from the warp cache. Expected (CPU profile of
# 2026-12-22, same code; the GPU machine's cores are faster): the verdicts simulate about 3
# scenes a sample (the held-or-dropped rollout of each grasp, 4-6 rounds of redrawn candidates,
# the final Disp. rollout), about 7 launches of T = 120 a batch whatever its size (1.5-3 ms a
# step at 300-2,000 worlds: 1.5-2.5 s a batch), and the host builds and writes each scene (no
# MJCF or compile since the object templates; scenes_of, the template write and the start state:
# about 3-4 ms a scene on the CPU here): so about 100-300 samples/s with the verdicts, host-bound,
# and some 1,000-2,000 without; the stage lines give the split.
set -u
out="${OUT:-gpu_logs}"
refine_input="${REFINE_INPUT:-.cache/bench/mixed-g3-n64-seed0-r62-b32.json}"
mkdir -p "$out"
export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-/tmp/wcache}" MPLCONFIGDIR="${MPLCONFIGDIR:-/tmp/mpl}"
minutes="${QUALITY_MINUTES:-15}"
quality_compile="${QUALITY_COMPILE:-loss}"  # trainer.compile of the quality run (none: eager)
# NVLink multicast off in NCCL, PyTorch and NVSHMEM (the GPU machines' own setting; kept so here)
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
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

ddp_scaling() {  # the multi-GPU issue: training images/s on 1, 2, 4, 8 GPUs
  step ddp_scaling 200 python3 bench/ddp_scaling.py --gpus 1 2 4 8 --batch 64 --warmup 10 \
    --steps 30 --child-timeout 100
}

refine_scaling() {  # refine_scaling SCENES STEP_LIMIT_S PER_COUNT_LIMIT_S: scenes/s, same counts
  step refine_scaling "$2" python3 bench/refine_scaling.py --gpus 1 2 4 8 --scenes "$1" \
    --iterations 30 --samples 300 --steps 120 --run-timeout "$3" --out-dir /tmp/refine_scaling
}

# refine19's trees: the old one where the caller carried it
refine19_trees=(--trees new=.)
if [ -d .bench_old/hoe_train ]; then refine19_trees+=(old=.bench_old)
else echo "note: no .bench_old/hoe_train: refine19 measures the working tree alone"; fi

nvidia-smi -L
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"
for g in "${groups[@]}"; do
  case "$g" in
    synth)  # issue 4: one process (several CUDA contexts time-slice the card: 4 and 8 workers
      # were slower than 1 on 2026-12-13), end to end at batch sizes 512-2048
      step synth_bench 150 python3 bench/synth.py --device cuda --workers 1 --n 8192 \
        --batch-size 512 --sweep 256 1024 2048 --profile
      step synth_bench_b1024 120 python3 bench/synth.py --device cuda --workers 1 \
        --batch-size 1024 --n 16384
      step synth_bench_b2048 120 python3 bench/synth.py --device cuda --workers 1 \
        --batch-size 2048 --n 16384 ;;
    synth_tests)  # issue 4: needs warp-clang (the tests compare against Warp's CPU device)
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
        tests/test_datamodule.py -p no:cacheprovider ;;
    train_compile)  # issue 6: the step with the loss under torch.compile, fed by the loader
      # (compilation 66-161 s, then 30 steps and 120 s with the DataLoader; about 8 minutes)
      step loss_ops 150 python3 bench/loss_ops.py --device cuda --batch 64
      step train_step_compile_loss 330 python3 bench/train_step.py --batch 64 --compile loss \
        --loader-seconds 120 ;;
    train_compile_step)  # issue 6: the whole step compiled, with CUDA graphs
      step train_step_compile_step 300 python3 bench/train_step.py --batch 64 --compile step \
        --compile-mode reduce-overhead ;;
    quality)  # issue 6, foreground
      step train_synth $((minutes * 60 + 240)) python3 bench/train_synth.py --minutes "$minutes" \
        --gen-workers "${QUALITY_GEN_WORKERS:-1}" --compile "$quality_compile" --out /tmp/train_synth
      cp /tmp/train_synth/learning_curves.png "$out/" 2>/dev/null ;;
    quality_start)  # issue 6, detached; collect with quality_wait
      rm -rf "$bg" && mkdir -p "$bg"
      setsid nohup bash -c "timeout $((minutes * 60 + 300)) python3 bench/train_synth.py \
        --minutes $minutes --compile $quality_compile --out /tmp/train_synth \
        > $bg/train_synth.log 2>&1; echo \$? > $bg/rc" \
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
        tests/test_datamodule.py -p no:cacheprovider ;;
    penetration)  # issue 3 follow-up
      step penetration_bench 240 python3 bench/penetration.py --variants tiled atomic
      step penetration_cuda_tests 120 python3 -m pytest -q -m cuda tests/test_penetration.py \
        -p no:cacheprovider ;;
    multigpu)  # the multi-GPU issue, both scripts in one call (see the header for the budget)
      ddp_scaling
      refine_scaling 16 350 200 ;;
    multigpu_train)
      ddp_scaling ;;
    multigpu_refine)  # a call of its own: twice the scenes
      refine_scaling 32 560 330 ;;
    refine19)  # issue 19: the step's profile, then old vs new tree end to end
      step refine19_profile 200 python3 bench/refine_profile.py --device cuda --worlds 300 19200 \
        --steps 20 --solver 50/20 20/10 10/5 --maxhullvert 0 --out-dir "$out"
      step refine19_mixed 380 python3 bench/refine_mixed.py "${refine19_trees[@]}" \
        --scenes 64 1 --iterations 10 --samples 300 --steps 120 --run-timeout 200 \
        --out-dir /tmp/refine19_mixed
      cp /tmp/refine19_mixed/refine_mixed.json "$out/" 2>/dev/null ;;
    refine19_hull)  # issue 19: hull vertex caps on the 64 distinct objects
      step refine19_hull 300 python3 bench/refine_profile.py --device cuda --scenes mixed \
        --mixed-scenes 64 --worlds 19200 --steps 20 --solver 50/20 --maxhullvert 0 64 32 16 ;;
    refine19_paper)  # issue 19: the working tree at the paper's settings
      step refine19_paper 300 python3 bench/refine_mixed.py --trees new=. --scenes 64 1 \
        --iterations 30 --samples 300 --steps 120 --run-timeout 200 \
        --out-dir /tmp/refine19_paper
      cp /tmp/refine19_paper/refine_mixed.json "$out/refine_paper.json" 2>/dev/null ;;
    refine19_new)  # issue 19, call 2: the profile, then the working tree at the paper's K
      bash "$0" refine19_profile refine19_paper ;;
    refine19_profile)
      step refine19_profile 200 python3 bench/refine_profile.py --device cuda --worlds 300 19200 \
        --steps 20 --solver 50/20 20/10 10/5 --maxhullvert 0 --out-dir "$out" ;;
    refine19_old)  # issue 19, call 3 (with .bench_old and warp-clang): old against new
      step refine19_mixed 380 python3 bench/refine_mixed.py "${refine19_trees[@]}" \
        --scenes 64 1 --iterations 10 --samples 300 --steps 120 --run-timeout 200 \
        --out-dir /tmp/refine19_mixed
      cp /tmp/refine19_mixed/refine_mixed.json "$out/" 2>/dev/null
      bash "$0" refine19_validate ;;
    refine20_cpu)  # issue 20, call 1 (p0 only: no warp): MuJoCo C on every core
      step refine20_cpu 560 python3 bench/refine_held.py --scenes ${REFINE_CPU_SCENES:-32} --backend mujoco \
        --input "$refine_input" --out "$out/refine_held_cpu.json" ;;
    refine20_gpu)  # issue 20, call 2 (p1): mujoco-warp on CUDA, 64 scenes
      step refine20_gpu 570 python3 bench/refine_held.py --scenes 64 --backend warp \
        --device cuda --input "$refine_input" --out "$out/refine_held_gpu.json" ;;
    refine20v_cpu)  # issue 20 (twelfth session), call 1 (p0 only): MuJoCo C on every core
      step refine20v_cpu 300 python3 bench/refine_held.py --scenes 16 --forms held \
        --backend mujoco --metrics-later --input "$refine_input" \
        --out "$out/refine_variants_cpu.json" ;;
    refine20v_gpu)  # issue 20 (twelfth session), call 2 (p1): 64 scenes, three settings
      step refine20v_gpu 570 python3 bench/refine_held.py --scenes 64 --forms held \
        --backend warp --device cuda --metrics-later --input "$refine_input" \
        --variant hs7=hand_scale:0.007 --variant nopen=without:penetration \
        --out "$out/refine_variants_gpu.json" ;;
    refine20v_default)  # issue 20: the current defaults alone, 64 scenes (p1; ~150 s)
      step refine20v_default 300 python3 bench/refine_held.py --scenes 64 --forms held \
        --backend warp --device cuda --metrics-later --input "$refine_input" \
        --out "$out/refine_default_gpu.json" ;;
    refine20_validate)  # issue 20, call 3 (p2): issue 19 again, validation, CUDA tests
      step refine19_paper 300 python3 bench/refine_mixed.py --trees new=. --scenes 64 1 \
        --iterations 30 --samples 300 --steps 120 --run-timeout 200 \
        --data-dir "$(dirname "$refine_input")" --out-dir /tmp/refine19_paper
      cp /tmp/refine19_paper/refine_mixed.json "$out/refine_paper.json" 2>/dev/null
      bash "$0" refine19_validate ;;
    refine19_validate)  # issue 19: the refinement's physics still right (needs warp-clang)
      step refine19_physics_validation 100 python3 bench/physics_validation.py \
        --backends mujoco warp-cuda
      step refine19_physics_cuda_tests 180 python3 -m pytest -q -m cuda \
        tests/test_physics_warp.py -p no:cacheprovider ;;
    synth20)  # issue 20: the verdicts' cost by stage, then samples/s with and without them
      step synth20_profile 200 python3 bench/synth.py --device cuda --workers 1 --e2e-only \
        --stages --warmup 512 --n 512 --batch-size 512 --verdicts both
      step synth20_e2e 130 python3 bench/synth.py --device cuda --workers 1 --e2e-only \
        --stages --warmup 1024 --n 2048 --batch-size 1024 --verdicts both ;;
    *) echo "unknown group $g (synth synth_tests physics physics_tests train train_compile"\
         "train_compile_step quality"\
         "quality_start"\
         "quality_wait infer cuda_tests penetration multigpu multigpu_train"\
         "multigpu_refine refine19 refine19_new refine19_profile refine19_old refine19_hull"\
         "refine19_paper refine19_validate refine20_cpu refine20_gpu refine20_validate"\
         "refine20v_cpu refine20v_gpu refine20v_default synth20)"
       exit 2 ;;
  esac
done
