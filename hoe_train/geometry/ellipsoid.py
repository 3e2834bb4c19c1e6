"""The ellipsoid primitive of paper Eq. 1, batched in torch.

An ellipsoid is given by its centre ``c`` (..., 3) [m], radii ``r`` (..., 3) [m] along its local
axes and a rotation ``R`` (..., 3, 3) whose columns are those axes in the outer frame (local to
outer: ``x = c + R @ x_local``). The paper writes Eq. 1 with ``A = R(a)^T diag(r)^-2 R(a)``,
where its ``R(a)`` maps outer to local coordinates; in our local-to-outer convention the same
matrix is ``A = R diag(r)^-2 R^T``, and

    E(x | c, r, R) = (x - c)^T A (x - c) - 1,

negative inside, zero on the surface, positive outside.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "ellipsoid_matrix",
    "ellipsoid_implicit",
    "ellipsoid_local",
    "surface_points",
    "ellipsoid_volume",
]


def ellipsoid_matrix(radii: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """``A = R diag(r)^-2 R^T`` (..., 3, 3) [m^-2], symmetric positive definite for r > 0.

    radii: (..., 3) [m]; rotations: (..., 3, 3) local-to-outer.
    """
    return (rotations / radii[..., None, :] ** 2) @ rotations.transpose(-1, -2)


def ellipsoid_local(
    x: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor, rotations: torch.Tensor
) -> torch.Tensor:
    """Points in the ellipsoid's unit-sphere coordinates, ``diag(r)^-1 R^T (x - c)`` (..., 3).

    All arguments broadcast against each other: x (..., 3) [m], centres (..., 3) [m],
    radii (..., 3) [m], rotations (..., 3, 3).
    """
    d = x - centres
    return (rotations.transpose(-1, -2) @ d[..., None])[..., 0] / radii


def ellipsoid_implicit(
    x: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor, rotations: torch.Tensor
) -> torch.Tensor:
    """Paper Eq. 1, ``E(x) = (x - c)^T A (x - c) - 1`` (...,), dimensionless.

    Evaluated in local coordinates (``|diag(r)^-1 R^T (x - c)|^2 - 1``), which equals Eq. 1 and
    does not lose precision to forming A for flat ellipsoids. Arguments broadcast as in
    :func:`ellipsoid_local`.
    """
    u = ellipsoid_local(x, centres, radii, rotations)
    return (u * u).sum(-1) - 1.0


def surface_points(
    centres: torch.Tensor, radii: torch.Tensor, rotations: torch.Tensor, directions: torch.Tensor
) -> torch.Tensor:
    """Map unit directions onto each ellipsoid, ``x = c + R diag(r) u`` (paper Sec. 3.1).

    centres (..., 3) [m], radii (..., 3) [m], rotations (..., 3, 3); directions (P, 3) unit
    vectors. Returns (..., P, 3) [m], every point with ``E(x) = 0``.
    """
    scaled = directions * radii[..., None, :]  # (..., P, 3)
    return centres[..., None, :] + scaled @ rotations.transpose(-1, -2)


def ellipsoid_volume(radii: torch.Tensor) -> torch.Tensor:
    """Volume ``4/3 pi r0 r1 r2`` (...,) [m^3] of ellipsoids with radii (..., 3) [m]."""
    return (4.0 / 3.0 * math.pi) * radii.prod(-1)
