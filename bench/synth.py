"""Benchmark: the built-in synthetic dataset, samples per second end to end and per stage.

    python bench/synth.py [--n 256] [--workers 2] [--batch-size 32] [--device cpu|cuda]
                          [--sweep 32 128 256] [--profile] [--stages] [--e2e-only]
                          [--warmup N] [--verdicts on|off|both]
    python bench/synth.py --quality 48 [--baseline DIR] [--seed 0]

With ``--device cuda`` grasps, kinematics, rendering, backgrounds and shading run on the GPU
(``generate_batch``'s device); the objects' crop boxes, the sample assembly and the shard
writes (in a thread beside generation) stay on the host.

End to end is ``hoe-synth``'s writer (grasps, physics verdicts, rendering, shading, checks,
shard writes) into a temporary folder with the given number of worker processes. The stage rows
time one batch in this process: grasp synthesis, the whole batch generation, and the ray-cast
render alone (batch 16, 256x256, 16 ellipsoids + a 2k-triangle mesh) on the chosen device; the
batch generation is also timed without the physics verdicts and with those of the first grasps only
(``keep_unstable``: one rollout of each hand-and-object sample, no redraws). ``--sweep`` times the
in-process batch generation at each batch size (on a GPU the grasp sweeps and the hand model are
bound by kernel launches, so the time per sample falls with the batch); ``--profile`` prints
where one batch's time goes, by the generator's named stages (``synth.*``) and by operation,
host and device.

``--stages`` prints, as each batch of this process ends (flushed, so that a run cut off by a
timeout still says where its time went), the batch's seconds by named stage
(``hoe_train.stages``: ``synth.*`` of the generator, ``physics.*`` of the backend: compile,
write, union, capture, run; outer stages include inner ones), and at once any single stage
that took 5 s or more. ``--e2e-only`` skips the stage rows and times the end to end alone;
``--warmup N`` first generates one batch of N samples in this process (the kernels' compile,
the backend's caches and captured graphs: the steady state the end to end then measures, with
one worker: in this process); ``--verdicts both`` times the end to end with the physics
verdicts and then without them (``off``: without only).

``--quality N`` measures the ground truth instead: N hand-and-object samples (batches of
``--batch-size``, ``--seed``) generated in this process, each re-simulated from its stored values
as evaluation simulates a ground truth (``hoe_train.data.verdict``: the scene of
``evaluation.simulate.scenes_of``, MuJoCo C, T = 120) for its held verdict and Disp., and its
max penetration (``metrics.contact.max_penetration``: the smoothed ellipsoid-hand mesh, 32
segments, in the posed object mesh); with ``--baseline DIR`` the same for the samples of the
generator in DIR (e.g. ``git archive <commit> | tar -x -C DIR``), generated there in a
subprocess and measured here, in the same run. Targets (issue 20): held >= 95 %, median Disp.
<= 5 mm, median max penetration <= 5 mm.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.data.grasps import sample_grasps  # noqa: E402
from hoe_train.data.synth_cli import write_synthetic  # noqa: E402
from hoe_train.data.synthetic import SynthConfig, generate_batch  # noqa: E402
from hoe_train.stages import listen  # noqa: E402

SLOW_STAGE = 5.0  # [s]: a stage this long is printed as it ends


class _StagePrinter:
    """A stage listener: each batch's seconds by stage, one line as the batch ends (the
    generator's outermost stage, synth.batch), and any slow stage at once."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.batches = 0

    def __call__(self, name: str, seconds: float) -> None:
        if name != "synth.batch":
            self.seconds[name] = self.seconds.get(name, 0.0) + seconds
            self.calls[name] = self.calls.get(name, 0) + 1
            if seconds >= SLOW_STAGE:
                print(f"#   slow stage {name}: {seconds:.1f} s", flush=True)
            return
        rows = " | ".join(f"{k} {v:.2f}/{self.calls[k]}" for k, v in sorted(self.seconds.items()))
        print(f"# stages, batch {self.batches} ({seconds:.2f} s; s/calls): {rows}", flush=True)
        self.batches += 1
        self.seconds, self.calls = {}, {}


