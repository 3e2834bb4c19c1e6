"""Benchmark: the host's share of one mujoco-warp sampler iteration, before and after the record
kernel took over the contact-wrench transform (issue 19).

    python bench/rollout_readout.py [--worlds 300 19200] [--steps 120] [--repeats 3]

Before, ``WarpBackend.rollout`` copied 10 sensor values per world and step to the host and ran
``rollout.pre_step_pose`` and ``rollout.hand_wrench`` (float64 NumPy and torch) over all W x T
rows; now the kernel writes the object's (m, f, tau) and the host only converts them. Both
readouts run here on the same random rows (unit quaternions), interleaved; printed: the median
seconds of each per iteration and their ratio. The GPU itself is not involved: this is the
host's work per iteration, which the GPU waits for at 19,200 worlds.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.physics.rollout import hand_wrench, pre_step_pose  # noqa: E402


def _old(obj32, sensor32, start, reset, com):
    obj, sensors = obj32.astype(np.float64), sensor32.astype(np.float64)
    pre_pos, pre_quat = pre_step_pose(obj[..., :3], obj[..., 3:7], start[:, :3], start[:, 3:],
                                      reset)
    m, f, tau = hand_wrench(sensors, pre_pos, pre_quat, com[:, None])
    return m, f, tau, np.isfinite(sensors).all((1, 2))


def _new(obj32, wrench32):
    obj, wrench = obj32.astype(np.float64), wrench32.astype(np.float64)
    m = np.rint(wrench[..., 0]).astype(np.int64)
    return m, wrench[..., 1:4], wrench[..., 4:7], np.isfinite(wrench).all((1, 2)), obj


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[300, 19200])
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"# rollout readout, T = {args.steps}, median of {args.repeats} (interleaved)\n")
    print("| worlds | before (host wrench) s | after (kernel wrench) s | ratio |")
    print("|---|---|---|---|")
    for w in args.worlds:
        obj = rng.standard_normal((w, args.steps, 10)).astype(np.float32)
        obj[..., 3:7] /= np.linalg.norm(obj[..., 3:7], axis=-1, keepdims=True)
        sensor = rng.standard_normal((w, args.steps, 10)).astype(np.float32)
        wrench = sensor[..., :7].copy()
        start = obj[:, 0, :7].astype(np.float64)
        reset = rng.random((w, args.steps)) < 0.01
        com = rng.uniform(-0.01, 0.01, (w, 3))
        old, new = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            _old(obj, sensor, start, reset, com)
            t1 = time.perf_counter()
            _new(obj, wrench)
            t2 = time.perf_counter()
            old.append(t1 - t0)
            new.append(t2 - t1)
        a, b = statistics.median(old), statistics.median(new)
        print(f"| {w} | {a:.3f} | {b:.3f} | {a / b:.1f}x |")


if __name__ == "__main__":
    main()
