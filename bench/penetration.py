"""Benchmark: the penetration loss L_in (paper Eq. 4), Warp op vs the plain torch reference.

    python bench/penetration.py [--device cpu|cuda] [--batches 64 1024] [--repeats 20]
                                [--dtype float32|float64] [--no-reference]

Forward plus backward of the 17-ellipsoid state (872 points per ellipsoid against the 16 others,
adjacent hand links excluded) on random in-limit 20-DoF grasps with the object pushed into the
palm, so that both self and hand-object penetration occur. Prints the median time per call
(with the default input check, with ``validate=False``, and the unchecked forward alone) and, on
CUDA, the peak memory allocated during the call beyond the inputs. The reference is skipped
where it would not fit (about 21 KiB of temporaries per sample).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hoe_train.hand import HandModel, joint_limits, vartheta_to_theta  # noqa: E402
from hoe_train.losses import penetration_loss, penetration_loss_reference  # noqa: E402


def scene(batch: int, dtype: torch.dtype, device: str, seed: int = 0):
    """(centres, radii, rotations) of ``batch`` random grasps [m]."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = joint_limits(20, dtype=torch.float64)
    v = lo + (hi - lo) * torch.rand(batch, 23, generator=gen, dtype=torch.float64)
    beta = 0.1 * torch.randn(batch, 16, 3, generator=gen, dtype=torch.float64)
    phi = torch.zeros(batch, 9, dtype=torch.float64)
    phi[:, :3] = torch.log(0.4 + 0.5 * torch.rand(batch, 3, generator=gen, dtype=torch.float64))
    phi[:, 3:6] = torch.randn(batch, 3, generator=gen, dtype=torch.float64)
    phi[:, 6:9] = 0.02 * torch.randn(batch, 3, generator=gen, dtype=torch.float64)
    phi[:, 8] += 0.015  # into the palm
    s = HandModel()(beta, vartheta_to_theta(v, 20), phi)
    return tuple(x.to(dtype=dtype, device=device) for x in (s.centres, s.radii, s.rotations))


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def measure(fn, inputs, repeats: int, device: str, **kw) -> tuple[float, float | None]:
    """Median seconds of forward + backward, and the peak extra memory [bytes] on CUDA."""
    leaves = [x.clone().requires_grad_(True) for x in inputs]

    def step():
        for x in leaves:
            x.grad = None
        fn(*leaves, **kw).sum().backward()

    for _ in range(3):
        step()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    peak = None
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        step()
        _sync(device)
        peak = torch.cuda.max_memory_allocated() - base
    return statistics.median(times), peak


def measure_forward(inputs, repeats: int, device: str) -> float:
    """Median seconds of the forward pass alone, without the value check."""
    with torch.no_grad():
        for _ in range(3):
            penetration_loss(*inputs, validate=False)
        times = []
        for _ in range(repeats):
            _sync(device)
            t0 = time.perf_counter()
            penetration_loss(*inputs, validate=False)
            _sync(device)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 1024])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--variants", nargs="+", default=["tiled"], choices=["tiled", "atomic"],
                    help="kernel variants to time (tiled: block reductions, the default)")
    ap.add_argument("--reference-max-batch", type=int, default=None,
                    help="largest batch for the reference (default: 1024 on CUDA, 64 on CPU)")
    args = ap.parse_args()
    dev, dtype = args.device, getattr(torch, args.dtype)
    ref_max = args.reference_max_batch or (1024 if dev == "cuda" else 64)
    card = torch.cuda.get_device_name() if dev == "cuda" else "cpu"
    print(f"# penetration bench: device={dev} ({card}), torch {torch.__version__}, {args.dtype}, "
          f"threads={torch.get_num_threads()}")
    import hoe_train.losses.penetration as pen

    for batch in args.batches:
        inputs = scene(batch, dtype, dev)
        line = f"batch {batch:5d}:"
        t_main = None
        for variant in args.variants:
            pen._VARIANT = variant
            loss = penetration_loss(*inputs)
            t_w, m_w = measure(penetration_loss, inputs, args.repeats, dev)
            t_nv, _ = measure(penetration_loss, inputs, args.repeats, dev, validate=False)
            fwd = measure_forward(inputs, args.repeats, dev)
            line += (f" warp[{variant}] {t_w * 1e3:8.3f} ms (unchecked {t_nv * 1e3:7.3f} ms, "
                     f"forward {fwd * 1e3:7.3f} ms")
            line += f", {m_w / 2**20:6.1f} MiB)" if m_w is not None else ")"
            t_main = t_main or t_w
        if not args.no_reference and batch <= ref_max:
            ref = penetration_loss_reference(*inputs)
            err = ((loss - ref).abs().max() / ref.abs().max()).item()
            t_r, m_r = measure(penetration_loss_reference, inputs, max(3, args.repeats // 4), dev)
            line += f"   reference {t_r * 1e3:9.3f} ms"
            if m_r is not None:
                line += f" ({m_r / 2**30:6.2f} GiB)"
            line += f"   speed-up {t_r / t_main:6.1f}x   max rel. diff {err:.1e}"
        print(line + f"   mean loss {loss.mean().item():.1f}")


if __name__ == "__main__":
    main()
