"""Rotation conversions that stay finite and differentiable at (and near) zero angle.

Conventions used everywhere in hoe_train:
- axis-angle ``a`` (..., 3): rotation by ``|a|`` radians about ``a / |a|``, right-hand rule;
- rotation matrices ``R`` (..., 3, 3) act on column vectors, ``x_world = R @ x_local``;
- quaternions (..., 4) are ``(w, x, y, z)``, scalar first;
- Euler angles (..., 3) are intrinsic: for the order ``"xyz"`` (the default),
  ``R = Rx(e0) @ Ry(e1) @ Rz(e2)``, the rotation of three hinges in series (first about x, then
  about the rotated y, then about the twice-rotated z); any Tait-Bryan order is available.

Written here rather than taken from pytorch-kinematics' copy of pytorch3d's conversions because
those return NaN gradients at exactly zero angle (checked: ``axis_angle_to_quaternion`` and
``matrix_to_axis_angle`` both give NaN at the identity), and the template pose of the hand model
is exactly zero angle on every link. Each branch below that divides by an angle is guarded by the
"double where": the unused branch is evaluated at a safe value so that its gradient is finite.
"""

from __future__ import annotations

import torch

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "axis_angle_to_quaternion",
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "euler_xyz_to_matrix",
    "matrix_to_euler_xyz",
    "euler_to_matrix",
    "matrix_to_euler",
    "skew",
    "rotation_angle",
]

# Below this squared angle the Taylor series is used; the first neglected term is angle^6 / 5040,
# i.e. below 1e-15 relative, so the series is exact to float64 precision in its range.
_SMALL_SQ = 1e-4


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]_x`` (..., 3, 3) of vectors ``v`` (..., 3)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        (torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)),
        -2,
    )


def axis_angle_to_matrix(a: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, ``R = I + sin(t)/t K + (1 - cos t)/t^2 K^2`` with ``K = [a]_x``.

    a: (..., 3) axis-angle [rad]. Returns (..., 3, 3). Written with ``K^2 = a a^T - t^2 I`` so
    that it is a handful of tensor operations: the hand model calls it on every link.
    """
    t2 = (a * a).sum(-1)
    small = t2 < _SMALL_SQ
    t2s = torch.where(small, torch.ones_like(t2), t2)
    ts = torch.sqrt(t2s)
    c1 = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(ts) / ts)
    c2 = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(ts)) / t2s)
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    outer = a[..., :, None] * a[..., None, :]
    return ((1.0 - c2 * t2)[..., None, None] * eye + c1[..., None, None] * skew(a)
            + c2[..., None, None] * outer)


def axis_angle_to_quaternion(a: torch.Tensor) -> torch.Tensor:
    """a: (..., 3) axis-angle [rad] -> (..., 4) unit quaternion (w, x, y, z) with w >= 0."""
    t2 = (a * a).sum(-1)
    small = t2 < _SMALL_SQ
    ts = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    # sin(t/2)/t and cos(t/2) with their series near zero.
    s = torch.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, torch.sin(0.5 * ts) / ts)
    w = torch.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, torch.cos(0.5 * ts))
    return torch.cat((w[..., None], s[..., None] * a), -1)


def quaternion_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """q: (..., 4) quaternion (w, x, y, z), any norm > 0 -> (..., 3) axis-angle, angle <= pi."""
    q = q / q.norm(dim=-1, keepdim=True)
    # q and -q are the same rotation: take w >= 0 so that the angle is at most pi.
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < 1e-8
    ns = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    ws = torch.where(small, torch.ones_like(w), w)
    # angle / |v| = 2 atan2(|v|, w) / |v|; near |v| = 0 (then w ~ 1): 2/w - 2|v|^2 / (3 w^3).
    ratio = torch.where(small, 2.0 / ws - 2.0 * n2 / (3.0 * ws**3), 2.0 * torch.atan2(ns, w) / ns)
    return ratio[..., None] * v


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """q: (..., 4) quaternion (w, x, y, z), any norm > 0 -> (..., 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            torch.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            torch.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        -2,
    )


def matrix_to_quaternion(m: torch.Tensor) -> torch.Tensor:
    """m: (..., 3, 3) rotation -> (..., 4) unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: of the four algebraically equal formulas the one with the largest
    denominator is taken per element, so no branch divides by a small number.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z; clamped at a positive floor so that the sqrt is finite.
    sq = torch.stack(
        (
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ),
        -1,
    )
    d = 2.0 * torch.sqrt(sq.clamp_min(1e-12))  # = 4 |q_i|
    cands = torch.stack(
        (
            torch.stack((d[..., 0] / 4, (m21 - m12) / d[..., 0], (m02 - m20) / d[..., 0],
                         (m10 - m01) / d[..., 0]), -1),
            torch.stack(((m21 - m12) / d[..., 1], d[..., 1] / 4, (m01 + m10) / d[..., 1],
                         (m02 + m20) / d[..., 1]), -1),
            torch.stack(((m02 - m20) / d[..., 2], (m01 + m10) / d[..., 2], d[..., 2] / 4,
                         (m12 + m21) / d[..., 2]), -1),
            torch.stack(((m10 - m01) / d[..., 3], (m02 + m20) / d[..., 3], (m12 + m21) / d[..., 3],
                         d[..., 3] / 4), -1),
        ),
        -2,
    )
    best = sq.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(m: torch.Tensor) -> torch.Tensor:
    """m: (..., 3, 3) rotation -> (..., 3) axis-angle [rad], angle in [0, pi]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(m))


