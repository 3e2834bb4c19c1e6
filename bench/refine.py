"""Benchmark: the stability-driven refinement (paper Sec. 3.2), seconds per scene and scenes/s.

    python bench/refine.py [--backend mujoco|warp] [--device cpu|cuda] [--scenes 1 64]
                           [--iterations 30] [--samples 300] [--steps 120] [--threads T]

The scenes are the palm-up validation grasp (a 16-ellipsoid hand holding the 29 mm CBF cube C1)
with the fingers perturbed per scene (seeded), so every scene runs the same physics. For each
scene count S the whole sampler runs once as warm-up at 2 iterations (Warp compiles and captures
its graphs there), then timed at the given settings: all S x N samples of an iteration go into
one backend launch. Printed: seconds per run, seconds per scene, scenes/s and world-steps/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.physics.config import PhysicsConfig  # noqa: E402
from hoe_train.physics.validation_scenes import validation_scenes  # noqa: E402
from hoe_train.refine.config import SamplerConfig  # noqa: E402
from hoe_train.refine.sampler import refine  # noqa: E402


def _scenes(n: int):
    base = validation_scenes()["palm_up"].scene
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        v = base.vartheta.copy()
        v[3:] += rng.normal(0.0, 0.1, v.size - 3)
        out.append(dataclasses.replace(base, vartheta=v, name=f"palm_up_{i}"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco")
    ap.add_argument("--device", default=None)
    ap.add_argument("--scenes", type=int, nargs="+", default=[1])
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--solver-iterations", type=int, default=None,
                    help="override PhysicsConfig.iterations (constraint solver cap)")
    ap.add_argument("--ls-iterations", type=int, default=None,
                    help="override PhysicsConfig.ls_iterations (line-search cap)")
    args = ap.parse_args()
    physics = PhysicsConfig()
    if args.solver_iterations is not None:
        physics = dataclasses.replace(physics, iterations=args.solver_iterations)
    if args.ls_iterations is not None:
        physics = dataclasses.replace(physics, ls_iterations=args.ls_iterations)
    if args.backend == "mujoco":
        from hoe_train.physics.backend_mujoco import MujocoBackend

        backend = MujocoBackend(physics, threads=args.threads)
        where = f"MuJoCo C, {backend.threads} threads, {os.cpu_count()} cpus"
    else:
        from hoe_train.physics.backend_warp import WarpBackend

        backend = WarpBackend(physics, device=args.device)
        where = f"mujoco-warp on {args.device or 'default device'}"
    print(f"# refine bench: {where}; K={args.iterations} N={args.samples} T={args.steps}; "
          f"solver iterations {physics.iterations}, line search {physics.ls_iterations}")
    for n_scene in args.scenes:
        scenes = _scenes(n_scene)
        cfg = SamplerConfig(iterations=args.iterations, samples=args.samples,
                            steps=args.steps)
        t0 = time.perf_counter()
        refine(scenes, backend, dataclasses.replace(cfg, iterations=2))
        warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = refine(scenes, backend, cfg)
        dt = time.perf_counter() - t0
        steps = n_scene * args.samples * args.steps * args.iterations
        gain = np.mean([r.initial_cost - r.cost for r in res])
        print(f"scenes={n_scene:4d}  run {dt:8.2f} s  per scene {dt / n_scene:7.3f} s  "
              f"{n_scene / dt:7.2f} scenes/s  {steps / dt / 1e6:6.3f} M world-steps/s  "
              f"(warm-up {warm:.1f} s; mean cost drop {gain:.3f})")
    backend.close()


if __name__ == "__main__":
    main()
