"""Validation: the validation scenes on every backend, side by side with MuJoCo C.

    python bench/physics_validation.py [--backends mujoco warp-cpu warp-cuda] [--steps 120]

Per scene and backend: the held-or-dropped verdict (and whether it is the expected one), the
number of resets, the hand's mean force over the last 20 steps against -m g (error in % of
m g), the momentum-balance residual max |m a - f - m g| / (m g) over the steps without a reset
(for objects whose centre of mass is their frame origin), and the largest distance between the
object's trajectory and MuJoCo C's [mm].
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.physics.config import PhysicsConfig  # noqa: E402
from hoe_train.physics.validation_scenes import validation_scenes, verdict  # noqa: E402


def _backend(name: str):
    if name == "mujoco":
        from hoe_train.physics.backend_mujoco import MujocoBackend

        return MujocoBackend()
    from hoe_train.physics.backend_warp import WarpBackend

    return WarpBackend(device=name.split("-", 1)[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", nargs="+", default=["mujoco", "warp-cpu"])
    ap.add_argument("--steps", type=int, default=120)
    args = ap.parse_args()
    names = ["mujoco"] + [b for b in args.backends if b != "mujoco"]
    backends = {b: _backend(b) for b in names}
    g = np.array(PhysicsConfig().gravity)
    dt = PhysicsConfig().timestep
    print(f"# physics validation, {args.steps} steps; backends: {', '.join(names)}")
    print("| scene | backend | expected | verdict | resets | force err % m g | momentum "
          "residual % m g | max traj. diff vs MuJoCo C [mm] |")
    print("|---|---|---|---|---|---|---|---|")
    all_ok = True
    for key, (scene, held) in validation_scenes().items():
        ref = None
        mg = scene.obj.mass * np.linalg.norm(g)
        for b in names:
            r = backends[b].rollout([scene], scene.vartheta[None], np.zeros((1, 3)), args.steps)
            v = bool(verdict(r, scene)[0])
            all_ok &= v == held
            f_err = np.linalg.norm(r.force[0, -20:].mean(0) + scene.obj.mass * g) / mg * 100
            mom = "n/a"
            if np.linalg.norm(scene.obj.com) < 1e-6 and not r.reset[0].any():
                p = r.obj_pos[0]
                acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
                res = scene.obj.mass * acc - r.force[0, 2:] - scene.obj.mass * g
                mom = f"{np.abs(res).max() / mg * 100:.3f}"
            diff = "-" if ref is None else \
                f"{np.linalg.norm(r.obj_pos[0] - ref.obj_pos[0], axis=-1).max() * 1e3:.3f}"
            ref = r if ref is None else ref
            print(f"| {key} | {b} | {'held' if held else 'dropped'} | "
                  f"{'held' if v else 'dropped'} | {int(r.reset[0].sum())} | "
                  f"{f_err:.2f} | {mom} | {diff} |")
    print(f"# all verdicts as expected: {all_ok}")
    for b in backends.values():
        b.close()


if __name__ == "__main__":
    main()
