"""Collision shapes of an object mesh: its convex hull, or a convex decomposition when concave.

MuJoCo (C and mujoco-warp alike) collides every mesh geom as its convex hull, so a mug, a bowl
or a pan held by its handle would be a solid lump: the hand could never reach into it, and the
stability cost would reward grasps that hold the hull. Paper Sec. 3.2 collides with the object's
mesh; a concave one therefore becomes several convex parts, each its own geom of the one object
body (mass and inertia stay those of the solid mesh: see ``scene.object_from_mesh``).

``collision_parts(mesh, mode)``:

- ``"hull"``: the mesh's vertices (the engine takes their hull), whatever the shape.
- ``"decompose"``: an approximate convex decomposition by V-HACD (``vhacdx`` through
  ``trimesh.Trimesh.convex_decomposition``; a library, not written here), at most ``max_parts``
  parts. Parts with no volume (fewer than 4 points off a plane) are dropped.
- ``"auto"`` (the default): the hull where the mesh is convex to within ``tol`` (its hull's
  volume exceeds its own by less than that share: procedural primitives, boxes, most YCB
  packaging), else the decomposition.

Decompositions take seconds (about 4-12 s for a 3k-face cup on a 2-core CPU, depending on the
resolution), so they are cached in memory per mesh (its vertex and face bytes) and settings; a
process refining many scenes of one object decomposes it once.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

__all__ = ["MODES", "OBJECT_MODES", "COLLISION", "CONCAVITY_TOL", "concavity", "collision_parts"]

MODES = ("auto", "hull", "decompose")
# The object modes of hoe-refine and the evaluation (``--object``, ``refine.object``): the
# collision argument of object_from_mesh for an object with a mesh, or its ellipsoid.
COLLISION = {"mesh": "auto", "hull": "hull", "decompose": "decompose"}
OBJECT_MODES = (*COLLISION, "ellipsoid")
# Hull volume above the mesh's by more than this share: concave (a 64-segment cylinder's mesh is
# its own hull, 0; a mug is about 0.6).
CONCAVITY_TOL = 0.03
_MIN_PART_VOLUME = 1e-12  # [m^3] (a 0.1 mm cube): smaller parts are slivers V-HACD left
_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 64


def concavity(mesh) -> float:
    """``1 - volume / hull volume`` of a watertight trimesh.Trimesh: 0 for a convex solid."""
    hull = float(mesh.convex_hull.volume)
    return 0.0 if hull <= 0 else max(0.0, 1.0 - float(mesh.volume) / hull)


def _key(mesh, *extra) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(repr(extra).encode())
    return h.hexdigest()


def collision_parts(mesh, mode: str = "auto", *, max_parts: int = 16,
                    resolution: int = 100_000, tol: float = CONCAVITY_TOL,
                    name: str = "object") -> tuple[np.ndarray, ...]:
    """The convex parts, (V_i, 3) float64 vertex arrays [m] in the mesh's frame, that the
    engine should collide with (see the module docstring for ``mode``). ``mesh``: a watertight
    trimesh.Trimesh; ``max_parts`` >= 1 and ``resolution`` (V-HACD's voxel count) bound the
    decomposition; ``name`` names the object in errors."""
    where = f"object {name!r}"
    if mode not in MODES:
        raise ValueError(f"{where}: collision must be one of {', '.join(MODES)}, got {mode!r}")
    if int(max_parts) < 1 or int(resolution) < 10_000:
        raise ValueError(f"{where}: max_parts must be >= 1 and resolution >= 10000, got "
                         f"{max_parts!r} and {resolution!r}")
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if mode == "hull" or (mode == "auto" and concavity(mesh) <= tol):
        return (verts,)
    key = _key(mesh, int(max_parts), int(resolution))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    try:
        pieces = mesh.convex_decomposition(maxConvexHulls=int(max_parts),
                                           resolution=int(resolution))
    except ImportError as e:  # vhacdx is a dependency; this names it if an install lacks it
        raise RuntimeError(f"{where}: the convex decomposition of a concave mesh needs the "
                           "vhacdx package (pip install vhacdx), or collision='hull'") from e
    pieces = pieces if isinstance(pieces, list) else [pieces]
    parts = tuple(np.asarray(p.vertices, dtype=np.float64) for p in pieces
                  if len(p.vertices) >= 4 and float(p.convex_hull.volume) > _MIN_PART_VOLUME)
    if not parts:
        raise ValueError(f"{where}: V-HACD returned no convex part with volume for a mesh of "
                         f"{len(mesh.faces)} faces; use collision='hull'")
    _CACHE[key] = parts
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return parts