def _best(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--workers", type=int, default=None,
                    help="generation processes (default: 1 on a GPU, whose contexts would "
                         "time-slice the card, else the CPU count)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--sweep", type=int, nargs="*", default=[],
                    help="batch sizes to time generate_batch at")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--stages", action="store_true",
                    help="print each batch's seconds by named stage as it ends")
    ap.add_argument("--e2e-only", action="store_true", help="the end to end figure alone")
    ap.add_argument("--warmup", type=int, default=0, metavar="N",
                    help="first generate one batch of N samples in this process")
    ap.add_argument("--verdicts", choices=("on", "off", "both"), default="on",
                    help="end to end with the physics verdicts, without, or both")
    ap.add_argument("--quality", type=int, default=0, metavar="N",
                    help="measure N hand-and-object samples of the ground truth instead")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="with --quality: also measure the generator of this source folder")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.quality:
        _quality_report(args)
        return
    if args.workers is None:
        args.workers = 1 if args.device.startswith("cuda") else os.cpu_count() or 1
    print(f"# synth bench: cpus={os.cpu_count()}, workers={args.workers}, device={args.device}",
          flush=True)
    with listen(_StagePrinter()) if args.stages else contextlib.nullcontext():
        _run(args)


def _run(args) -> None:
    bs = args.batch_size
    dev = args.device
    if args.warmup:
        t = time.perf_counter()
        generate_batch(0, 10**6, args.warmup, device=dev)
        print(f"warm-up ({dev})    : {time.perf_counter() - t:8.1f} s (one batch of {args.warmup}"
              ", in this process)", flush=True)
    if not args.e2e_only:
        _stage_rows(args)
    for simulate in {"on": (True,), "off": (False,), "both": (True, False)}[args.verdicts]:
        with tempfile.TemporaryDirectory() as tmp:
            summary = write_synthetic(Path(tmp) / "ds", args.n, seed=0, workers=args.workers,
                                      batch_size=bs, progress=False, device=dev,
                                      simulate=simulate)
        label = "end to end" + ("" if simulate else ", no verdicts")
        print(f"{label:18s}: {summary['samples_per_s']:8.1f} samples/s ({args.n} samples, "
              f"batch {bs}, {args.workers} workers, {summary['seconds']:.1f} s)", flush=True)
    if args.profile:  # last: a diagnostic, after every figure
        _profile(bs, dev)


def _stage_rows(args) -> None:
    """Grasp synthesis, the in-process batch generation (with and without the verdicts), the
    sweep and the render alone."""
    bs = args.batch_size
    sizes = torch.full((bs, 3), 0.06, dtype=torch.float64)
    dev = args.device
    t = _best(lambda: sample_grasps(sizes, generator=torch.Generator().manual_seed(0),
                                    device=dev), 2)
    print(f"grasps ({dev})      : {t / bs * 1e3:8.2f} ms per sample (batch {bs})", flush=True)
    t = _best(lambda: generate_batch(0, 1, bs, device=dev), 2)
    print(f"generate_batch ({dev}): {t / bs * 1e3:8.2f} ms per sample (batch {bs}, one process)",
          flush=True)
    for label, cfg in (("no verdicts", SynthConfig(simulate=False)),
                       ("first grasps", SynthConfig(keep_unstable=True))):
        t = _best(lambda c=cfg: generate_batch(0, 1, bs, c, device=dev), 2)
        print(f"  {label + ' (' + dev + ')':24s}: {t / bs * 1e3:8.2f} ms per sample (batch {bs}; "
              "the physics verdicts left out, or of the first grasps only)", flush=True)
    for size in args.sweep:
        t = _best(lambda s=size: generate_batch(0, 1, s, device=dev), 2)
        print(f"generate_batch ({dev}): {t / size * 1e3:8.2f} ms per sample (batch {size}, "
              f"one process; {size / t:7.1f} samples/s)", flush=True)
    if args.device == "cuda":
        import trimesh

        from hoe_train.render import render

        b = 16
        c = torch.zeros(b, 17, 3, device="cuda")
        c[..., 2] = 0.5
        r = torch.full((b, 17, 3), 0.01, device="cuda")
        rot = torch.eye(3, device="cuda").expand(b, 17, 3, 3).contiguous()
        k = torch.tensor([[600.0, 0, 127.5], [0, 600.0, 127.5], [0, 0, 1]], device="cuda")
        mesh = trimesh.creation.capsule(height=0.06, radius=0.03, count=[32, 32])
        poses = torch.eye(4, device="cuda").repeat(b, 1, 1)
        poses[:, 2, 3] = 0.45
        kw = dict(meshes=[mesh] * b, mesh_poses=poses)

        def run():
            render(c, r, rot, k, 256, 256, **kw)
            torch.cuda.synchronize()

        t = _best(run, 5)
        print(f"render (cuda)     : {t / b * 1e3:8.3f} ms per image (batch {b})", flush=True)


