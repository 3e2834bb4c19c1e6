"""Exact ray casting against ellipsoids, and camera ray generators (OpenCV camera frame).

Used to render reference masks, depth and normals of ellipsoid scenes, e.g. to check the
analytic silhouettes of :mod:`hoe_train.geometry.silhouette`. A ray is ``x(t) = o + t d``; t is
in units of the given direction (``t = 1`` is one ``|d|`` along the ray), so a pinhole ray with
``d_z = 1`` has ``t`` = depth z [m].
"""

from __future__ import annotations

import operator
from typing import NamedTuple

import torch

from hoe_train.geometry.ellipsoid import ellipsoid_local

__all__ = [
    "RayHits",
    "ray_ellipsoid",
    "raycast_ellipsoids",
    "pinhole_rays",
    "orthographic_rays",
]


class RayHits(NamedTuple):
    """Nearest hits of N rays, all in the frame of the rays (world / camera).

    t (N,) ray parameter, ``inf`` on a miss; index (N,) long, the ellipsoid hit, ``-1`` on a miss;
    points (N, 3) [m] and normals (N, 3) unit outward surface normals, both zero on a miss.
    """

    t: torch.Tensor
    index: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor


def _check_last(fn: str, name: str, t: torch.Tensor, tail: tuple, lead: str = "...") -> None:
    if t.dim() < len(tail) or tuple(t.shape[-len(tail):]) != tail:
        dims = ", ".join(map(str, tail))
        raise ValueError(f"{fn}: {name} must have shape ({lead}, {dims}), got {tuple(t.shape)}")


def _unit_sphere_hits(o: torch.Tensor, d: torch.Tensor):
    """Roots of ``|o + t d|^2 = 1`` for rays already in unit-sphere coordinates (..., 3)."""
    a = (d * d).sum(-1)
    b = (o * d).sum(-1)  # half the linear coefficient
    c = (o * o).sum(-1) - 1.0
    # b^2 - a c through Lagrange's identity, a - |o x d|^2: the plain form cancels
    # catastrophically for origins far from the ellipsoid (|o| ~ 1e3 unit radii for a camera
    # 0.5 m from a finger), where float32 then misjudged about 1 % of grazing rays.
    disc = a - torch.linalg.cross(o, d).square().sum(-1)
    hit = disc >= 0
    root = torch.sqrt(torch.where(hit, disc, torch.ones_like(disc)))
    # Citardauq form: q has the sign of -b, so neither root subtracts nearly equal numbers,
    # which keeps E(x) ~ 1e-15 even for origins on or very near the surface.
    q = -(b + torch.where(b >= 0, root, -root))
    q_zero = q == 0  # only for b = disc = 0: origin on the surface, ray tangent there
    t1 = q / a
    t2 = torch.where(q_zero, t1, c / torch.where(q_zero, torch.ones_like(q), q))
    inf = torch.full_like(t1, float("inf"))
    t_near = torch.where(hit, torch.minimum(t1, t2), inf)
    t_far = torch.where(hit, torch.maximum(t1, t2), inf)
    return t_near, t_far, hit