def _axis_rotation(axis: int, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, i = torch.zeros_like(angle), torch.ones_like(angle)
    if axis == 0:
        rows = ((i, o, o), (o, c, -s), (o, s, c))
    elif axis == 1:
        rows = ((c, o, s), (o, i, o), (-s, o, c))
    else:
        rows = ((c, -s, o), (s, c, o), (o, o, i))
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _parse_order(order: str) -> tuple[int, int, int]:
    axes = tuple("xyz".index(a) for a in order) if set(order) <= set("xyz") else ()
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"Euler order must be a permutation of 'xyz', got {order!r}")
    return axes


def euler_to_matrix(e: torch.Tensor, order: str = "xyz") -> torch.Tensor:
    """e: (..., 3) intrinsic Euler angles [rad] about the axes ``order`` (e.g. ``"yzx"``)
    -> ``R_order[0](e0) @ R_order[1](e1) @ R_order[2](e2)`` (..., 3, 3)."""
    i, j, k = _parse_order(order)
    r0, r1, r2 = (_axis_rotation(a, e[..., n]) for n, a in enumerate((i, j, k)))
    return r0 @ r1 @ r2


def matrix_to_euler(m: torch.Tensor, order: str = "xyz") -> torch.Tensor:
    """m: (..., 3, 3) -> intrinsic Euler angles (..., 3) for ``order``; e0, e2 in (-pi, pi],
    e1 in [-pi/2, pi/2].

    Gimbal lock at ``|e1| = pi/2``: there only ``e0 + e2`` (or ``e0 - e2``) is determined.
    """
    i, j, k = _parse_order(order)
    # +1 for the cyclic orders (xyz, yzx, zxy), -1 for the others.
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    e1 = torch.atan2(s * m[..., i, k], torch.sqrt(m[..., i, i] ** 2 + m[..., i, j] ** 2))
    e0 = torch.atan2(-s * m[..., j, k], m[..., k, k])
    e2 = torch.atan2(-s * m[..., i, j], m[..., i, i])
    return torch.stack((e0, e1, e2), -1)


def euler_xyz_to_matrix(e: torch.Tensor) -> torch.Tensor:
    """e: (..., 3) intrinsic XYZ Euler angles [rad] -> ``Rx(e0) Ry(e1) Rz(e2)`` (..., 3, 3)."""
    return euler_to_matrix(e, "xyz")


def matrix_to_euler_xyz(m: torch.Tensor) -> torch.Tensor:
    """m: (..., 3, 3) -> intrinsic XYZ Euler angles (..., 3), e1 in [-pi/2, pi/2]."""
    return matrix_to_euler(m, "xyz")


def rotation_angle(r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle [rad] (...,) between rotations r1, r2 (..., 3, 3): ``|log(r1^T r2)|``."""
    return matrix_to_axis_angle(r1.transpose(-1, -2) @ r2).norm(dim=-1)