def _profile(batch_size: int, device: str) -> None:
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU]
    if device == "cuda":
        activities.append(ProfilerActivity.CUDA)
    with profile(activities=activities) as prof:
        generate_batch(0, 2, batch_size, device=device)
        if device == "cuda":
            torch.cuda.synchronize()
    table = prof.key_averages()
    stages = sorted((e for e in table if e.key.startswith("synth.")),
                    key=lambda e: -e.cpu_time_total)
    wall = sum(e.cpu_time_total for e in stages)
    print(f"profile of one batch of {batch_size} ({device}); stages (host time, includes waits "
          "for the device):")
    for e in stages:
        print(f"  {e.key:22s} {e.cpu_time_total / 1e3:8.2f} ms  {e.count:3d} calls")
    print(f"  {'(stages total)':22s} {wall / 1e3:8.2f} ms")
    print(table.table(sort_by="self_cpu_time_total", row_limit=15))
    if device == "cuda":
        print(table.table(sort_by="self_device_time_total", row_limit=10))


# Run in a subprocess with PYTHONPATH=<baseline>: its generator's hand-and-object samples,
# the fields a ground-truth scene needs, to an npz (an older format has fewer flags).
_BASELINE = """
import sys, time, numpy as np, torch
torch.set_num_threads(1)
from hoe_train.data.synthetic import SynthConfig, generate_batch
n, bs, seed, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
generate_batch(seed, 10**5, 2, SynthConfig(hand_only=0.0, object_only=0.0))  # warm-up
t = time.perf_counter()
rows = [s for i in range(-(-n // bs))
        for s in generate_batch(seed, i, min(bs, n - i * bs),
                                SynthConfig(hand_only=0.0, object_only=0.0))]
sec = time.perf_counter() - t
keys = [k for k in rows[0] if not isinstance(rows[0][k], str) and k not in
        ("image", "hand_mask", "object_mask")]
np.savez(out, seconds=sec, **{k: np.stack([r[k] for r in rows]) for k in keys},
         **{k: np.array([r[k] for r in rows]) for k in
            ("sample_id", "object_id", "object_mesh", "source")})
"""


