"""Contact geometry between a hand and an object: max penetration and intersection volume.

The paper (Sec. 4, "Contact Quality") adopts Hasson et al.'s *max penetration* and *intersection
volume*, with the ellipsoid hand converted to its convex-hull-smoothed mesh. Both peer
definitions are kept by name so that numbers can be compared with published tables, next to an
exact volume (the peers' definitions and their flaws are summarised in the team's metrics notes):

- :func:`intersection_volume`: exact, the volume of the boolean intersection (manifold3d).
- :func:`intersection_volume_voxels`: Hasson's 5 mm surface-voxel count (biased, see there), or
  with ``fill=True`` CPF's "solid" count.
- :func:`max_penetration`: obman_train's depth of the deepest hand vertex below the object
  surface, or with ``method="cpf"`` the CPF / OakInk distance to the nearest object vertex.

Inputs and outputs are in metres; :class:`ContactGeometry` is the report edge (mm, cm3).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..hand.mesh import hand_mesh, object_mesh
from ..hand.model import EllipsoidState

__all__ = [
    "ContactGeometry",
    "contact_geometry",
    "intersection_volume",
    "intersection_volume_voxels",
    "max_penetration",
    "scene_contact_geometry",
]

HASSON_PITCH = 0.005  # [m] obman_train's voxel size


def _check_mesh(mesh, name: str, *, watertight: bool) -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{name} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ValueError(f"{name} is an empty mesh")
    # trimesh's contains() and manifold3d both need a closed surface; an open one would give
    # silently wrong inside tests rather than an error.
    if watertight and not mesh.is_watertight:
        raise ValueError(f"{name} mesh is not watertight")
    return mesh


def _to_manifold(mesh: trimesh.Trimesh, name: str) -> manifold3d.Manifold:
    solid = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint32),
    ))
    if solid.status() != manifold3d.Error.NoError:
        raise ValueError(f"{name} mesh is rejected by manifold3d: {solid.status()}")
    return solid


def intersection_volume(hand: trimesh.Trimesh, obj: trimesh.Trimesh) -> float:
    """Exact volume [m^3] of the overlap of two closed meshes (same frame, metres).

    The volume of the manifold3d boolean intersection ``hand ^ obj``: exact for the given
    tessellations (vertices are cast to float32, ~1e-8 m at hand scale). Raises ``ValueError``
    naming the mesh that is not a non-empty, watertight ``trimesh.Trimesh``.
    """
    a = _to_manifold(_check_mesh(hand, "hand", watertight=True), "hand")
    b = _to_manifold(_check_mesh(obj, "obj", watertight=True), "obj")
    return max(float((a ^ b).volume()), 0.0)


def intersection_volume_voxels(hand: trimesh.Trimesh, obj: trimesh.Trimesh, *,
                               pitch: float = HASSON_PITCH, fill: bool = False) -> float:
    """Voxel estimate [m^3] of the overlap: object voxels whose centres lie inside ``hand``.

    ``fill=False`` is Hasson et al.'s obman_train definition exactly: ``obj.voxelized(pitch)``,
    whose voxels are only those the object's SURFACE passes through, their centres tested with
    ``hand.contains``, the count times ``pitch**3``. It measures a shell of about one voxel's
    thickness, not a volume: the count is ~1.2-1.3 * A * pitch, A the area of object surface
    inside the hand, so it tends to 0 (not to the overlap) as the pitch shrinks, and whether it
    under- or over-counts depends on the contact. A sphere of radius 3 cm half inside the hand
    (true overlap 56.5 cm3) gives 34.1 cm3 at 5 mm and 7.5 cm3 at 1 mm; a 1 cm deep contact
    between the template palm and object (exact 19.1 cm3) gives 22.8 cm3 at 5 mm.
    ``fill=True`` fills the voxel grid first (CPF's "solid" count); it converges, overcounting
    by ~0.4 * A * pitch from surface voxels whose centres are outside the object: 58.9 cm3 for
    the sphere at 1 mm, 67.3 cm3 at 5 mm. Prefer :func:`intersection_volume`.

    hand: closed mesh [m]; obj: mesh [m] (closed if ``fill``); pitch [m].
    """
    _check_mesh(hand, "hand", watertight=True)
    _check_mesh(obj, "obj", watertight=fill)
    if not pitch > 0:
        raise ValueError(f"pitch must be positive, got {pitch}")
    grid = obj.voxelized(pitch)
    if fill:
        grid = grid.fill()
    return float(np.count_nonzero(hand.contains(grid.points))) * pitch**3


def max_penetration(hand: trimesh.Trimesh, obj: trimesh.Trimesh, *,
                    method: str = "surface") -> float:
    """Depth [m] of the deepest hand vertex inside ``obj``; 0 when no vertex is inside.

    ``method="surface"`` (obman_train): over the hand VERTICES inside the closed object, the
    largest distance to the object's surface (``trimesh.proximity.closest_point``). Only
    vertices are tested, so an object face pushed between hand vertices is missed; use a
    finely tessellated hand. ``method="cpf"`` (CPF / OakInk, peer-compatible): the distance to
    the nearest object VERTEX instead; it is never below the surface depth, and far above it on
    coarse objects (a vertex 10 mm under a box's face but 71 mm from its corners scores 71 mm).

    hand: mesh [m] (vertices only are used); obj: closed mesh [m], same frame.
    """
    if method not in ("surface", "cpf"):
        raise ValueError(f"method must be 'surface' or 'cpf', got {method!r}")
    _check_mesh(hand, "hand", watertight=False)
    _check_mesh(obj, "obj", watertight=True)
    verts = np.asarray(hand.vertices)[obj.contains(hand.vertices)]
    if len(verts) == 0:
        return 0.0
    if method == "surface":
        _, dist, _ = trimesh.proximity.closest_point(obj, verts)
    else:
        dist, _ = cKDTree(np.asarray(obj.vertices)).query(verts)
    return float(np.max(dist))


@dataclass(frozen=True)
class ContactGeometry:
    """The paper's contact-geometry metrics, in report units.

    max_penetration_mm: :func:`max_penetration` (obman_train's surface depth) [mm].
    intersection_volume_cm3: exact :func:`intersection_volume` [cm^3].
    intersection_volume_hasson_cm3: Hasson's 5 mm surface-voxel count [cm^3], for comparison
        with published tables only.
    """

    max_penetration_mm: float
    intersection_volume_cm3: float
    intersection_volume_hasson_cm3: float

    def as_dict(self) -> dict[str, float]:
        """The fields as a plain ``{name: value}`` dict."""
        return asdict(self)


def contact_geometry(hand: trimesh.Trimesh, obj: trimesh.Trimesh) -> ContactGeometry:
    """All three metrics for two closed meshes [m] in one frame, converted to mm and cm^3."""
    _check_mesh(hand, "hand", watertight=True)
    _check_mesh(obj, "obj", watertight=True)
    return ContactGeometry(
        max_penetration_mm=max_penetration(hand, obj) * 1e3,
        intersection_volume_cm3=intersection_volume(hand, obj) * 1e6,
        intersection_volume_hasson_cm3=intersection_volume_voxels(hand, obj) * 1e6,
    )


def scene_contact_geometry(state: EllipsoidState, index: int = 0, *, smooth: bool = True,
                           segments: int = 48) -> ContactGeometry:
    """:func:`contact_geometry` of sample ``index`` of an ellipsoid scene.

    state: an :class:`EllipsoidState` (centres (B, 17, 3) [m], ...; 0 the object, 1..16 the
    hand). As in the paper ("the ellipsoid hand is converted to the convex-hull mesh when
    computing these intersection metrics"), the hand is the union of its 16 ellipsoids with the
    convex hulls of consecutive finger segments (``smooth=True``, see
    :func:`hoe_train.hand.mesh.hand_mesh`); the object is its ellipsoid's mesh. Both are
    tessellated with ``segments`` circular segments, in the state's frame.
    """
    hand = hand_mesh(state, index, smooth=smooth, segments=segments)
    return contact_geometry(hand, object_mesh(state, index, segments=segments))
