"""Benchmark: the built-in synthetic dataset, samples per second end to end and per stage.

    python bench/synth.py [--n 256] [--workers 2] [--batch-size 32] [--device cpu|cuda]
                          [--sweep 32 128 256] [--profile]

With ``--device cuda`` grasps, kinematics, rendering, backgrounds and shading run on the GPU
(``generate_batch``'s device); the objects' crop boxes, the sample assembly and the shard
writes (in a thread beside generation) stay on the host.

End to end is ``hoe-synth``'s writer (grasps, rendering, shading, checks, shard writes) into a
temporary folder with the given number of worker processes. The stage rows time one batch in
this process: grasp synthesis, the whole batch generation, and the ray-cast render alone (batch
16, 256x256, 16 ellipsoids + a 2k-triangle mesh) on the chosen device. ``--sweep`` times the
in-process batch generation at each batch size (on a GPU the grasp sweeps and the hand model are
bound by kernel launches, so the time per sample falls with the batch); ``--profile`` prints
where one batch's time goes, by the generator's named stages (``synth.*``) and by operation,
host and device.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.data.grasps import sample_grasps  # noqa: E402
from hoe_train.data.synth_cli import write_synthetic  # noqa: E402
from hoe_train.data.synthetic import generate_batch  # noqa: E402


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
    args = ap.parse_args()
    if args.workers is None:
        args.workers = 1 if args.device.startswith("cuda") else os.cpu_count() or 1
    print(f"# synth bench: cpus={os.cpu_count()}, workers={args.workers}, device={args.device}")
    bs = args.batch_size
    sizes = torch.full((bs, 3), 0.06, dtype=torch.float64)
    dev = args.device
    t = _best(lambda: sample_grasps(sizes, generator=torch.Generator().manual_seed(0),
                                    device=dev), 2)
    print(f"grasps ({dev})      : {t / bs * 1e3:8.2f} ms per sample (batch {bs})")
    t = _best(lambda: generate_batch(0, 1, bs, device=dev), 2)
    print(f"generate_batch ({dev}): {t / bs * 1e3:8.2f} ms per sample (batch {bs}, one process)")
    for size in args.sweep:
        t = _best(lambda s=size: generate_batch(0, 1, s, device=dev), 2)
        print(f"generate_batch ({dev}): {t / size * 1e3:8.2f} ms per sample (batch {size}, "
              f"one process; {size / t:7.1f} samples/s)")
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
        print(f"render (cuda)     : {t / b * 1e3:8.3f} ms per image (batch {b})")
    with tempfile.TemporaryDirectory() as tmp:
        summary = write_synthetic(Path(tmp) / "ds", args.n, seed=0, workers=args.workers,
                                  batch_size=bs, progress=False, device=dev)
    print(f"end to end        : {summary['samples_per_s']:8.1f} samples/s ({args.n} samples, "
          f"{args.workers} workers, {summary['seconds']:.1f} s)")
    if args.profile:  # last: a diagnostic, after every figure
        _profile(bs, dev)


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


if __name__ == "__main__":
    main()
