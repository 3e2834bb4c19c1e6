"""Contact geometry between a hand and an object: max penetration and intersection volume.

The paper (Sec. 4, "Contact Quality") adopts Hasson et al.'s *max penetration* and *intersection
volume*, with the ellipsoid hand converted to its convex-hull-smoothed mesh. Both peer
definitions are kept by name so that numbers can be compared with published tables, next to an
exact volume (the peers' definitions and their flaws are summarised in the team's metrics notes):

- :func:`intersection_volume`: exact, the volume of the boolean intersection (manifold3d).
- :func:`intersection_volume_voxels`: Hasson's 5 mm surface-voxel count (biased, see there), or
  with ``fill=True`` CPF's "solid" count.
- :func:`max_penetration`: the depth below the object's surface of the hand's deepest point
  (exact to 1 um); with ``method="vertices"`` obman_train's (hand vertices only), with
  ``method="cpf"`` the CPF / OakInk distance to the nearest object vertex.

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


PENETRATION_TOL = 1e-6  # [m] max_penetration's accuracy
ENCLOSED_TOL = 1e-4  # [m] the smallest enclosed core that a non-convex object's search finds
_MAX_LIVE = 2_000_000  # triangles or cells alive in one refinement round, a memory guard
PENETRATION_METHODS = ("solid", "faces", "vertices", "cpf")


def max_penetration(hand: trimesh.Trimesh, obj: trimesh.Trimesh, *, method: str = "solid",
                    tol: float = PENETRATION_TOL, enclosed_tol: float = ENCLOSED_TOL) -> float:
    """Depth [m] of the deepest point of ``hand`` inside ``obj``: the largest distance to the
    object's surface of a point inside both; 0 when they do not overlap.

    ``method="solid"`` (default): over every point of the hand's solid. The deepest point lies
    on the hand's surface unless the hand encloses a locally deepest point of the object (an
    object, or a thick part of it, wholly inside a finger or the hull of a crease); only then
    is it inside. The result is a depth that some point has, at most ``tol`` [m] below the
    true maximum, except that for a non-convex object an enclosed core reaching less than
    ``enclosed_tol`` [m] deeper than the hand's surface may be missed (see
    :func:`_deepest_enclosed_point`). It grows with the hand: a hand mesh containing another
    scores at least as much; it is at most the object's inner radius, reached once the hand
    holds the object's middle.
    ``method="faces"``: over the hand's surface only (vertices, edges and faces), to ``tol``;
    0 for an object wholly inside the hand. Both meshes must be closed for these two.
    ``method="vertices"`` (obman_train, peer-compatible): over the hand's VERTICES only; it
    misses an object edge or corner pushed into a hand face between vertices.
    ``method="cpf"`` (CPF / OakInk, peer-compatible): over the hand vertices inside, the
    distance to the nearest object VERTEX; never below the vertex depth, and far above it on
    coarse objects (a vertex 10 mm under a box's face but 71 mm from its corners scores 71 mm).

    hand, obj: meshes [m], same frame.
    """
    if method not in PENETRATION_METHODS:
        raise ValueError(f"method must be one of {PENETRATION_METHODS}, got {method!r}")
    for name, value in (("tol", tol), ("enclosed_tol", enclosed_tol)):
        if not value > 0:
            raise ValueError(f"{name} must be positive, got {value}")
    _check_mesh(hand, "hand", watertight=method in ("solid", "faces"))
    _check_mesh(obj, "obj", watertight=True)
    if method in ("solid", "faces"):
        verts, faces, box = _hand_faces_inside(hand, obj)
        depth = _deepest_surface_point(obj, verts, faces, tol) if len(faces) else 0.0
        if method == "solid" and box is not None:
            if obj.is_convex:
                depth = max(depth, _deepest_convex_point(hand, obj))
            else:
                depth = _deepest_enclosed_point(hand, obj, box, depth, tol, enclosed_tol)
        return depth
    verts = np.asarray(hand.vertices)[obj.contains(hand.vertices)]
    if len(verts) == 0:
        return 0.0
    if method == "vertices":
        _, dist, _ = trimesh.proximity.closest_point(obj, verts)
    else:
        dist, _ = cKDTree(np.asarray(obj.vertices)).query(verts)
    return float(np.max(dist))


def _deepest_convex_point(hand: trimesh.Trimesh, obj: trimesh.Trimesh) -> float:
    """The depth [m] of the convex ``obj``'s deepest point (the centre of its largest inner
    ball, a linear programme over its face planes) if ``hand`` contains it, else 0.

    Inside a convex solid the depth is the smallest distance to a face plane, a concave
    function; the set of its maximisers is convex, so if the hand holds a part of it and not
    all, the hand's surface crosses it and the surface term is already that deep.
    """
    from scipy.optimize import linprog

    normals = np.asarray(obj.face_normals)
    keep = np.asarray(obj.area_faces) > 0
    normals = normals[keep]
    origin = np.asarray(obj.vertices).mean(0)
    scale = 1e3  # solve in mm about the centroid, well inside HiGHS's tolerances
    offsets = np.einsum("ij,ij->i", normals, (obj.triangles[keep, 0] - origin) * scale)
    # maximise t subject to n_j . x + t <= b_j
    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.c_[normals, np.ones(len(normals))],
                  b_ub=offsets, bounds=[(None, None)] * 4, method="highs")
    if res.status != 0:
        raise RuntimeError(f"max_penetration: the inner-ball programme of obj failed "
                           f"({res.message})")
    centre = res.x[:3] / scale + origin
    if not hand.contains(centre[None])[0]:
        return 0.0
    _, dist, _ = trimesh.proximity.closest_point(obj, centre[None])
    return float(dist[0])


def _deepest_enclosed_point(hand: trimesh.Trimesh, obj: trimesh.Trimesh, box: np.ndarray,
                            surface: float, tol: float, enclosed_tol: float) -> float:
    """max(surface, depth of the deepest point inside both meshes) for a non-convex ``obj``,
    by branch and bound over cubes covering ``box`` ((2, 3) [m], the overlap's bounds).

    ``surface`` is the deepest depth on the hand's surface. A point x inside the hand deeper
    than that lies in a connected region of points deeper than ``surface`` that the hand's
    surface does not cross, so it is at least depth(x) - surface inside the hand. A cube of
    centre c and half-diagonal r is dropped when its points cannot beat the target
    t = max(best + tol, surface + enclosed_tol): when s_O(c) + r <= t or s_H(c) + r <=
    t - surface (s_O, s_H: signed distances, positive inside, 1-Lipschitz); otherwise split in
    eight. Centres inside both raise ``best``.
    """
    size = float(np.max(box[1] - box[0]))
    half = size / 4.0  # 4 cubes across the longest side
    n = np.maximum(np.ceil((box[1] - box[0]) / (2 * half)), 1).astype(int)
    axes = [box[0, k] + half * (2 * np.arange(n[k]) + 1) for k in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    best = surface
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * 0.5
    while len(centres):
        r = half * np.sqrt(3.0)
        s_o = trimesh.proximity.signed_distance(obj, centres)
        # the hand's distance only where the object's leaves the cube a chance
        keep = s_o + r > max(best + tol, surface + enclosed_tol)
        centres, s_o = centres[keep], s_o[keep]
        if not len(centres):
            break
        s_h = trimesh.proximity.signed_distance(hand, centres)
        inside = (s_o >= 0) & (s_h >= 0)
        if inside.any():
            best = max(best, float(s_o[inside].max()))
        target = max(best + tol, surface + enclosed_tol)
        live = (s_o + r > target) & (s_h + r > target - surface)
        if not live.any():
            break
        if 8 * live.sum() > _MAX_LIVE:
            raise RuntimeError(f"max_penetration: over {_MAX_LIVE} cells to refine at "
                               f"enclosed_tol={enclosed_tol} m; use a larger enclosed_tol")
        centres = (centres[live][:, None] + corners * half).reshape(-1, 3)
        half /= 2.0
    return best


def _hand_faces_inside(hand: trimesh.Trimesh, obj: trimesh.Trimesh):
    """The part of ``hand``'s surface inside ``obj``, as vertices (m, 3) [m] and triangles
    (n, 3): the faces of the boolean intersection (manifold3d) that come from the hand, each a
    piece of a hand face, with its vertices inside the object or on its surface; and the
    intersection's bounds ((2, 3) [m], None when they do not overlap)."""
    a = _to_manifold(hand, "hand").as_original()
    b = _to_manifold(obj, "obj")
    both = a ^ b
    mesh = both.to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3)
    ids, starts = np.asarray(mesh.run_original_id), np.asarray(mesh.run_index) // 3
    mine = np.zeros(len(faces), dtype=bool)
    for k in np.flatnonzero(ids == a.original_id()):
        mine[starts[k]:starts[k + 1]] = True
    faces = faces[mine]
    used, faces = np.unique(faces, return_inverse=True)
    box = None if both.is_empty() else np.reshape(both.bounding_box(), (2, 3)).astype(np.float64)
    return verts[used], faces.reshape(-1, 3), box