def ray_ellipsoid(
    origins: torch.Tensor,
    directions: torch.Tensor,
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both intersections of rays with ellipsoids: ``(t_near, t_far, hit)``, each (...,).

    origins (..., 3) [m], directions (..., 3) (any non-zero length), centres (..., 3) [m],
    radii (..., 3) [m], rotations (..., 3, 3) local-to-outer; all broadcast against each other as
    in :func:`~hoe_train.geometry.ellipsoid.ellipsoid_local`. In the ellipsoid's unit-sphere frame
    the ray is ``o' + t d'`` and ``|o' + t d'|^2 = 1`` a quadratic in t. ``t_near <= t_far`` can be
    negative (the ellipsoid is behind the origin; ``t_near < 0 < t_far`` means the origin is
    inside). Tangent rays count as hits; on a miss both are ``inf`` and ``hit`` is False.
    """
    for name, t, tail in (("origins", origins, (3,)), ("directions", directions, (3,)),
                          ("centres", centres, (3,)), ("radii", radii, (3,)),
                          ("rotations", rotations, (3, 3))):
        _check_last("ray_ellipsoid", name, t, tail)
    o = ellipsoid_local(origins, centres, radii, rotations)
    d = (rotations.transpose(-1, -2) @ directions[..., None])[..., 0] / radii
    return _unit_sphere_hits(o, d)


def raycast_ellipsoids(
    origins: torch.Tensor,
    directions: torch.Tensor,
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    *,
    t_min: float = 0.0,
    chunk: int = 16384,
) -> RayHits:
    """Nearest hit with ``t > t_min`` of each of N rays among E ellipsoids.

    origins (N, 3) [m], directions (N, 3), centres (E, 3) [m], radii (E, 3) [m], rotations
    (E, 3, 3), all in one frame. A ray that starts inside an ellipsoid (entry at ``t <= t_min``)
    hits at its exit point, where the outward normal points along the ray. ``chunk`` rays are
    tested at a time, bounding memory to (chunk, E) per intermediate. Returns :class:`RayHits`.
    """
    fn = "raycast_ellipsoids"
    _check_last(fn, "origins", origins, (3,), "N")
    _check_last(fn, "directions", directions, (3,), "N")
    _check_last(fn, "centres", centres, (3,), "E")
    _check_last(fn, "radii", radii, (3,), "E")
    _check_last(fn, "rotations", rotations, (3, 3), "E")
    if origins.dim() != 2 or origins.shape != directions.shape:
        raise ValueError(f"{fn}: origins and directions must both be (N, 3), got "
                         f"{tuple(origins.shape)} and {tuple(directions.shape)}")
    e = centres.shape[:-1]
    if centres.dim() != 2 or radii.shape[:-1] != e or rotations.shape[:-2] != e:
        raise ValueError(f"{fn}: centres, radii must be (E, 3) and rotations (E, 3, 3), got "
                         f"{tuple(centres.shape)}, {tuple(radii.shape)}, {tuple(rotations.shape)}")
    if isinstance(chunk, bool) or int(chunk) < 1:
        raise ValueError(f"{fn}: chunk must be a positive count of rays, got {chunk!r}")
    n = origins.shape[0]
    t = origins.new_full((n,), float("inf"))
    index = torch.full((n,), -1, dtype=torch.long, device=origins.device)
    if centres.shape[0] > 0:
        ts, idxs = [], []
        # Per-ellipsoid map to unit-sphere coordinates, x -> (x - c) @ R diag(1/r); one einsum
        # per chunk instead of (chunk, E) tiny batched matmuls, which are ~10x slower on CPU.
        to_local = rotations / radii[:, None, :]
        for i in range(0, n, chunk):
            o = torch.einsum("nej,ejk->nek", origins[i:i + chunk, None] - centres, to_local)
            d = torch.einsum("nj,ejk->nek", directions[i:i + chunk], to_local)
            t_near, t_far, _ = _unit_sphere_hits(o, d)  # (n, E)
            # Misses are inf in both, so they fall through to inf here as well.
            behind = torch.full_like(t_far, float("inf"))
            cand = torch.where(t_near > t_min, t_near,
                               torch.where(t_far > t_min, t_far, behind))
            best, arg = cand.min(-1)
            ts.append(best)
            idxs.append(arg)
        if ts:
            t = torch.cat(ts)
            index = torch.where(torch.isinf(t), -1, torch.cat(idxs))
    miss = index < 0
    safe = index.clamp_min(0)
    tt = torch.where(miss, torch.zeros_like(t), t)
    points = origins + tt[:, None] * directions
    points = torch.where(miss[:, None], torch.zeros_like(points), points)
    if centres.shape[0] == 0:
        return RayHits(t, index, points, torch.zeros_like(points))
    c, r, rot = centres[safe], radii[safe], rotations[safe]
    # grad E = 2 R diag(1/r) u with u the point in unit-sphere coordinates; no A is formed.
    u = torch.einsum("nj,njk->nk", points - c, rot) / r
    grad = torch.einsum("njk,nk->nj", rot, u / r)
    normals = grad / grad.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(grad.dtype).tiny)
    normals = torch.where(miss[:, None], torch.zeros_like(normals), normals)
    return RayHits(t, index, points, normals)


def pinhole_rays(K: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera rays through the pixel centres of an (H, W) pinhole image, row-major.

    K (3, 3) intrinsics [px]. Returns origins (H*W, 3), all zero (the camera centre), and
    directions (H*W, 3) ``K^-1 (u, v, 1)`` scaled to z = 1, so the hit ``t`` is the depth [m];
    ray ``v * W + u`` goes through pixel (row v, column u), whose centre is at ``(u, v)``.
    """
    _check_last("pinhole_rays", "K", K, (3, 3), "3")
    if K.dim() != 2:
        raise ValueError(f"pinhole_rays: K must have shape (3, 3), got {tuple(K.shape)}")
    height, width = _grid("pinhole_rays", height, width)
    u, v = _pixel_centres(height, width, K.dtype, K.device)
    pix = torch.stack((u, v, torch.ones_like(u)), -1)
    d = pix @ torch.linalg.inv(K).transpose(-1, -2)
    return torch.zeros_like(d), d / d[:, 2:]


def orthographic_rays(
    height: int,
    width: int,
    *,
    scale: float,
    offset=(0.0, 0.0),
    z0: float = -10.0,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Parallel +z rays through the pixel centres of an (H, W) orthographic image, row-major.

    The inverse of ``u = scale * x + offset[0]``, ``v = scale * y + offset[1]`` (scale [px/m],
    offset [px], as in :func:`~hoe_train.geometry.silhouette.orthographic_ellipse`): origins
    (H*W, 3) on the plane z = z0 [m] (put it behind everything to be seen), directions (H*W, 3)
    all (0, 0, 1), so ``t`` is ``z - z0`` [m].
    """
    height, width = _grid("orthographic_rays", height, width)
    if not float(scale) > 0.0:
        raise ValueError(f"orthographic_rays: scale must be positive [px/m], got {scale!r}")
    dtype = dtype or torch.get_default_dtype()
    offset = torch.as_tensor(offset, dtype=dtype, device=device)
    if offset.shape != (2,):
        raise ValueError(f"orthographic_rays: offset must have shape (2,), "
                         f"got {tuple(offset.shape)}")
    u, v = _pixel_centres(height, width, dtype, device)
    o = torch.stack(((u - offset[0]) / scale, (v - offset[1]) / scale, torch.full_like(u, z0)), -1)
    d = torch.zeros_like(o)
    d[:, 2] = 1.0
    return o, d


def _grid(fn: str, height, width) -> tuple[int, int]:
    out = []
    for name, n in (("height", height), ("width", width)):
        try:
            out.append(operator.index(n))
        except TypeError:
            out.append(0)
        if out[-1] < 1:
            raise ValueError(f"{fn}: {name} must be an integer >= 1, got {n!r}")
    return out[0], out[1]


def _pixel_centres(height: int, width: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return u.reshape(-1), v.reshape(-1)
