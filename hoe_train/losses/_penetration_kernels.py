"""Warp kernels of the penetration loss L_in (paper Eq. 4); see ``penetration.py``.

One thread per (sample b, ellipsoid i, surface point p). The point is
``x = c_i + R_i (r_i * u_p)``; against every ellipsoid j with a non-zero pair weight w[b, i, j]
the thread evaluates ``E_j(x) = |diag(r_j)^-1 R_j^T (x - c_j)|^2 - 1`` and adds ``-w E_j(x)``
where ``E_j(x) < 0``. Points outside j's bounding sphere are skipped before the full test,
which removes most pairs of a hand. Sums and gradients are accumulated with atomics only where
a point is inside, so the cost of the atomics follows the amount of penetration, and nothing of
size B x E x E x P is ever stored.

Gradients (backward kernel), with s = dL/dE_j = -w * grad_out[b], q = v / r_j, v = R_j^T d,
d = x - c_j:
    dE/dx   = 2 R_j (q / r_j)              -> accumulated for the point, then to c_i, r_i, R_i
    dE/dc_j = -dE/dx
    dE/dr_j = -2 q^2 / r_j                 (elementwise)
    dE/dR_j = 2 d (q / r_j)^T              (outer product)
and for the point ``x`` itself: dx/dc_i = I, dL/dr_i = (R_i^T g_x) * u_p, dL/dR_i = g_x (r_i*u_p)^T.

All kernels are generic over float32 / float64 (vec3 / mat33 of either precision).
"""

from __future__ import annotations

import functools
from typing import Any

from ..warp_runtime import warp

wp = warp()


@wp.func
def _max3(v: Any):
    return wp.max(v[0], wp.max(v[1], v[2]))


@wp.kernel
def _penetration_forward_kernel(
    centres: wp.array(dtype=Any, ndim=2),
    radii: wp.array(dtype=Any, ndim=2),
    rotations: wp.array(dtype=Any, ndim=2),
    directions: wp.array(dtype=Any),
    weights: wp.array(dtype=Any, ndim=3),
    loss: wp.array(dtype=Any),
):
    b, i, p = wp.tid()
    n = centres.shape[1]
    r_i = radii[b, i]
    x = centres[b, i] + rotations[b, i] @ wp.cw_mul(r_i, directions[p])
    zero = type(r_i[0])(0.0)
    one = type(r_i[0])(1.0)
    acc = zero
    for j in range(n):
        w = weights[b, i, j]
        if w != zero:
            r_j = radii[b, j]
            d = x - centres[b, j]
            bound = _max3(r_j)
            if wp.dot(d, d) < bound * bound:
                q = wp.cw_div(wp.transpose(rotations[b, j]) @ d, r_j)
                e = wp.dot(q, q) - one
                if e < zero:
                    acc = acc - w * e
    if acc != zero:
        wp.atomic_add(loss, b, acc)


