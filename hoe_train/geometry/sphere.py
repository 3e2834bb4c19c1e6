"""The fixed set of unit directions that sample every ellipsoid's surface (paper Sec. 3.1).

The paper samples 872 points "uniformly distributed" on each ellipsoid in advance; we take the
Fibonacci (golden-angle) lattice, which is deterministic, has no poles or seams, and is
near-uniform for any count (every point's Voronoi cell has almost the same area).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from ..constant_cache import constant_cache

__all__ = ["N_SURFACE_SAMPLES", "sphere_directions"]

N_SURFACE_SAMPLES = 872


@functools.lru_cache(maxsize=8)
def _fibonacci(n: int) -> np.ndarray:
    k = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * k + 1.0) / n
    rho = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    pts = np.stack((rho * np.cos(phi), rho * np.sin(phi), z), -1)
    pts.setflags(write=False)
    return pts


def sphere_directions(
    n: int = N_SURFACE_SAMPLES,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """(n, 3) unit vectors, near-uniform on the sphere; the same for every call with the same n.

    The tensor is cached per (n, dtype, device) and shared between callers: read it, never
    write it in place. (A fresh copy on a GPU at every call was a host-to-device transfer,
    which synchronises the stream, in every training step.)"""
    if n < 1:
        raise ValueError(f"sphere_directions: n must be a positive count, got {n}")
    if torch.compiler.is_compiling():
        # Traced by torch.compile: the same lattice in torch ops (the compiler folds them into
        # a constant); it cannot trace the cached numpy array.
        return _fibonacci_torch(int(n), dtype, device)
    return _cached(int(n), dtype, torch.device("cpu") if device is None else torch.device(device))


@constant_cache(maxsize=32)
def _cached(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(_fibonacci(n).copy(), dtype=dtype, device=device)


def _fibonacci_torch(n: int, dtype, device) -> torch.Tensor:
    k = torch.arange(n, dtype=torch.float64, device=device)
    z = 1.0 - (2.0 * k + 1.0) / n
    rho = (1.0 - z * z).clamp_min(0.0).sqrt()
    phi = k * (math.pi * (3.0 - math.sqrt(5.0)))
    return torch.stack((rho * phi.cos(), rho * phi.sin(), z), -1).to(dtype)
