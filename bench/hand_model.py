"""Benchmark: hand forward kinematics plus ellipsoid assembly, and mesh conversion per hand.

    python bench/hand_model.py [--device cpu|cuda] [--batches 64 19200] [--repeats 20]
                               [--threads N] [--compile] [--no-mesh]

Prints one line per case: the median wall time of a call (and of forward + backward for the
torch model), after warm-up. Rows:
- ``HandModel``: S(beta, theta, phi) in torch (axis-angle theta), 17 ellipsoids + 21 joints;
- ``HandChain``: the pytorch-kinematics chain of the generated URDF (20-DoF vartheta), with the
  ellipsoid centres and joints taken from its frames;
- ``mesh``: one hand's 16 ellipsoids to a watertight mesh (manifold3d union, marching cubes),
  CPU only.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.hand import HandChain, HandModel, joint_limits, vartheta_to_theta  # noqa: E402


def _timeit(fn, repeats: int, device: str) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _inputs(batch: int, device: str, gen: torch.Generator):
    lo, hi = joint_limits(20)
    v = (lo + (hi - lo) * torch.rand(batch, 23, generator=gen)).to(device)
    beta = (0.1 * torch.randn(batch, 16, 3, generator=gen)).to(device)
    phi = (0.1 * torch.randn(batch, 9, generator=gen)).to(device)
    return v, vartheta_to_theta(v, 20), beta, phi


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 19200])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's own choice)")
    ap.add_argument("--compile", action="store_true",
                    help="also time HandModel under torch.compile (mode reduce-overhead on CUDA)")
    ap.add_argument("--no-mesh", action="store_true", help="skip the mesh conversion rows")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = args.device
    gen = torch.Generator().manual_seed(0)
    card = torch.cuda.get_device_name() if dev == "cuda" else platform.processor() or "cpu"
    print(f"# hand_model bench: device={dev} ({card}), torch {torch.__version__}, "
          f"threads={torch.get_num_threads()}, cpus={os.cpu_count()}, float32")
    model = HandModel().to(dev)
    for batch in args.batches:
        v, theta, beta, phi = _inputs(batch, dev, gen)
        with torch.no_grad():
            t_fwd = _timeit(lambda a=(beta, theta, phi): model(*a), args.repeats, dev)
        b, th, ph = (x.clone().requires_grad_(True) for x in (beta, theta, phi))

        def fwd_bwd(b=b, th=th, ph=ph):
            s = model(b, th, ph)
            (s.centres.sum() + s.joints.sum() + s.radii.sum() + s.rotations.sum()).backward()

        t_fb = _timeit(fwd_bwd, args.repeats, dev)
        print(f"HandModel  batch {batch:6d}: forward {t_fwd * 1e3:9.3f} ms   "
              f"forward+backward {t_fb * 1e3:9.3f} ms")
        if args.compile:
            mode = "reduce-overhead" if dev == "cuda" else "default"
            fast = torch.compile(model, mode=mode, dynamic=False)
            with torch.no_grad():
                t_c = _timeit(lambda a=(beta, theta, phi), f=fast: f(*a), args.repeats, dev)

            def fwd_bwd_c(b=b, th=th, ph=ph, fast=fast):
                s = fast(b, th, ph)
                (s.centres.sum() + s.joints.sum() + s.radii.sum() + s.rotations.sum()).backward()

            t_cfb = _timeit(fwd_bwd_c, args.repeats, dev)
            print(f"compiled   batch {batch:6d}: forward {t_c * 1e3:9.3f} ms   "
                  f"forward+backward {t_cfb * 1e3:9.3f} ms   (torch.compile, {mode})")
        chain = HandChain(beta[0], dof=20, device=dev)
        with torch.no_grad():
            t_pk = _timeit(lambda v=v, chain=chain: chain(v), max(3, args.repeats // 4), dev)
        print(f"HandChain  batch {batch:6d}: forward {t_pk * 1e3:9.3f} ms   (pytorch-kinematics)")
    if args.no_mesh:
        return
    from hoe_train.hand.mesh import hand_mesh

    _, theta, beta, phi = _inputs(1, "cpu", gen)
    s = model.cpu()(beta, theta, phi)
    for method, smooth in (("manifold", False), ("manifold", True), ("marching_cubes", False)):
        t = _timeit(lambda m=method, sm=smooth: hand_mesh(s, method=m, smooth=sm), 5, "cpu")
        mesh = hand_mesh(s, method=method, smooth=smooth)
        label = method + (" +hulls" if smooth else "")
        print(f"mesh {label:22s}: {t * 1e3:9.1f} ms per hand ({len(mesh.faces)} faces, "
              f"watertight={mesh.is_watertight}, volume {mesh.volume * 1e6:.1f} cm3)")


if __name__ == "__main__":
    main()
