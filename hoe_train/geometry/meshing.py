"""Ellipsoids to one watertight triangle mesh (paper Sec. 3.1, "Mesh conversion", Eq. 3).

The paper's surface is the zero set of ``M(x) = min_i E_i(x)``, i.e. the union of the
ellipsoids, optionally smoothed by "additional convex hull calculations". Two ways to build it:

- ``"manifold"``: each ellipsoid is a tessellated unit sphere under ``x = c + R diag(r) u`` and
  the pieces are unioned exactly by manifold3d. Vertices lie on the ellipsoids, so the mesh is
  slightly inside them (about -1.0 % volume at 48 segments, -0.56 % at 64, -0.25 % at 96).
- ``"marching_cubes"``: the zero isosurface of Eq. 3 sampled on a regular grid.

Both return a watertight, outward-oriented ``trimesh.Trimesh`` in the ellipsoids' frame [m].
"""

from __future__ import annotations

from collections.abc import Sequence

import manifold3d
import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes

__all__ = ["ellipsoid_manifold", "ellipsoids_to_mesh"]

_DEFAULT_MAX_CELLS = 8_000_000  # the default voxel is coarsened to keep the grid below this
_HARD_MAX_CELLS = 64_000_000  # an explicit voxel above this would need > 0.5 GB per field
_NUDGE = 1e-3  # [voxel] minimum distance of a grid sample from the level
_SLIVER = 1e-7  # components below this fraction of the total volume are dropped after a union
_PAD = 2  # empty voxels around the shape, so that marching cubes closes every surface


def _as_array(x, name: str) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def _check(centres, radii, rotations, batched: bool):
    names = ("centres", "radii", "rotations") if batched else ("centre", "radii", "rotation")
    c, r, R = (_as_array(x, nm) for x, nm in zip((centres, radii, rotations), names, strict=True))
    lead = c.shape[:1] if batched else ()
    for a, nm, tail in zip((c, r, R), names, ((3,), (3,), (3, 3)), strict=True):
        if a.shape != (*lead, *tail):
            want = ("E", *tail) if batched else tail
            raise ValueError(f"{nm} must have shape {want}, got {a.shape}")
    if np.any(r <= 0):
        raise ValueError(f"radii must be positive, got min {r.min():.3g}")
    return c, r, R


def ellipsoid_manifold(centre, radii, rotation, *, segments: int = 48) -> manifold3d.Manifold:
    """One ellipsoid as a closed manifold3d solid.

    centre (3,) [m], radii (3,) [m], rotation (3, 3) local-to-outer (columns = axes); numpy or
    torch, any float dtype. ``segments`` is manifold3d's ``circular_segments`` of the unit
    geodesic sphere (rounded up to a multiple of 4). All vertices lie on the ellipsoid.
    """
    c, r, R = _check(centre, radii, rotation, batched=False)
    if segments < 4:
        raise ValueError(f"segments must be at least 4, got {segments}")
    affine = np.hstack((R * r, c[:, None]))  # [R diag(r) | c], 3x4
    return manifold3d.Manifold.sphere(1.0, int(segments)).transform(affine)


def _check_pairs(hull_pairs, n: int) -> list[tuple[int, int]]:
    if hull_pairs is None:
        return []
    p = np.asarray(hull_pairs)
    if p.size == 0:
        return []
    if p.ndim != 2 or p.shape[1] != 2 or not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"hull_pairs must be a list of (i, j) int pairs, got shape {p.shape}")
    if p.min() < 0 or p.max() >= n:
        raise ValueError(f"hull_pairs indices must be in [0, {n}), got {p.min()}..{p.max()}")
    return [(int(i), int(j)) for i, j in p]


