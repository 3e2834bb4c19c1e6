"""Warp kernel of the ray-cast renderer (see ``raycast_render.py``) and the per-primitive
constants it reads, prepared in torch.

The camera sits at the origin of the OpenCV camera frame; the ray through the pixel centre
(u, v) is ``d = K^-1 (u, v, 1)``, which has ``d_z = 1``, so the ray parameter t of every hit is
its depth z [m]. K is inverted in the kernel from its entries (it is upper triangular), which
keeps ``u - c_x`` one subtraction: a crop that shifts the principal point by whole pixels then
casts bit-identical rays.

Ellipsoids are given in their unit-sphere frame: ``M = diag(1/r) R^T`` maps camera directions
and ``o' = -M c`` is the camera centre there, both formed in float64; the hit solves
``|o' + t M d|^2 = 1``. The image's mesh is tested through its BVH with the ray moved into
mesh-local coordinates (a rigid map keeps t), limited to the nearest hit so far.

Culling: every primitive carries a box in normalised image coordinates (x/z, y/z) that holds
its silhouette (exact for ellipsoids, the projected local AABB for the mesh) and its lowest z;
each tile of ``tile`` x ``tile`` pixels gets the list of primitives whose box meets it, nearest
first, so a pixel visits only those and stops at the first whose lowest z lies beyond its best
hit. Threads: (image b, pixel row v, run of ``run`` columns inside one tile). On CUDA run = 1,
a thread per pixel; on the CPU, where Warp executes a launch serially, run = tile spreads the
per-thread set-up (index arithmetic, argument copies, the tile's list) over the run.
"""

from __future__ import annotations

import collections
import hashlib

import numpy as np
import torch

from ..warp_runtime import warp

__all__ = ["INF_BOX", "MARGIN", "NEAR_SLACK", "ellipsoid_constants", "render_kernel",
           "tile_candidates", "warp_mesh"]

wp = warp()
INF_BOX = (-float("inf"), float("inf"), -float("inf"), float("inf"))  # (x_min, x_max, y_min, y_max)
MARGIN = 1e-4  # widens boxes past float32 rounding in the kernel; 0.05 px at f = 500 px
NEAR_SLACK = 1e-5  # [m] lowers each lowest z past its float32 rounding, for the early stop


@wp.func
def _ellipsoid_t(m: wp.mat33f, o: wp.vec3f, d: wp.vec3f):
    """Nearest t > 0 of the ray ``o + t M d`` on the unit sphere, inf if none."""
    dd = m @ d
    a = wp.dot(dd, dd)
    # b^2 - a c by Lagrange's identity: the plain form cancels for far origins.
    disc = a - wp.length_sq(wp.cross(o, dd))
    t = float(wp.inf)
    if disc >= 0.0:
        root = wp.sqrt(disc)
        half_b = wp.dot(o, dd)
        # Citardauq: q has the sign of -b, so no root subtracts close numbers.
        q = -(half_b + wp.where(half_b >= 0.0, root, -root))
        t1 = q / a
        t2 = t1
        if q != 0.0:
            t2 = (wp.dot(o, o) - 1.0) / q
        t = wp.min(t1, t2)
        if t <= 0.0:
            t = wp.max(t1, t2)  # the camera is inside: the exit point is seen
        if t <= 0.0:
            t = float(wp.inf)
    return t


@wp.func
def _mesh_hit(mesh: wp.uint64, rot: wp.mat33f, origin: wp.vec3f, d: wp.vec3f, max_t: float):
    """(t, camera-frame face normal) of the nearest mesh hit before max_t; t = inf if none."""
    query = wp.mesh_query_ray(mesh, origin, rot @ d, max_t)
    out = wp.vec4f(wp.inf, 0.0, 0.0, 0.0)
    if query.result and query.t > 0.0:
        n = wp.transpose(rot) @ query.normal
        out = wp.vec4f(query.t, n[0], n[1], n[2])
    return out


