"""Benchmark: the labels' own error, before and after the least-squares fit (issue 20, item 7).

    python bench/label_residual.py [--frames 256] [--threads 2] [--seed 0] [--spread 0.3]

The label residual is the distance between each hand link's ellipsoid, posed from the
(beta*, theta*) that the mesh conversion gives (paper Sec. 3.1), and the box fitted to the
link's mesh segment: ``mano_to_state``'s ``centre_error`` (centres) and ``axis_error`` (the
largest half-axis difference ``|R_i r_i - R*_i r*_i|``), per link and hand, in mm. Rows: the
closed form (``refine=False``) and the least-squares fit (``refine=True``, the default) on
two MANO-layout hands, each at rest and in ``--frames`` random poses (``bench/convert.py``'s:
uniform global rotation, N(0, ``--spread`` rad) on every joint axis-angle component on top of
the mean pose):

- ``fake``: ``hoe_train.mano.fake.fake_mano_raw``, built from the ellipsoid template;
- ``reproportioned``: ``reproportioned_mano_raw``, the fake's fingers 0.85-1.2 times as long,
  its palm 15 % wider and its finger bases moved along the hand by -5..+6 mm: proportions the
  template has not. Target (issue 20.7): mean centre error <= 2 mm, max <= 5 mm.

Also per row: the share of the 20-DoF anatomical angles (``hoe_train.hand.dof``) outside their
limits (the model's theta has none, the random poses ignore them; the physics clamps to them),
the largest change of a joint rotation and of beta by the fit, and the inverse's wall time
(median of ``--repeats``; closed form, or closed form + fit).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import git_commit  # noqa: E402
from convert import _model, _poses  # noqa: E402

from hoe_train.geometry.rotations import axis_angle_to_matrix, rotation_angle  # noqa: E402
from hoe_train.hand.dof import joint_limits, theta_to_vartheta  # noqa: E402
from hoe_train.hand.inverse import state_from_ellipsoids  # noqa: E402
from hoe_train.hand.model import HandModel  # noqa: E402
from hoe_train.mano import ManoLayer  # noqa: E402
from hoe_train.mano.fake import fake_mano_raw, reproportioned_mano_raw  # noqa: E402
from hoe_train.mano.to_ellipsoids import fit_hand_ellipsoids, segment_labels  # noqa: E402


def _row(name, inv, closed, seconds, lo, hi) -> str:
    c, a = 1e3 * inv.centre_error.numpy(), 1e3 * inv.axis_error.numpy()
    vt = theta_to_vartheta(inv.theta, 20, clamp=False)[:, 3:]
    outside = ((vt < lo[3:]) | (vt > hi[3:])).double().mean()
    turn = rotation_angle(axis_angle_to_matrix(inv.theta), axis_angle_to_matrix(closed.theta))
    d_beta = float((inv.beta - closed.beta).abs().max())
    return (f"| {name} | {c.mean():.2f} | {np.median(c):.2f} | {np.percentile(c, 95):.2f} | "
            f"{c.max():.2f} | {a.mean():.2f} | {a.max():.2f} | {100 * float(outside):.1f} % | "
            f"{np.degrees(float(turn.max())):.1f} | {d_beta:.3f} | {1e3 * seconds:.0f} ms |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--spread", type=float, default=0.3, help="joint angle std [rad]")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# label residual bench: commit {git_commit()}, torch {torch.__version__}, threads="
          f"{torch.get_num_threads()}, cpus={os.cpu_count()}, load={load:.2f}, frames="
          f"{args.frames}, spread={args.spread} rad, float64")
    hand = HandModel()
    lo, hi = joint_limits(20, dtype=torch.float64)
    print("\n| hand, poses, labels | centre mean | median | p95 | max | half-axis mean | max | "
          "angles outside 20-DoF limits | max joint turn by the fit [deg] | max beta change | "
          "inverse time |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for name, raw in (("fake", None), ("reproportioned", reproportioned_mano_raw(
            fake_mano_raw(args.seed)))):
        model = _model(args.seed, 4.0, raw)
        labels = segment_labels(model.weights)
        pose = _poses(args.frames, args.seed).double()
        with torch.no_grad():
            posed = ManoLayer(model)(pose, torch.zeros(args.frames, 10, dtype=torch.float64))
        for what, verts in (("rest", torch.tensor(model.v_template)[None]),
                            (f"{args.frames} poses", posed.vertices)):
            boxes = fit_hand_ellipsoids(verts, labels, reference=model.v_template)
            closed = state_from_ellipsoids(*boxes, model=hand, refine=False)
            for refine in (False, True):
                times = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    inv = state_from_ellipsoids(*boxes, model=hand, refine=refine)
                    times.append(time.perf_counter() - t0)
                label = "least squares" if refine else "closed form"
                print(_row(f"{name}, {what}, {label}", inv, closed, statistics.median(times),
                           lo, hi))


if __name__ == "__main__":
    main()
