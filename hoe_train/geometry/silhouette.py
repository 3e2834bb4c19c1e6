"""Analytic ellipse silhouettes of ellipsoids and their soft rasterisation (Pi of paper L_S2).

The paper supervises hand and object masks through "the differentiable projection process" Pi
under an orthographic camera. An ellipsoid projects to an exact ellipse under both orthographic
and pinhole cameras, so Pi needs no mesh rasteriser: each ellipsoid becomes an image ellipse
``{p : (p - m)^T S (p - m) <= 1}`` with centre ``m`` (..., 2) [px] and matrix ``S`` (..., 2, 2)
[px^-2], and masks are drawn from ``(m, S)`` per pixel. Pixels follow OpenCV: pixel (row v,
column u) has its centre at integer coordinates ``(u, v)``; images are (H, W) with row index v.

Memory: rasterising E ellipses on an (H, W) grid makes (..., E, H, W) intermediates (roughly ten
tensors of that size kept for backward). :func:`soft_union` takes ``chunk`` to visit the
ellipses a few at a time; with autograd on, each chunk is checkpointed (recomputed in backward),
so peak memory is about (..., chunk, H, W) plus one (..., H, W) partial sum per chunk.
"""

from __future__ import annotations

import operator

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

__all__ = [
    "orthographic_ellipse",
    "pinhole_ellipse",
    "soft_occupancy",
    "soft_union",
    "ellipse_mask",
]

# [px^2]. Keeps |p - m| and its gradient finite at p = m; far below a pixel, so negligible.
_EPS_PX2 = 1e-4


def _check_ellipsoids(fn: str, centres, radii, rotations) -> None:
    for name, t, tail in (("centres", centres, (3,)), ("radii", radii, (3,)),
                          ("rotations", rotations, (3, 3))):
        if t.dim() < len(tail) or tuple(t.shape[-len(tail):]) != tail:
            raise ValueError(f"{fn}: {name} must have shape (..., {', '.join(map(str, tail))}), "
                             f"got {tuple(t.shape)}")


def _check_ellipses(fn: str, m: torch.Tensor, S: torch.Tensor) -> None:
    if m.dim() < 1 or m.shape[-1] != 2:
        raise ValueError(f"{fn}: m must have shape (..., 2), got {tuple(m.shape)}")
    if S.dim() < 2 or tuple(S.shape[-2:]) != (2, 2):
        raise ValueError(f"{fn}: S must have shape (..., 2, 2), got {tuple(S.shape)}")
    if m.shape[:-1] != S.shape[:-2]:
        raise ValueError(f"{fn}: m (..., 2) and S (..., 2, 2) must share the batch shape, got "
                         f"{tuple(m.shape)} and {tuple(S.shape)}")


def _check_grid(fn: str, height, width) -> tuple[int, int]:
    out = []
    for name, n in (("height", height), ("width", width)):
        try:
            n = operator.index(n)
        except TypeError:
            raise ValueError(f"{fn}: {name} must be an integer >= 1, got {n!r}") from None
        if n < 1:
            raise ValueError(f"{fn}: {name} must be an integer >= 1, got {n}")
        out.append(n)
    return out[0], out[1]


def _check_sigma(fn: str, sigma) -> None:
    try:
        ok = float(sigma) > 0.0
    except (TypeError, ValueError, RuntimeError):
        ok = False
    if not ok:
        raise ValueError(f"{fn}: sigma must be a positive width in pixels, got {sigma!r}")