@wp.kernel(enable_backward=False)
def render_kernel(
    K: wp.array(dtype=wp.mat33f),
    to_unit: wp.array2d(dtype=wp.mat33f),
    origin_unit: wp.array2d(dtype=wp.vec3f),
    boxes: wp.array2d(dtype=wp.vec4f),
    near: wp.array2d(dtype=wp.float32),
    cand: wp.array3d(dtype=wp.int32),
    count: wp.array2d(dtype=wp.int32),
    n_ell: int,
    tile: int,
    run: int,
    mesh_ids: wp.array(dtype=wp.uint64),
    mesh_rot: wp.array(dtype=wp.mat33f),
    mesh_origin: wp.array(dtype=wp.vec3f),
    depth: wp.array3d(dtype=wp.float32),
    ids: wp.array3d(dtype=wp.int32),
    normals: wp.array3d(dtype=wp.vec3f),
):
    b, v, chunk = wp.tid()
    width = depth.shape[2]
    u0 = chunk * run
    cell = (v // tile) * ((width + tile - 1) // tile) + u0 // tile
    n_cand = count[b, cell]
    k = K[b]
    y = (float(v) - k[1, 2]) / k[1, 1]
    for u in range(u0, wp.min(u0 + run, width)):
        x = (float(u) - k[0, 2] - k[0, 1] * y) / k[0, 0]
        d = wp.vec3f(x, y, 1.0)
        best = float(wp.inf)
        hit = int(-1)  # noqa: UP018 - Warp needs a constructor for a loop-carried variable
        n = wp.vec3f(0.0)
        for j in range(n_cand):
            e = cand[b, cell, j]
            if near[b, e] >= best:
                break  # candidates come nearest first: nothing later can be in front
            box = boxes[b, e]
            if x >= box[0] and x <= box[1] and y >= box[2] and y <= box[3]:
                if e < n_ell:
                    t = _ellipsoid_t(to_unit[b, e], origin_unit[b, e], d)
                    if t < best:
                        best = t
                        hit = e
                else:
                    h = _mesh_hit(mesh_ids[b], mesh_rot[b], mesh_origin[b], d,
                                  wp.min(best, 1.0e6))
                    if h[0] < best:
                        best = h[0]
                        hit = e
                        n = wp.vec3f(h[1], h[2], h[3])
        if hit >= 0 and hit < n_ell:
            m = to_unit[b, hit]
            # grad E at the hit is R diag(1/r) p' = M^T p', p' the point on the unit sphere.
            n = wp.normalize(wp.transpose(m) @ (origin_unit[b, hit] + best * (m @ d)))
        depth[b, v, u] = best
        ids[b, v, u] = hit
        normals[b, v, u] = n


def _view_box(Ainv: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Box (..., 4) in normalised image coordinates of the perspective silhouette of ellipsoids
    ``A^-1`` (..., 3, 3) [m^2], centres c (..., 3) [m].

    A plane through the camera, ``x = a z``, touches the ellipsoid where its normal
    ``(1, 0, -a)`` satisfies ``n^T (A^-1 - c c^T) n = 0`` (the dual quadric): a quadratic in a
    whose two roots bound x/z; likewise for y. An ellipsoid not entirely in front of the camera
    has an unbounded silhouette and gets the infinite box.
    """
    D = Ainv - c[..., :, None] * c[..., None, :]
    front = c[..., 2] - torch.sqrt(Ainv[..., 2, 2]) > 0  # then D_zz < 0 and both roots are real
    d22 = torch.where(front, D[..., 2, 2], -torch.ones_like(c[..., 2]))
    out = []
    for i in (0, 1):
        half = torch.sqrt((D[..., i, 2] ** 2 - D[..., i, i] * d22).clamp_min(0.0))
        r1, r2 = (D[..., i, 2] + half) / d22, (D[..., i, 2] - half) / d22
        out += [torch.minimum(r1, r2) - MARGIN, torch.maximum(r1, r2) + MARGIN]
    inf = torch.tensor(INF_BOX, dtype=c.dtype, device=c.device)
    return torch.where(front[..., None], torch.stack(out, -1), inf)


def ellipsoid_constants(centres, radii, rotations, keep):
    """``(M, o', box, near)`` of (B, E) ellipsoids in float64: M (B, E, 3, 3), o' (B, E, 3),
    box (B, E, 4) and near (B, E) the lowest z [m]; where ``keep`` (B, E) is False, or the
    ellipsoid lies wholly behind the camera, the box is empty (never hit)."""
    c, r, rot = centres.double(), radii.double(), rotations.double()
    M = rot.transpose(-1, -2) / r[..., :, None]
    Ainv = (rot * r[..., None, :] ** 2) @ rot.transpose(-1, -2)
    half_z = torch.sqrt(Ainv[..., 2, 2])  # the ellipsoid spans c_z -+ this in z
    keep = keep & (c[..., 2] + half_z > 0)
    empty = -torch.tensor(INF_BOX, dtype=c.dtype, device=c.device)
    box = torch.where(keep[..., None], _view_box(Ainv, c), empty)
    return M, -(M @ c[..., None])[..., 0], box, c[..., 2] - half_z - NEAR_SLACK


def tile_candidates(K: torch.Tensor, boxes: torch.Tensor, near: torch.Tensor, height: int,
                    width: int, tile: int):
    """Per tile the primitives whose box (B, P, 4) meets it, nearest ``near`` (B, P) first:
    ``(cand, count)``, cand (B, T, P) int32 of which the first ``count`` (B, T) are valid, the T
    tiles row-major."""
    Kd, dev = K.double(), boxes.device
    u0 = torch.arange(0, width, tile, dtype=torch.float64, device=dev)
    v0 = torch.arange(0, height, tile, dtype=torch.float64, device=dev)
    us = torch.stack((u0, (u0 + tile - 1).clamp_max(width - 1)), -1)  # (tx, 2) edge centres
    vs = torch.stack((v0, (v0 + tile - 1).clamp_max(height - 1)), -1)
    y = (vs - Kd[:, 1, 2, None, None]) / Kd[:, 1, 1, None, None]  # (B, ty, 2)
    # x at the tile's four corner pixels: K is affine, so they bound the whole tile.
    x = (us[:, :, None] - Kd[:, 0, 2, None, None, None, None]
         - Kd[:, 0, 1, None, None, None, None] * y[:, :, None, None, :])
    x = (x / Kd[:, 0, 0, None, None, None, None]).flatten(-2)  # (B, ty, tx, 4)
    y = y[:, :, None].expand(-1, -1, len(u0), -1)
    tb = torch.stack((x.amin(-1), x.amax(-1), y.amin(-1), y.amax(-1)), -1).flatten(1, 2)
    bx, tb = boxes[:, None], tb[:, :, None]  # (B, 1, P, 4) against (B, T, 1, 4)
    meet = ((bx[..., 0] <= tb[..., 1]) & (bx[..., 1] >= tb[..., 0])
            & (bx[..., 2] <= tb[..., 3]) & (bx[..., 3] >= tb[..., 2]))
    key = torch.where(meet, near[:, None], float("inf"))
    return key.argsort(-1).int().contiguous(), meet.sum(-1, dtype=torch.int32)


# wp.Mesh objects by (device, content hash): a dataset draws the same few hundred objects again
# and again, and a BVH build costs more than rendering a crop. An entry keeps the points and
# indices arrays that its BVH refers to alive.
_MESHES: collections.OrderedDict = collections.OrderedDict()
_MESH_CACHE_SIZE = 256


def warp_mesh(mesh, device: torch.device, b: int):
    """``((wp.Mesh, local AABB (2, 3) [m] float64), newly built)`` of a trimesh, cached; b
    names the image in errors."""
    v = np.ascontiguousarray(getattr(mesh, "vertices", np.zeros(0)), dtype=np.float32)
    f = np.ascontiguousarray(getattr(mesh, "faces", np.zeros(0)), dtype=np.int32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or (
            f.min() < 0 or f.max() >= len(v)) or not np.isfinite(v).all():
        raise ValueError(f"render: meshes[{b}] must be a trimesh.Trimesh with finite vertices "
                         f"and at least one valid triangle")
    h = hashlib.blake2b(v.tobytes(), digest_size=16)
    h.update(f.tobytes())
    wd = wp.device_from_torch(device)
    key = (str(wd), v.shape, f.shape, h.digest())
    if key in _MESHES:
        _MESHES.move_to_end(key)
        return _MESHES[key], False
    _MESHES[key] = (wp.Mesh(points=wp.array(v, dtype=wp.vec3f, device=wd),
                            indices=wp.array(f.reshape(-1), dtype=wp.int32, device=wd)),
                    torch.from_numpy(np.stack((v.min(0), v.max(0))).astype(np.float64)))
    if len(_MESHES) > _MESH_CACHE_SIZE:
        old_key, old_entry = _MESHES.popitem(last=False)
        if old_key[0].startswith("cuda"):
            wp.synchronize_device(old_key[0])  # a launch in flight may still read its BVH
        del old_entry
    return _MESHES[key], True
