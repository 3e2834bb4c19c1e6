"""Benchmark: MANO meshes to ellipsoids (paper Sec. 3.1, "Mesh conversion") on the fake MANO.

    python bench/convert.py [--frames 256] [--threads 2 [1 ...]] [--repeats 5] [--subset 8]
                            [--exponent 4] [--warm-starts 4] [--seed 0]

MANO is licensed and not shipped, so the hand is ``hoe_train.mano.fake`` (built from the
ellipsoid template; ``--exponent 2`` puts its vertices on the ellipsoids themselves, whose
near-round, sparsely sampled segments are the hard case for a box fit). Poses: a uniformly
random global rotation and N(0, 0.3 rad) on every joint axis-angle component, on top of the
mean pose. Rows (median wall time over ``--repeats`` after a warm-up, float32, no autograd), one
table per ``--threads`` value (torch intra-op threads; on a shared 2-core machine a second
thread can make small-tensor work several times slower when another process holds a core, so
the load average is printed and comparing 2 with 1 thread in one run is worth it):

- ``mano``: ManoLayer LBS posing of ``--frames`` frames;
- ``fit batched``: :func:`hoe_train.mano.to_ellipsoids.fit_hand_ellipsoids`, 16 OBB ellipsoids
  per frame, with the warm starts of the reference (MANO's v_template) already cached; the
  one-off reference search is its own row;
- ``inverse``: state_from_ellipsoids (its closed form, then the least-squares fit to the boxes)
  on the fitted ellipsoids (mano_to_state's remaining work; the label residual before and
  after the fit is ``bench/label_residual.py``'s);
- ``trimesh`` rows: on the first ``--subset`` frames, the per-segment reference paths:
  ``fit_obb_ellipsoid`` (trimesh's default search + Nelder-Mead, ``method="trimesh"``) and
  ``trimesh.bounds.oriented_bounds(angle_digits=6)``, the accuracy reference.

Accuracy vs ``oriented_bounds(angle_digits=6)`` on the subset: the volume ratio ours / trimesh
(trimesh's search is not exhaustive, so ours is often smaller), and, where both volumes agree
within 0.1% (the same box, mostly), the share of boxes whose radii agree within 1% and whose
well-defined axes (radii > 5% apart) agree within 1 degree.
"""

from __future__ import annotations

import argparse
import os
import pickle
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.geometry.obb_batched import box_agreement  # noqa: E402
from hoe_train.hand.inverse import state_from_ellipsoids  # noqa: E402
from hoe_train.hand.model import HandModel  # noqa: E402
from hoe_train.mano import ManoLayer, load_mano  # noqa: E402
from hoe_train.mano.fake import fake_mano_raw  # noqa: E402
from hoe_train.mano.to_ellipsoids import (  # noqa: E402
    _WARM_CACHE,
    fit_hand_ellipsoids,
    segment_labels,
)


