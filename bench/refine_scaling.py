"""Benchmark: ``hoe-refine`` scenes/s on 1, 2, 4, 8 GPUs (mujoco-warp, one worker per GPU).

    python bench/refine_scaling.py [--gpus 1 2 4 8] [--scenes 256] [--iterations 30]
                                   [--samples 300] [--steps 120] [--batch-scenes 64]
                                   [--backend warp|mujoco] [--workers-list 1 2]
                                   [--data-dir DIR] [--no-warmup] [--run-timeout 600]

The input is a synthetic canonical dataset of ``--scenes`` samples, every one with a hand and an
object (``ensure_synthetic`` with hand_only = object_only = 0, generated on the CPU into
``--data-dir`` and reused from there). For each GPU count n, ``hoe-refine`` runs in its own
subprocess (``python -m hoe_train.refine.cli``) with ``--backend warp --devices
cuda:0,...,cuda:n-1``: n worker processes, each pinned to its card and refining a contiguous
shard of the scenes (``hoe_train/refine/workers.py``); 1 GPU is one in-process worker. The
sampler runs at the paper's settings by default (K = 30 iterations of N = 300 samples of
T = 120 steps). Counts above ``torch.cuda.device_count()`` are skipped with a printed note.

Before the timed runs one untimed ``hoe-refine`` of the first scene (1 iteration, 8 samples, 10
steps, on cuda:0) compiles mujoco-warp's kernels into Warp's kernel cache, so the 1-GPU row does
not absorb the cold compile (50-100 s) that the later rows would then skip. Each timed run still
pays its fixed costs: process start, Warp's start-up and module load on every card, a graph
capture per object group, the contacts of the refined states on MuJoCo C. With few scenes per
GPU these weigh more, so a small ``--scenes`` understates the scaling.

Columns: scenes/s is the output JSON's ``scenes_per_second`` (scenes over the whole run's wall
time, spawning the workers included); worker s are the per-worker seconds of its ``workers``
list (min and max over the workers: their balance), and scenes/s (workers) the scenes over the
slowest worker's seconds; efficiency = scenes/s at n / (n x scenes/s at 1), from the JSON's
figure. The last column checks the results: the largest difference of a scene's refined cost
from the 1-GPU run's (each scene draws its own random stream, so the results do not depend on
the sharding: exactly so on MuJoCo C, where a note after the table lists the scenes that
differ; mujoco-warp gathers contacts with float32 atomics, and 30 iterations of picking the best
samples can turn that rounding into different refined poses, so there the column is a record).

CPU smoke test: ``--backend mujoco --workers-list 1 2 --scenes 4 --iterations 1 --samples 4
--steps 10`` (MuJoCo C worker processes sharing the cores, ``--workers N``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import shlex
import signal
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import cost_diff, git_commit, on_sigterm, print_log_tail, run_logged  # noqa: E402


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4, 8],
                    help="GPU counts (--backend warp)")
    ap.add_argument("--backend", choices=("warp", "mujoco"), default="warp")
    ap.add_argument("--workers-list", type=int, nargs="+", default=[1, 2],
                    help="worker counts (--backend mujoco)")
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--batch-scenes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0, help="hoe-refine's --seed")
    ap.add_argument("--data-seed", type=int, default=0, help="the synthetic dataset's seed")
    ap.add_argument("--data-dir", default=None,
                    help="where the dataset is generated and reused (default: "
                         "$TMPDIR/hoe_refine_scaling)")
    ap.add_argument("--out-dir", default=None,
                    help="the runs' output JSONs and logs (default: a temporary folder)")
    ap.add_argument("--no-warmup", action="store_true",
                    help="skip the untimed compile run (--backend warp)")
    ap.add_argument("--run-timeout", type=float, default=600.0,
                    help="seconds one count's hoe-refine may take")
    return ap


def _refine(args, data: Path, out: Path, placement: list[str], log: Path, *,
            limit: int | None = None, iterations: int | None = None,
            samples: int | None = None, steps: int | None = None) -> int | None:
    """``hoe-refine`` in a subprocess (its own process group, killed on timeout); the exit
    code, None on timeout."""
    cmd = [sys.executable, "-m", "hoe_train.refine.cli", str(data), "--out", str(out),
           "--backend", args.backend, *placement,
           "--iterations", str(iterations or args.iterations),
           "--samples", str(samples or args.samples), "--steps", str(steps or args.steps),
           "--batch-scenes", str(args.batch_scenes), "--seed", str(args.seed)]
    if limit is not None:
        cmd += ["--limit", str(limit)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    # On a timeout, Ctrl-C or SIGTERM: hoe-refine's process group, its workers too, is killed.
    return run_logged(cmd, env, log, args.run_timeout, header=f"$ {shlex.join(cmd)}\n")


def _report_failure(n, rc, log: Path, timeout: float) -> str:
    why = f"timed out after {timeout:.0f} s" if rc is None else f"failed (exit {rc})"
    print_log_tail(n, why, log)
    return why


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    signal.signal(signal.SIGTERM, on_sigterm)
    warp = args.backend == "warp"
    label = "GPUs" if warp else "workers"
    wanted = args.gpus if warp else args.workers_list
    if any(n < 1 for n in wanted) or args.scenes < 1:
        raise SystemExit("refine_scaling: counts and --scenes must be >= 1")
    counts = []
    if warp:
        from hoe_train.physics.backend import visible_cuda_count  # no CUDA context

        visible = visible_cuda_count()
        for n in dict.fromkeys(wanted):
            if n > visible:
                print(f"# note: skipping {n} GPUs: torch.cuda.device_count() is {visible}")
            else:
                counts.append(n)
    else:
        counts = list(dict.fromkeys(wanted))
    if not counts:
        print("# nothing to measure")
        return 1
    for n in counts:
        if n > args.scenes:
            print(f"# note: {n} {label} for {args.scenes} scenes: hoe-refine starts only "
                  f"{args.scenes} workers")

    print(f"# refine_scaling: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, "
          f"commit {git_commit()}")
    print(f"# command: python bench/refine_scaling.py {shlex.join(argv or sys.argv[1:])}")
    print(f"# hoe-refine --backend {args.backend}: {args.scenes} synthetic scenes (seed "
          f"{args.data_seed}), K={args.iterations} N={args.samples} T={args.steps}, "
          f"batch-scenes {args.batch_scenes}; {label}: {', '.join(map(str, counts))}")
    from hoe_train.data.default import ensure_synthetic

    t0 = time.perf_counter()
    data_dir = Path(args.data_dir or Path(tempfile.gettempdir()) / "hoe_refine_scaling")
    data = ensure_synthetic(data_dir, args.scenes, args.data_seed, hand_only=0.0,
                            object_only=0.0, progress=False, device="cpu")
    print(f"# dataset ready in {time.perf_counter() - t0:.1f} s: {data}")
    out_dir = Path(args.out_dir or tempfile.mkdtemp(prefix="hoe_refine_scaling_"))
    out_dir.mkdir(parents=True, exist_ok=True)

    def placement(n: int) -> list[str]:
        if warp:
            return ["--devices", ",".join(f"cuda:{i}" for i in range(n))]
        return ["--workers", str(n)]

    if warp and not args.no_warmup:
        t0 = time.perf_counter()
        log = out_dir / "warmup.log"
        rc = _refine(args, data, out_dir / "warmup.json", placement(1), log, limit=1,
                     iterations=1, samples=8, steps=10)
        if rc != 0:
            _report_failure("warm-up", rc, log, args.run_timeout)
            return 1
        print(f"# warm-up (kernel compile or cache load) {time.perf_counter() - t0:.1f} s")

    results: dict[int, dict | str] = {}
    for n in counts:
        out, log = out_dir / f"refine_{args.backend}_{n}.json", out_dir / f"refine_{n}.log"
        out.unlink(missing_ok=True)
        rc = _refine(args, data, out, placement(n), log)
        if rc != 0 or not out.is_file():
            results[n] = _report_failure(n, rc, log, args.run_timeout)
            continue
        payload = json.loads(out.read_text())
        results[n] = r = dict(
            scenes=len(payload["scenes"]), seconds=payload["seconds"],
            sps=payload["scenes_per_second"], workers=payload["workers"],
            costs=[s["cost"] for s in payload["scenes"]], backend=payload["backend"])
        ws = [w["seconds"] for w in r["workers"]]
        print(f"# {n}: {r['sps']:.3f} scenes/s, {r['seconds']:.1f} s, {len(ws)} worker(s) "
              f"{min(ws):.1f}-{max(ws):.1f} s on {', '.join(w['device'] for w in r['workers'])}")

    print(f"\nhoe-refine ({args.backend}), {args.scenes} scenes, K={args.iterations} "
          f"N={args.samples} T={args.steps}:\n")
    print(f"| {label} | worker processes | scenes | wall s | scenes/s | worker s (min-max) | "
          "scenes/s (workers) | efficiency | max cost diff vs 1 |")
    print("|---|---|---|---|---|---|---|---|---|")
    notes = []
    base = results.get(1)
    base = base if isinstance(base, dict) else None
    for n, r in results.items():
        if isinstance(r, str):
            print(f"| {n} | | | {r} | | | | | |")
            continue
        ws = [w["seconds"] for w in r["workers"]]
        eff = r["sps"] / (n * base["sps"]) if base else math.nan
        diff, differ = cost_diff(r["costs"], base["costs"]) if base else (math.nan, [])
        if differ and n != 1 and not warp:  # mujoco-warp differs by float32 atomics
            notes.append(f"# note: with {n} {label}, {len(differ)} scene(s) differ from the "
                         f"1-{label[:-1]} run (first: {', '.join(differ[:5])}); the results "
                         "should not depend on the sharding")
        print(f"| {n} | {len(ws)} | {r['scenes']} | {r['seconds']:.1f} | {r['sps']:.3f} | "
              f"{min(ws):.1f}-{max(ws):.1f} | {r['scenes'] / max(ws):.3f} | "
              f"{'n/a' if math.isnan(eff) else f'{eff:.2f}'} | "
              f"{'n/a' if math.isnan(diff) else f'{diff:.2g}'} |")
    for line in notes:
        print(line)
    return 0 if all(isinstance(r, dict) for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