def _generate(n: int, bs: int, seed: int) -> tuple[list[dict], float]:
    """n hand-and-object samples of this checkout's generator, and the seconds they took."""
    from hoe_train.data.synthetic import SynthConfig, generate_batch

    cfg = SynthConfig(hand_only=0.0, object_only=0.0)
    generate_batch(seed, 10**5, 2, cfg)  # warm-up: the catalogue, its geometry, MuJoCo
    t = time.perf_counter()
    rows = [s for i in range(-(-n // bs)) for s in generate_batch(seed, i, min(bs, n - i * bs),
                                                                   cfg)]
    return rows, time.perf_counter() - t


def _baseline(folder: Path, n: int, bs: int, seed: int) -> tuple[list[dict], float]:
    """The same from the generator in ``folder``, as sample dicts of this checkout's format
    (the flags it lacks absent)."""
    from hoe_train.data.schema import FLAGS

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "baseline.npz"
        env = {**os.environ, "PYTHONPATH": str(folder.resolve())}
        subprocess.run([sys.executable, "-c", _BASELINE, str(n), str(bs), str(seed), str(out)],
                       env=env, check=True, cwd=tmp)
        data = dict(np.load(out))
    seconds = float(data.pop("seconds"))
    old = data.pop("has")
    has = np.zeros((n, len(FLAGS)), bool)
    has[:, :old.shape[1]] = old
    rows = [{k: (str(v[i]) if v.dtype.kind == "U" else v[i]) for k, v in data.items()}
            for i in range(n)]
    for i, r in enumerate(rows):
        r["has"] = has[i]
    return rows, seconds


def _measure(rows: list[dict]) -> dict:
    """Held share, median Disp. [mm] and median max penetration [mm] of the samples, each
    re-simulated from its stored values; and how many stored verdicts the re-simulation
    reproduces (where the samples carry them)."""
    import trimesh

    from hoe_train.data.schema import FLAGS
    from hoe_train.data.verdict import (
        displacement,
        ground_truth_scenes,
        held_and_cost,
        verdict_backend,
    )
    from hoe_train.evaluation.estimates import gt_estimates, state_of
    from hoe_train.evaluation.simulate import posed_object_mesh
    from hoe_train.hand.mesh import hand_mesh
    from hoe_train.metrics.contact import max_penetration

    scenes, skipped = ground_truth_scenes(rows)
    backend = verdict_backend("mujoco", threads=os.cpu_count())
    held, _ = held_and_cost(scenes, backend)
    disp = displacement(scenes, backend) * 1e3
    est = gt_estimates(rows)
    state = state_of(est)
    pen = []
    for i, r in enumerate(rows):
        obj = posed_object_mesh(r, est, i, is_gt=True)
        assert isinstance(obj, trimesh.Trimesh), r["sample_id"]
        pen.append(max_penetration(hand_mesh(state, i, smooth=True, segments=32), obj) * 1e3)
    sim = FLAGS.index("simulation")
    stored = [i for i, r in enumerate(rows) if r["has"][sim]]
    return {"n": len(rows), "skipped": len(skipped), "held": float(held.mean()),
            "disp_median_mm": float(np.median(disp)),
            "disp_p90_mm": float(np.percentile(disp, 90)),
            "pen_median_mm": float(np.median(pen)), "pen_p90_mm": float(np.percentile(pen, 90)),
            "stored_verdicts": len(stored),
            "stored_agree": int(sum(bool(rows[i]["held"]) == held[i] for i in stored))}


def _quality_report(args) -> None:
    import torch

    torch.set_num_threads(1)
    n, bs = args.quality, args.batch_size
    print(f"# synth ground-truth quality: {n} hand-and-object samples, batch {bs}, seed "
          f"{args.seed}, cpus={os.cpu_count()}")
    runs = []
    if args.baseline is not None:
        rows, sec = _baseline(args.baseline, n, bs, args.seed)
        runs.append((f"baseline ({args.baseline})", rows, sec))
    rows, sec = _generate(n, bs, args.seed)
    runs.append(("this checkout", rows, sec))
    print("| generator | held | median Disp. (T=120) | p90 Disp. | median max pen. | p90 max "
          "pen. | generation | stored verdicts reproduced |")
    print("|---|---|---|---|---|---|---|---|")
    for label, rows, sec in runs:
        t = time.perf_counter()
        m = _measure(rows)
        agree = (f"{m['stored_agree']} of {m['stored_verdicts']}" if m["stored_verdicts"]
                 else "none stored")
        print(f"| {label} | {m['held']:.1%} | {m['disp_median_mm']:.1f} mm | "
              f"{m['disp_p90_mm']:.1f} mm | {m['pen_median_mm']:.2f} mm | "
              f"{m['pen_p90_mm']:.2f} mm | {sec / n * 1e3:.0f} ms per sample | {agree} |",
              flush=True)
        print(f"#   {label}: {json.dumps(m)}; measured in {time.perf_counter() - t:.0f} s",
              file=sys.stderr)


if __name__ == "__main__":
    main()