@wp.kernel
def _penetration_backward_kernel(
    centres: wp.array(dtype=Any, ndim=2),
    radii: wp.array(dtype=Any, ndim=2),
    rotations: wp.array(dtype=Any, ndim=2),
    directions: wp.array(dtype=Any),
    weights: wp.array(dtype=Any, ndim=3),
    grad_loss: wp.array(dtype=Any),
    grad_centres: wp.array(dtype=Any, ndim=2),
    grad_radii: wp.array(dtype=Any, ndim=2),
    grad_rotations: wp.array(dtype=Any, ndim=2),
):
    b, i, p = wp.tid()
    n = centres.shape[1]
    r_i = radii[b, i]
    u = directions[p]
    local = wp.cw_mul(r_i, u)
    rot_i = rotations[b, i]
    x = centres[b, i] + rot_i @ local
    zero = type(r_i[0])(0.0)
    one = type(r_i[0])(1.0)
    two = type(r_i[0])(2.0)
    g = grad_loss[b]
    gx = x - x  # a zero vector of x's type
    active = bool(False)  # noqa: UP018 - Warp needs a constructor for a loop-carried variable
    for j in range(n):
        w = weights[b, i, j]
        if w != zero:
            r_j = radii[b, j]
            d = x - centres[b, j]
            bound = _max3(r_j)
            if wp.dot(d, d) < bound * bound:
                rot_j = rotations[b, j]
                q = wp.cw_div(wp.transpose(rot_j) @ d, r_j)
                e = wp.dot(q, q) - one
                if e < zero:
                    s = -w * g
                    qr = wp.cw_div(q, r_j)
                    dedx = two * (rot_j @ qr)
                    gx = gx + s * dedx
                    active = True
                    wp.atomic_add(grad_centres, b, j, -s * dedx)
                    wp.atomic_add(grad_radii, b, j, -two * s * wp.cw_mul(q, qr))
                    wp.atomic_add(grad_rotations, b, j, two * s * wp.outer(d, qr))
    if active:
        wp.atomic_add(grad_centres, b, i, gx)
        wp.atomic_add(grad_radii, b, i, wp.cw_mul(wp.transpose(rot_i) @ gx, u))
        wp.atomic_add(grad_rotations, b, i, wp.outer(gx, local))


# Block-cooperative variants: one block of lanes per (sample b, ellipsoid i), each lane taking a
# stride of the surface points; sums are reduced across the block with tiles and written with
# one atomic per block. On the CPU a block is one lane (Warp's CPU tile semantics), so the same
# code visits every point serially there.


@wp.func
def _spheres_apart(c_i: Any, r_i: Any, c_j: Any, r_j: Any):
    d = c_i - c_j
    reach = _max3(r_i) + _max3(r_j)
    return wp.dot(d, d) >= reach * reach


@wp.kernel
def _penetration_forward_tiled_kernel(
    centres: wp.array(dtype=Any, ndim=2),
    radii: wp.array(dtype=Any, ndim=2),
    rotations: wp.array(dtype=Any, ndim=2),
    directions: wp.array(dtype=Any),
    weights: wp.array(dtype=Any, ndim=3),
    loss: wp.array(dtype=Any),
):
    b, i, lane = wp.tid()
    n = centres.shape[1]
    n_points = directions.shape[0]
    r_i = radii[b, i]
    c_i = centres[b, i]
    rot_i = rotations[b, i]
    zero = type(r_i[0])(0.0)
    one = type(r_i[0])(1.0)
    acc = zero
    for j in range(n):
        w = weights[b, i, j]
        r_j = radii[b, j]
        c_j = centres[b, j]
        # the same for every lane of the block, so the block skips whole far pairs together
        if w != zero and not _spheres_apart(c_i, r_i, c_j, r_j):
            rot_jt = wp.transpose(rotations[b, j])
            bound = _max3(r_j)
            for p in range(lane, n_points, wp.block_dim()):
                d = c_i + rot_i @ wp.cw_mul(r_i, directions[p]) - c_j
                if wp.dot(d, d) < bound * bound:
                    q = wp.cw_div(rot_jt @ d, r_j)
                    e = wp.dot(q, q) - one
                    if e < zero:
                        acc = acc - w * e
    total = wp.tile_sum(wp.tile(acc))
    if lane == 0 and total[0] != zero:
        wp.atomic_add(loss, b, total[0])