def _covering_radius(tris: np.ndarray) -> np.ndarray:
    """(n,) the largest distance from a point of each triangle (n, 3, 3) to its nearest
    vertex: the circumradius of an acute triangle, else half the longest edge."""
    e = np.linalg.norm(tris[:, [1, 2, 0]] - tris[:, [2, 0, 1]], axis=2)  # opposite each vertex
    e2 = np.sort(e**2, axis=1)
    area2 = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    acute = e2[:, 2] < e2[:, 0] + e2[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = e.prod(1) / (2.0 * area2)  # abc / (4 * area), area2 = 2 * area
    return np.where(acute & (area2 > 0), circum, 0.5 * np.sqrt(e2[:, 2]))


_PAIRS = ((0, 1), (0, 2), (1, 2))
_EDGES = ((0, 1), (1, 2), (2, 0))


def _max_of_min_affine(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """max over the simplex of min_j A[:, j] . lam, for A (n, 3, 3) (3 affine functions of the
    barycentric coordinates lam of a triangle): (n,) the maxima and (n, 3) a maximiser each.

    The minimum of affine functions is concave and piecewise affine, so its maximum over the
    triangle is at a vertex of its pieces: a corner, a point of an edge where two functions
    are equal, or the interior point where all three are.
    """
    n = len(A)
    cands = [np.broadcast_to(np.eye(3), (n, 3, 3))]
    for j, k in _PAIRS:
        delta = A[:, j] - A[:, k]  # (n, 3): f_j - f_k at the corners
        for a, b in _EDGES:
            da, db = delta[:, a], delta[:, b]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(da * db <= 0, da / (da - db), np.nan)
            lam = np.zeros((n, 3))
            lam[:, a], lam[:, b] = 1 - t, t
            cands.append(lam[:, None])
    M = np.stack((A[:, 0] - A[:, 1], A[:, 0] - A[:, 2], np.ones((n, 3))), axis=1)
    rhs = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    ok = np.abs(np.linalg.det(M)) > 1e-300
    lam = np.full((n, 3), np.nan)
    if ok.any():
        lam[ok] = np.linalg.solve(M[ok], rhs[ok][..., None])[..., 0]
    lam[(lam < 0).any(1)] = np.nan
    cands.append(lam[:, None])
    lam = np.concatenate(cands, axis=1)  # (n, c, 3)
    value = np.einsum("njk,nck->ncj", A, lam).min(axis=2)
    value = np.where(np.isnan(value), -np.inf, value)
    arg = value.argmax(1)
    return value[np.arange(n), arg], lam[np.arange(n), arg]


def _deepest_surface_point(obj: trimesh.Trimesh, verts: np.ndarray, faces: np.ndarray,
                           tol: float) -> float:
    """max over the triangles ``verts[faces]`` (verts (m, 3) [m], faces (n, 3)), all inside
    ``obj``, of the distance d to ``obj``'s surface, to within ``tol``, by branch and bound.

    d is the minimum over object triangles j of the distance g_j to triangle j, and its
    maximum over a hand triangle T can lie inside T (an object corner pushed into the face).
    On T, with vertices v_i and barycentric coordinates lam, it is bounded by (1)
    max_i d(v_i) + r(T), r the covering radius of T (d is 1-Lipschitz), and (2) the maximum
    over lam of min_j sum_i lam_i g_j(v_i) (d <= g_j, and g_j is convex), taking for j the
    object triangles nearest to T's vertices; (2) is exact where those g_j are affine on T,
    and its maximiser is evaluated. A triangle whose bound exceeds the best depth found by more
    than ``tol`` is split in four at its edge midpoints; r halves at each split, so this ends,
    and the best depth found is a true depth within ``tol`` of the maximum.
    """
    def depth(points):
        _, dist, tri = trimesh.proximity.closest_point(obj, points.reshape(-1, 3))
        return dist.reshape(points.shape[:-1]), tri.reshape(points.shape[:-1])

    triangles = obj.triangles.view(np.ndarray)
    d, near = depth(verts)
    tris, d, near = verts[faces], d[faces], near[faces]
    best = float(d.max())
    while len(tris):
        n = len(tris)
        lipschitz = d.max(1) + _covering_radius(tris)
        # A[t, j, i]: distance from vertex i of triangle t to the object triangle nearest to
        # its vertex j
        pts = np.broadcast_to(tris[:, None, :, :], (n, 3, 3, 3))
        cand = triangles[np.broadcast_to(near[:, :, None], (n, 3, 3))]
        close = trimesh.triangles.closest_point(cand.reshape(-1, 3, 3), pts.reshape(-1, 3))
        A = np.linalg.norm(close - pts.reshape(-1, 3), axis=1).reshape(n, 3, 3)
        affine, lam = _max_of_min_affine(A)
        bound = np.minimum(lipschitz, affine)
        live = bound > best + tol
        if not live.any():
            break
        tris, d, near, bound, lam = tris[live], d[live], near[live], bound[live], lam[live]
        top, _ = depth(np.einsum("ni,nik->nk", lam, tris))
        best = max(best, float(top.max()))
        live = bound > best + tol
        tris, d, near = tris[live], d[live], near[live]
        if 4 * len(tris) > _MAX_LIVE:
            raise RuntimeError(f"max_penetration: over {_MAX_LIVE} triangles to refine at "
                               f"tol={tol} m; use a larger tol")
        if not len(tris):
            break
        mid = 0.5 * (tris[:, [0, 1, 2]] + tris[:, [1, 2, 0]])  # m01, m12, m20
        dm, nm = depth(mid)
        best = max(best, float(dm.max()))
        # children: (v0, m01, m20), (m01, v1, m12), (m20, m12, v2), (m01, m12, m20)
        pick = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])
        allv = np.concatenate((tris, mid), axis=1)
        alld, alln = np.concatenate((d, dm), axis=1), np.concatenate((near, nm), axis=1)
        tris = allv[:, pick].reshape(-1, 3, 3)
        d, near = alld[:, pick].reshape(-1, 3), alln[:, pick].reshape(-1, 3)
    return best


@dataclass(frozen=True)
class ContactGeometry:
    """The paper's contact-geometry metrics, in report units.

    max_penetration_mm: :func:`max_penetration`, the depth of the hand's deepest point inside
        the object [mm].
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