def _median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _model(seed: int, exponent: float, raw: dict | None = None):
    """The fake right MANO (or ``raw``) loaded as a ManoModel."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "MANO_RIGHT.pkl")
        with open(path, "wb") as f:
            pickle.dump(fake_mano_raw(seed, exponent=exponent) if raw is None else raw, f,
                        protocol=2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # not a known MANO md5: it is the fake
            return load_mano(path)


def _poses(frames: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(frames, 48, generator=g) * 0.3
    q = torch.randn(frames, 4, generator=g)  # uniform rotations: normalised Gaussian quaternions
    q = q / q.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(q[:, 1:].norm(dim=-1), q[:, 0].abs())
    axis = q[:, 1:] * torch.sign(q[:, :1]) / q[:, 1:].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    pose[:, :3] = axis * angle[:, None]
    return pose


def _accuracy(verts: np.ndarray, labels: np.ndarray, radii: torch.Tensor, rot: torch.Tensor):
    import trimesh

    ratio, same, ok, t_ref, n = [], [], [], 0.0, 0
    for b in range(len(verts)):
        for k in range(16):
            pts = verts[b, labels == k].astype(np.float64)
            t0 = time.perf_counter()
            to_box, extents = trimesh.bounds.oriented_bounds(pts, angle_digits=6)
            t_ref += time.perf_counter() - t0
            n += 1
            ref_r = torch.tensor(0.5 * extents)[None]
            ref_rot = torch.tensor(to_box[:3, :3].T)[None]
            r = radii[b, k].double()[None]
            ratio.append(float(r.prod() / ref_r.prod()))
            rel, ang = box_agreement(r, rot[b, k].double()[None], ref_r, ref_rot)
            same.append(abs(ratio[-1] - 1) < 1e-3)
            ok.append(bool(rel < 0.01) and bool(np.degrees(float(ang)) < 1.0))
    return np.array(ratio), np.array(same), np.array(ok), 1e3 * t_ref / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--threads", type=int, nargs="+", default=[2])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--subset", type=int, default=8, help="frames compared with trimesh")
    ap.add_argument("--exponent", type=float, default=4.0,
                    help="fake MANO part shape: 4 rounded boxes (default), 2 ellipsoids")
    ap.add_argument("--warm-starts", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    model = _model(args.seed, args.exponent)
    layer = ManoLayer(model)
    labels = segment_labels(model.weights)
    ref = torch.tensor(model.v_template, dtype=torch.float32)
    pose = _poses(args.frames, args.seed)
    betas = torch.zeros(args.frames, 10)
    hand = HandModel()
    kw = {"reference": ref, "warm_starts": args.warm_starts}
    n = args.frames
    for threads in args.threads:
        torch.set_num_threads(threads)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"# convert bench: torch {torch.__version__}, threads={torch.get_num_threads()}, "
              f"cpus={os.cpu_count()}, load={load:.2f}, frames={n}, fake MANO exponent="
              f"{args.exponent}, warm starts={args.warm_starts}, float32")
        with torch.no_grad():
            t_mano = _median_time(lambda: layer(pose, betas), args.repeats)
            verts = layer(pose, betas).vertices
            _WARM_CACHE.clear()
            t0 = time.perf_counter()
            fit_hand_ellipsoids(verts[:1], labels, **kw)  # fills the reference cache
            t_ref_search = time.perf_counter() - t0
            t_fit = _median_time(lambda v=verts: fit_hand_ellipsoids(v, labels, **kw),
                                 args.repeats)
            c, r, rot = fit_hand_ellipsoids(verts, labels, **kw)
            c64, r64, rot64 = c.double(), r.double(), rot.double()
            t_inv = _median_time(
                lambda a=(c64, r64, rot64): state_from_ellipsoids(*a, model=hand), args.repeats)
        total = t_mano + t_fit + t_inv
        rows = [
            ("mano (ManoLayer LBS)", f"{1e3 * t_mano:.1f} ms", f"{n / t_mano:.0f} frames/s"),
            ("fit batched (16 OBBs / frame)", f"{1e3 * t_fit:.1f} ms",
             f"{n / t_fit:.0f} frames/s, {1e6 * t_fit / (16 * n):.1f} us/segment"),
            ("mano + fit", f"{1e3 * (t_mano + t_fit):.1f} ms",
             f"{n / (t_mano + t_fit):.0f} frames/s"),
            ("inverse (beta*, theta*)", f"{1e3 * t_inv:.1f} ms", f"{n / t_inv:.0f} frames/s"),
            ("mano + fit + inverse", f"{1e3 * total:.1f} ms", f"{n / total:.0f} frames/s"),
            ("reference search (once per model)", f"{1e3 * t_ref_search:.0f} ms", ""),
        ]
        print(f"\n| case | time ({n} frames) | throughput |\n|---|---|---|")
        for row in rows:
            print("| " + " | ".join(row) + " |")
        print()
    sub = min(args.subset, n)
    t0 = time.perf_counter()
    fit_hand_ellipsoids(verts[:sub].double(), labels, method="trimesh")
    t_trimesh_fit = 1e3 * (time.perf_counter() - t0) / (16 * sub)
    ratio, same, ok, t_trimesh_ref = _accuracy(verts[:sub].numpy(), labels.numpy(), r, rot)

    print("| reference path (one segment at a time) | time | throughput |\n|---|---|---|")
    print(f"| trimesh fit_obb_ellipsoid (method='trimesh') | {t_trimesh_fit:.1f} ms/segment | "
          f"{1e3 / (16 * t_trimesh_fit):.1f} frames/s |")
    print(f"| trimesh oriented_bounds(angle_digits=6) | {t_trimesh_ref:.1f} ms/segment | "
          f"{1e3 / (16 * t_trimesh_ref):.1f} frames/s |")
    print(f"\nAccuracy vs trimesh oriented_bounds(angle_digits=6), {len(ratio)} segments "
          f"({sub} frames):\n")
    print("| figure | value |\n|---|---|")
    print(f"| max volume ratio ours / trimesh | {ratio.max():.4f} |")
    print(f"| share with ratio <= 1.001 | {(ratio <= 1.001).mean():.3f} |")
    print(f"| share with ratio <= 1.01 | {(ratio <= 1.01).mean():.3f} |")
    print(f"| share smaller than trimesh by > 1% | {(ratio < 0.99).mean():.3f} |")
    print(f"| share with the same volume (within 0.1%) | {same.mean():.3f} |")
    share = ok[same].mean() if same.any() else float("nan")
    print(f"| of those: radii within 1% and axes within 1 deg | {share:.3f} |")
    print(f"| all segments: radii within 1% and axes within 1 deg | {ok.mean():.3f} |")


if __name__ == "__main__":
    main()