@wp.kernel
def _penetration_backward_tiled_kernel(
    centres: wp.array(dtype=Any, ndim=2),
    radii: wp.array(dtype=Any, ndim=2),
    rotations: wp.array(dtype=Any, ndim=2),
    directions: wp.array(dtype=Any),
    weights: wp.array(dtype=Any, ndim=3),
    grad_loss: wp.array(dtype=Any),
    grad_centres: wp.array(dtype=Any, ndim=2),
    grad_radii: wp.array(dtype=Any, ndim=2),
    grad_rotations: wp.array(dtype=Any, ndim=2),
):
    b, i, lane = wp.tid()
    n = centres.shape[1]
    n_points = directions.shape[0]
    r_i = radii[b, i]
    c_i = centres[b, i]
    rot_i = rotations[b, i]
    zero = type(r_i[0])(0.0)
    one = type(r_i[0])(1.0)
    two = type(r_i[0])(2.0)
    g = grad_loss[b]
    zero3 = c_i - c_i
    zero33 = rot_i - rot_i
    own_c = zero3
    own_r = zero3
    own_rot = zero33
    for j in range(n):
        w = weights[b, i, j]
        r_j = radii[b, j]
        c_j = centres[b, j]
        if w != zero and not _spheres_apart(c_i, r_i, c_j, r_j):
            rot_j = rotations[b, j]
            rot_jt = wp.transpose(rot_j)
            bound = _max3(r_j)
            s = -w * g
            gc = zero3
            gr = zero3
            grot = zero33
            for p in range(lane, n_points, wp.block_dim()):
                u = directions[p]
                local = wp.cw_mul(r_i, u)
                d = c_i + rot_i @ local - c_j
                if wp.dot(d, d) < bound * bound:
                    q = wp.cw_div(rot_jt @ d, r_j)
                    e = wp.dot(q, q) - one
                    if e < zero:
                        qr = wp.cw_div(q, r_j)
                        gx = (two * s) * (rot_j @ qr)
                        gc = gc - gx
                        gr = gr - (two * s) * wp.cw_mul(q, qr)
                        grot = grot + (two * s) * wp.outer(d, qr)
                        own_c = own_c + gx
                        own_r = own_r + wp.cw_mul(wp.transpose(rot_i) @ gx, u)
                        own_rot = own_rot + wp.outer(gx, local)
            sum_c = wp.tile_sum(wp.tile(gc, preserve_type=True))
            sum_r = wp.tile_sum(wp.tile(gr, preserve_type=True))
            sum_rot = wp.tile_sum(wp.tile(grot, preserve_type=True))
            if lane == 0:
                wp.atomic_add(grad_centres, b, j, sum_c[0])
                wp.atomic_add(grad_radii, b, j, sum_r[0])
                wp.atomic_add(grad_rotations, b, j, sum_rot[0])
    sum_c = wp.tile_sum(wp.tile(own_c, preserve_type=True))
    sum_r = wp.tile_sum(wp.tile(own_r, preserve_type=True))
    sum_rot = wp.tile_sum(wp.tile(own_rot, preserve_type=True))
    if lane == 0:
        wp.atomic_add(grad_centres, b, i, sum_c[0])
        wp.atomic_add(grad_radii, b, i, sum_r[0])
        wp.atomic_add(grad_rotations, b, i, sum_rot[0])


@functools.lru_cache(maxsize=8)
def concrete(name: str, variant: str, double: bool):
    """The float32 or float64 instance of a kernel, made once: launching a generic kernel
    infers its argument types on every call, which costs more host time than the whole launch
    of a batch-64 loss."""
    vec, mat, s = (wp.vec3d, wp.mat33d, wp.float64) if double else (wp.vec3f, wp.mat33f,
                                                                     wp.float32)
    inputs = [wp.array(dtype=vec, ndim=2), wp.array(dtype=vec, ndim=2),
              wp.array(dtype=mat, ndim=2), wp.array(dtype=vec), wp.array(dtype=s, ndim=3)]
    if name == "forward":
        types = [*inputs, wp.array(dtype=s)]
    else:
        types = [*inputs, wp.array(dtype=s), wp.array(dtype=vec, ndim=2),
                 wp.array(dtype=vec, ndim=2), wp.array(dtype=mat, ndim=2)]
    suffix = "_tiled_kernel" if variant == "tiled" else "_kernel"
    return wp.overload(globals()[f"_penetration_{name}{suffix}"], types)