def _inv2(M: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of (..., 2, 2) matrices (cheaper and batch-friendlier than linalg)."""
    a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
    det = a * d - b * c
    rows = (torch.stack((d, -b), -1), torch.stack((-c, a), -1))
    return torch.stack(rows, -2) / det[..., None, None]


def _dual(radii: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """``A^-1 = R diag(r)^2 R^T`` (..., 3, 3) [m^2]; built directly, never by inverting A."""
    return (rotations * radii[..., None, :] ** 2) @ rotations.transpose(-1, -2)


def orthographic_ellipse(
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    *,
    scale=1.0,
    offset=(0.0, 0.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact silhouette of ellipsoids projected along the camera z axis, in pixels.

    centres (..., 3) [m], radii (..., 3) [m], rotations (..., 3, 3) local-to-camera; they
    broadcast against each other. Pixels are ``u = scale * x + offset[0]``,
    ``v = scale * y + offset[1]`` (a weak-perspective camera): ``scale`` [px/m] is a number or a
    tensor broadcasting against the batch shape ``...`` (e.g. (B, 1) for (B, E) ellipsoids);
    ``offset`` [px] is a pair or a tensor broadcasting against (..., 2) (e.g. (B, 1, 2)).

    Returns ``m`` (..., 2) [px] and ``S`` (..., 2, 2) [px^-2], the silhouette being
    ``{p : (p - m)^T S (p - m) <= 1}``. In metres ``S`` is the Schur complement
    ``A_xy - A_xz A_zz^-1 A_zx`` of A; it is computed through the block-inverse identity as
    ``((A^-1)_xy)^-1``, which uses ``r^2`` instead of ``r^-2`` and so does not cancel
    catastrophically for flat ellipsoids in float32.
    """
    _check_ellipsoids("orthographic_ellipse", centres, radii, rotations)
    like = dict(dtype=centres.dtype, device=centres.device)
    scale = torch.as_tensor(scale, **like)
    offset = torch.as_tensor(offset, **like)
    if offset.dim() < 1 or offset.shape[-1] != 2:
        raise ValueError(f"orthographic_ellipse: offset must have shape (..., 2), "
                         f"got {tuple(offset.shape)}")
    S = _inv2(_dual(radii, rotations)[..., :2, :2])
    m = scale[..., None] * centres[..., :2] + offset
    S = S / (scale**2)[..., None, None]
    batch = torch.broadcast_shapes(m.shape[:-1], S.shape[:-2])
    return m.expand(*batch, 2), S.expand(*batch, 2, 2)


def pinhole_ellipse(
    centres: torch.Tensor, radii: torch.Tensor, rotations: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact perspective silhouette of ellipsoids seen by a pinhole camera at the origin.

    centres (..., 3) [m], radii (..., 3) [m], rotations (..., 3, 3), all in the OpenCV camera
    frame; K (..., 3, 3) intrinsics [px] with last row (0, 0, 1) (skew allowed). Everything
    broadcasts (e.g. K (B, 1, 3, 3) for (B, E) ellipsoids). Returns ``m`` (..., 2) [px],
    ``S`` (..., 2, 2) [px^-2] and ``valid`` (...,) bool.

    The dual quadric ``Q* = [[A^-1 - c c^T, -c], [-c^T, -1]]`` images to the dual conic
    ``C* = K (A^-1 - c c^T) K^T``, and the conic ``C = inv(C*)``. The conic is formed in normalised
    image coordinates ``(x/z, y/z)`` (``K = I``) and the ellipse then mapped to pixels by the affine
    part of K, which is the same ellipse but keeps the principal point (hundreds of px) out of the
    cancellation. ``C`` is taken as the adjugate of the dual conic: the extraction ``m = -M^-1 b``,
    ``S = M / (b^T M^-1 b - e)`` from ``C = [[M, b], [b^T, e]]`` is invariant to the scale and sign
    of C, so the determinant (near zero for small, far ellipsoids) is never divided by.

    ``valid`` is False where the ellipsoid is not entirely in front of the camera (its lowest z,
    ``c_z - sqrt((A^-1)_zz)``, is <= 0: the camera is inside it, or it crosses or lies behind
    z = 0), where the silhouette is unbounded. There ``m`` is the principal point and ``S`` the
    identity (a 1 px circle), both finite with zero gradient, so batched losses can mask them.
    """
    _check_ellipsoids("pinhole_ellipse", centres, radii, rotations)
    if K.dim() < 2 or tuple(K.shape[-2:]) != (3, 3):
        raise ValueError(f"pinhole_ellipse: K must have shape (..., 3, 3), got {tuple(K.shape)}")
    Ainv = _dual(radii, rotations)
    batch = torch.broadcast_shapes(centres.shape[:-1], Ainv.shape[:-2], K.shape[:-2])
    c = centres.expand(*batch, 3)
    Ainv = Ainv.expand(*batch, 3, 3)
    valid = c[..., 2] - torch.sqrt(Ainv[..., 2, 2]) > 0
    # Invalid entries are replaced by a harmless ellipsoid before any arithmetic, so that neither
    # the forward values nor the gradients of the unused branch can become inf or NaN.
    eye = torch.eye(3, dtype=c.dtype, device=c.device)
    c = torch.where(valid[..., None], c, eye[2])
    Ainv = torch.where(valid[..., None, None], Ainv, 0.01 * eye)
    D = Ainv - c[..., :, None] * c[..., None, :]
    d0, d1, d2 = D.unbind(-2)
    C = torch.stack((torch.linalg.cross(d1, d2), torch.linalg.cross(d2, d0),
                     torch.linalg.cross(d0, d1)), -2)  # adj(D), = det(D) inv(D) for symmetric D
    M, b, e = C[..., :2, :2], C[..., :2, 2], C[..., 2, 2]
    mq = -(_inv2(M) @ b[..., None])[..., 0]
    Sq = M / (-(b * mq).sum(-1) - e)[..., None, None]
    K = K.expand(*batch, 3, 3)
    K2, k = K[..., :2, :2], K[..., :2, 2]
    m = (K2 @ mq[..., None])[..., 0] + k
    K2inv = _inv2(K2)
    S = K2inv.transpose(-1, -2) @ Sq @ K2inv
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    # Only a positive-definite S is an ellipse; rounding can break that for ellipsoids grazing
    # z = 0, whose silhouettes are huge anyway.
    valid = valid & (det > 0) & (S[..., 0, 0] > 0) & torch.isfinite(S).all((-1, -2))
    valid = valid & torch.isfinite(m).all(-1)
    m = torch.where(valid[..., None], m, k)
    S = torch.where(valid[..., None, None], S, eye[:2, :2])
    return m, S, valid


def _quadratic_form(m: torch.Tensor, S: torch.Tensor, height: int, width: int):
    """``(p - m)^T S (p - m)`` and ``|p - m|^2`` (..., H, W) over all pixel centres p."""
    u = torch.arange(width, dtype=m.dtype, device=m.device)
    v = torch.arange(height, dtype=m.dtype, device=m.device)
    # (..., 1, W) and (..., H, 1): only the products below are full (..., H, W) tensors.
    dx = u - m[..., 0, None, None]
    dy = v[:, None] - m[..., 1, None, None]
    s01 = (S[..., 0, 1] + S[..., 1, 0])[..., None, None]
    q = S[..., 0, 0, None, None] * dx * dx + s01 * dx * dy + S[..., 1, 1, None, None] * dy * dy
    return q, dx * dx + dy * dy


def _signed_distance(m: torch.Tensor, S: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Approximate signed pixel distance (..., H, W) to each ellipse, negative inside.

    ``d = |p - m| - 1 / sqrt(w^T S w)`` with ``w = (p - m) / |p - m|``, i.e. the distance from the
    centre minus the ellipse's radius along that ray, which equals ``|p - m| (1 - 1/k)`` with
    ``k^2 = (p - m)^T S (p - m)`` and is exact for circles. The epsilon in both the numerator and
    denominator of the squared radius makes it tend to ``1 / sqrt(mean eigenvalue of S)`` at
    p = m, where the direction is undefined, with finite gradients.
    """
    q, rho2 = _quadratic_form(m, S, height, width)
    rho2 = rho2 + _EPS_PX2
    radius2 = rho2 / (q + _EPS_PX2 * 0.5 * (S[..., 0, 0] + S[..., 1, 1])[..., None, None])
    return torch.sqrt(rho2) - torch.sqrt(radius2)


def soft_occupancy(
    m: torch.Tensor, S: torch.Tensor, height: int, width: int, *, sigma: float = 0.5
) -> torch.Tensor:
    """Soft mask ``sigmoid(-d / sigma)`` (..., H, W) in [0, 1] of ellipses m, S.

    m (..., 2) [px], S (..., 2, 2) [px^-2], e.g. from the projections above. ``d`` [px] is the
    approximate signed distance of each pixel centre to the ellipse boundary (exact for circles),
    so ``sigma`` [px] is the width of the soft edge and the 0.5 level set is the exact ellipse.
    Differentiable in m and S, with finite gradients everywhere.
    """
    _check_ellipses("soft_occupancy", m, S)
    height, width = _check_grid("soft_occupancy", height, width)
    _check_sigma("soft_occupancy", sigma)
    return torch.sigmoid(-_signed_distance(m, S, height, width) / sigma)


def _log_outside(m, S, w, height: int, width: int, sigma: float) -> torch.Tensor:
    """``sum_i w_i log(1 - o_i)`` (..., H, W) over the ellipse axis of m (..., E, 2)."""
    logs = F.logsigmoid(_signed_distance(m, S, height, width) / sigma)  # log(1 - o), stable
    if w is not None:
        logs = logs * w[..., None, None]
    return logs.sum(-3)


def soft_union(
    m: torch.Tensor,
    S: torch.Tensor,
    height: int,
    width: int,
    *,
    sigma: float = 0.5,
    weights: torch.Tensor | None = None,
    chunk: int | None = None,
) -> torch.Tensor:
    """Soft mask (..., H, W) of the union of ellipses m (..., E, 2) [px], S (..., E, 2, 2) [px^-2].

    ``1 - prod_i (1 - o_i)^w_i`` with ``o_i`` from :func:`soft_occupancy`, evaluated as
    ``-expm1(sum_i w_i logsigmoid(d_i / sigma))`` so that many overlapping ellipses neither
    underflow nor lose their gradient. ``weights`` (..., E) (broadcasting against m's batch
    shape) excludes ellipses at 0 (e.g. invalid pinhole silhouettes, or the object from the
    hand mask) and keeps them at 1; None keeps all. ``chunk`` visits that many ellipses at a time
    to bound memory (see the module docstring); results equal the unchunked ones.
    """
    _check_ellipses("soft_union", m, S)
    if m.dim() < 2:
        raise ValueError(f"soft_union: m must have shape (..., E, 2), got {tuple(m.shape)}")
    height, width = _check_grid("soft_union", height, width)
    _check_sigma("soft_union", sigma)
    n = m.shape[-2]
    if weights is not None:
        weights = torch.as_tensor(weights, dtype=m.dtype, device=m.device)
        try:
            weights = weights.expand(m.shape[:-1])
        except RuntimeError:
            raise ValueError(f"soft_union: weights must broadcast to (..., E) = "
                             f"{tuple(m.shape[:-1])}, got {tuple(weights.shape)}") from None
    if chunk is not None and (isinstance(chunk, bool) or operator.index(chunk) < 1):
        raise ValueError(f"soft_union: chunk must be a positive count or None, got {chunk!r}")
    if chunk is None or chunk >= n:
        return -torch.expm1(_log_outside(m, S, weights, height, width, sigma))
    grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (m, S, weights))
    total = m.new_zeros(*m.shape[:-2], height, width)
    for i in range(0, n, chunk):
        args = (m[..., i:i + chunk, :], S[..., i:i + chunk, :, :],
                None if weights is None else weights[..., i:i + chunk], height, width, sigma)
        if grad:
            total = total + checkpoint(_log_outside, *args, use_reentrant=False)
        else:
            total = total + _log_outside(*args)
    return -torch.expm1(total)


def ellipse_mask(m: torch.Tensor, S: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Hard mask (..., H, W) bool: pixel centres p with ``(p - m)^T S (p - m) <= 1``.

    m (..., 2) [px], S (..., 2, 2) [px^-2]; not differentiable (use :func:`soft_occupancy`).
    """
    _check_ellipses("ellipse_mask", m, S)
    height, width = _check_grid("ellipse_mask", height, width)
    return _quadratic_form(m, S, height, width)[0] <= 1.0