def _to_trimesh(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    # Where two input surfaces nearly touch, a union can leave closed slivers of ~1e-14 m^3 as
    # separate components (seen with marching cubes + hulls); they would become spurious bodies.
    pieces = solid.decompose()
    if len(pieces) > 1:
        keep = [p for p in pieces if abs(p.volume()) > _SLIVER * abs(solid.volume())]
        solid = manifold3d.Manifold.compose(keep)
    m = solid.to_mesh64()
    # process=False: merging by position would fuse the distinct but nearly coincident vertices
    # that a boolean can leave, and break the 2-manifold topology manifold3d guarantees.
    verts, faces = np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(verts, faces, process=False)


def _from_trimesh(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    solid = manifold3d.Manifold(
        manifold3d.Mesh64(
            np.ascontiguousarray(mesh.vertices, dtype=np.float64),
            np.ascontiguousarray(mesh.faces, dtype=np.uint32),
        )
    )
    if solid.status() != manifold3d.Error.NoError:
        raise RuntimeError(f"marching cubes mesh rejected by manifold3d: {solid.status()}")
    return solid


def _hulls(c, r, R, pairs, segments) -> list[manifold3d.Manifold]:
    def part(k):
        return ellipsoid_manifold(c[k], r[k], R[k], segments=segments)

    return [manifold3d.Manifold.batch_hull([part(i), part(j)]) for i, j in pairs]


def _marching_cubes(c, r, R, voxel) -> trimesh.Trimesh:
    # Axis-aligned half-extents of each ellipsoid: its support function along each world axis.
    half = np.sqrt(((R * r[:, None, :]) ** 2).sum(-1))
    lo, hi = c - half, c + half
    span = hi.max(0) - lo.min(0)

    def cells(v):
        return int(np.prod(np.ceil(span / v) + 1 + 2 * _PAD))

    if voxel is None:
        voxel = r.min() / 4.0
        while cells(voxel) > _DEFAULT_MAX_CELLS:
            voxel *= 1.05 * (cells(voxel) / _DEFAULT_MAX_CELLS) ** (1 / 3)
    elif not voxel > 0 or cells(voxel) > _HARD_MAX_CELLS:
        raise ValueError(f"voxel must be positive and give <= {_HARD_MAX_CELLS} cells, got {voxel}")
    origin = lo.min(0) - _PAD * voxel
    shape = (np.ceil(span / voxel) + 1 + 2 * _PAD).astype(int)
    axes = [origin[k] + voxel * np.arange(shape[k]) for k in range(3)]
    # Field in voxel units, clamped at +PAD: only values within a couple of voxels of a surface
    # matter to marching cubes, so each ellipsoid is evaluated on its own sub-box only.
    field = np.full(shape, float(_PAD), dtype=np.float32)
    for k in range(len(c)):
        i0 = np.clip(np.floor((lo[k] - origin) / voxel).astype(int) - _PAD, 0, shape)
        i1 = np.clip(np.ceil((hi[k] - origin) / voxel).astype(int) + _PAD + 1, 0, shape)
        box = tuple(slice(a, b) for a, b in zip(i0, i1, strict=True))
        d = [axes[a][box[a]] - c[k, a] for a in range(3)]
        q = 0.0
        for j in range(3):
            u = (R[k, 0, j] * d[0][:, None, None] + R[k, 1, j] * d[1][None, :, None]
                 + R[k, 2, j] * d[2][None, None, :]) / r[k, j]
            q = q + u * u
        # (sqrt(q) - 1) * min(r) has the same zero set as Eq. 1's q - 1 but is close to a signed
        # distance (it never overestimates it), so the linear interpolation of marching cubes
        # places vertices far more accurately than on the quadratic q - 1.
        field[box] = np.minimum(field[box], (np.sqrt(q) - 1.0) * (r[k].min() / voxel))
    # A sample on (or within float32 noise of) the level makes marching cubes put several
    # vertices on one grid node, which merge into zero-area triangles and edges shared by four
    # faces. Moving such samples 1e-3 voxel off the level (a negligible shift of the surface)
    # keeps the output a clean 2-manifold.
    if not field.min() < 0:
        raise ValueError(f"voxel {voxel:.3g} m is too coarse: no grid sample lies inside")
    near = np.abs(field) < _NUDGE
    field[near] = np.where(field[near] < 0, -_NUDGE, _NUDGE)
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(voxel,) * 3)
    mesh = trimesh.Trimesh(verts + origin, faces)
    if mesh.volume < 0:  # skimage's orientation depends on the sign convention of the field
        mesh.invert()
    return mesh


def ellipsoids_to_mesh(
    centres,
    radii,
    rotations,
    *,
    method: str = "manifold",
    segments: int = 48,
    hull_pairs: Sequence[tuple[int, int]] | None = None,
    voxel: float | None = None,
    mask=None,
) -> trimesh.Trimesh:
    """The surface of the union of ellipsoids, the zero set of ``M(x) = min_i E_i(x)`` (Eq. 3).

    centres (E, 3) [m], radii (E, 3) [m], rotations (E, 3, 3) local-to-outer; numpy or torch,
    any float dtype. Returns a watertight, outward-oriented mesh with vertices in the same
    frame [m], as float64.

    method: ``"manifold"`` (exact boolean union of tessellated ellipsoids with ``segments``
        circular segments each, see :func:`ellipsoid_manifold`) or ``"marching_cubes"``
        (isosurface of Eq. 3 on a grid of cubic ``voxel`` [m] cells; default ``min(r) / 4``,
        coarsened if the grid would exceed ~8M cells).
    hull_pairs: optional (i, j) index pairs into the E ellipsoids (before ``mask``). Each adds
        the convex hull of ellipsoids i and j to the union: the paper's optional "additional
        convex hull calculations will make its surface smoother", e.g. one pair per hand link
        to fill the creases at joints. Hulls are of the ``segments`` tessellations in both
        methods. A pair with a member removed by ``mask`` is skipped.
    mask: optional (E,) bool; only the selected ellipsoids are meshed.
    """
    if method not in ("manifold", "marching_cubes"):
        raise ValueError(f"method must be 'manifold' or 'marching_cubes', got {method!r}")
    c, r, R = _check(centres, radii, rotations, batched=True)
    n = len(c)
    pairs = _check_pairs(hull_pairs, n)
    keep = np.ones(n, dtype=bool)
    if mask is not None:
        m = mask.detach().cpu().numpy() if torch.is_tensor(mask) else np.asarray(mask)
        if m.shape != (n,) or m.dtype != np.bool_:
            raise ValueError(f"mask must be a ({n},) bool array, got {m.shape} {m.dtype}")
        keep = m
    if not keep.any():
        raise ValueError("mask selects no ellipsoid (or centres is empty)")
    index = np.cumsum(keep) - 1  # old index -> index among the kept ellipsoids
    pairs = [(int(index[i]), int(index[j])) for i, j in pairs if keep[i] and keep[j]]
    c, r, R = c[keep], r[keep], R[keep]
    hulls = _hulls(c, r, R, pairs, segments)
    if method == "manifold":
        parts = [ellipsoid_manifold(c[k], r[k], R[k], segments=segments) for k in range(len(c))]
        if not hulls:
            return _to_trimesh(manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add))
    else:
        mesh = _marching_cubes(c, r, R, voxel)
        if not hulls:
            return mesh
        parts = [_from_trimesh(mesh)]
    return _to_trimesh(manifold3d.Manifold.batch_boolean(parts + hulls, manifold3d.OpType.Add))
