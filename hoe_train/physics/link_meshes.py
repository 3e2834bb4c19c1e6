"""Mesh segments as the hand links' collision shapes: the paper's "w/o Ellipsoids" ablation.

Paper Table 3, row "w/o Ellipsoids", and Sec. 4.4 "Hand Model": the hand of the physics scene
collides with mesh segments instead of its 16 ellipsoids. Here each link's collision geom becomes
a MuJoCo mesh geom whose vertices are the hand-surface points that belong to that link, in the
link body's frame; MuJoCo (and mujoco-warp, which compiles the same model) collides with the
convex hull of each such mesh. Mass and inertia of every link stay those of its ellipsoid: the
ablation changes the collision shape only.

Where the segments come from:

- given: 16 point sets (V_i, 3) [m] in the scene frame at the scene's initial pose (vartheta,
  translation), e.g. a MANO mesh's vertices split by the argmax of their skinning weights
  (:func:`hoe_train.mano.to_ellipsoids.segment_labels`);
- by default (:func:`default_link_points`): the ellipsoid hand's own surface mesh
  :func:`hoe_train.hand.mesh.hand_mesh` with ``smooth=True`` (the union of the 16 link
  ellipsoids plus the convex hulls of consecutive finger segments: the mesh the intersection
  metrics use), posed at the scene's initial pose and subdivided to edges of at most 2 mm, each
  vertex x assigned to the link k of smallest scaled ellipsoid distance
  ``||R_k^T (x - c_k) / r_k||`` (1 on ellipsoid k's surface, below 1 inside it;
  :func:`assign_to_links`). A vertex of the union lies on the ellipsoid that contributes it, so
  it goes to that link; the crease fill between two finger segments is split between them at
  about its middle. The corners of every face that touches a segment join it (neighbouring
  hulls overlap by one strip of faces instead of leaving a gap), and each segment is reduced to
  its convex-hull vertices. These hulls are fatter than the ellipsoids near the finger joints
  (1.3 to 2 times a finger ellipsoid's volume): the crease fill is part of the smoothed mesh.

Degenerate segments: a link needs at least 4 points that span a volume (RMS spread along their
thinnest principal axis at least ``MIN_THICKNESS``), or MuJoCo cannot build a hull. Given
segments that fail this raise ValueError naming the link. In the default segmentation a link
whose surface share fails it (a link buried inside its neighbours) falls back to points of its
own ellipsoid surface (:func:`ellipsoid_points`), so the default always succeeds.

Frames: the scene frame of ``scene.py`` (camera axes, palm centre at the origin, metres). A link
body's frame is the one of :mod:`hoe_train.hand.tree` (and of the MJCF body): the palm at the
root pose ``R = rest_0 @ R_xyz(vartheta[:3])``, origin ``translation``; a child at
``R_parent @ joint_rotation @ prod_hinges R_axis(q)``, origin ``p_parent + R_parent @ joint_xyz``
(:func:`link_frames`, the kinematics MuJoCo applies to the MJCF of ``mjcf.py``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..hand.dof import ROOT_ORDER
from ..hand.topology import LINK_NAMES, N_LINKS
from .config import LINK_MODES

if TYPE_CHECKING:
    from ..hand.tree import HandTree
    from .scene import Scene

__all__ = ["LINK_MODES", "MIN_THICKNESS", "DEFAULT_MAX_EDGE", "link_frames", "hand_keypoints",
           "link_ellipsoids", "assign_to_links", "default_link_points", "ellipsoid_points",
           "to_link_frames", "check_link_vertices", "with_link_meshes"]

MIN_THICKNESS = 1e-5  # m: RMS spread of a segment along its thinnest principal axis
_FALLBACK_POINTS = 200  # ellipsoid surface points of a degenerate default segment
DEFAULT_MAX_EDGE = 2e-3  # m: the default segmentation's longest mesh edge


def link_frames(tree: HandTree, vartheta, translation) -> tuple[np.ndarray, np.ndarray]:
    """Scene-frame poses of the 16 link bodies at one pose or a batch of poses.

    tree: the hand; vartheta (..., 3 + dof) [rad] (root XYZ Euler, then the hinges of
    :func:`~hoe_train.hand.dof.hinges` in order, as qpos[:dof] of the MJCF); translation (..., 3)
    [m], the same leading shape. Returns rotations (..., 16, 3, 3) link-to-scene and origins
    (..., 16, 3) [m], MANO link order: the body frames MuJoCo computes for the MJCF of
    ``mjcf.py`` (``xmat``, ``xpos``).
    """
    vartheta = np.asarray(vartheta, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    lead = vartheta.shape[:-1]
    if vartheta.shape[-1:] != (3 + tree.dof,) or translation.shape != (*lead, 3):
        raise ValueError(f"link_frames: vartheta must be (..., {3 + tree.dof}) and translation "
                         f"the same (..., 3), got {vartheta.shape} and {translation.shape}")
    q = vartheta.reshape(-1, 3 + tree.dof)
    # Rotations are built by turning columns (R @ R_axis(q) mixes two of R's columns), which
    # is elementwise over the batch: the sampler scores thousands of poses per iteration.
    root = np.broadcast_to(tree.links[0].joint_rotation, (len(q), 3, 3)).copy()
    for n, axis in enumerate("xyz".index(a) for a in ROOT_ORDER):
        _turn(root, axis, q[:, n])
    rots = [root]
    origins = [translation.reshape(-1, 3)]
    col = 3  # the hinges in link order, as MuJoCo numbers the joints
    for link in tree.links[1:]:
        r_parent, p_parent = rots[link.parent], origins[link.parent]
        rot = r_parent @ link.joint_rotation
        for h in link.hinges:
            _turn(rot, h.axis, q[:, col])
            col += 1
        rots.append(rot)
        origins.append(p_parent + r_parent @ link.joint_xyz)
    return (np.stack(rots, 1).reshape(*lead, N_LINKS, 3, 3),
            np.stack(origins, 1).reshape(*lead, N_LINKS, 3))


def _turn(rot: np.ndarray, axis: int, angle: np.ndarray) -> None:
    """rot (W, 3, 3) <- rot @ R_axis(angle) in place, angle (W,) [rad] about the local axis."""
    i, j = (axis + 1) % 3, (axis + 2) % 3
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    ci, cj = rot[:, :, i].copy(), rot[:, :, j]
    rot[:, :, i] = ci * c + cj * s
    rot[:, :, j] = cj * c - ci * s


def hand_keypoints(tree: HandTree, vartheta, translation) -> np.ndarray:
    """The hand's 21 keypoints [m] in the scene frame at one pose or a batch, in the MANO+tips
    order: the wrist, the 15 finger joints (the origins of links 1-15) and the 5 fingertips
    (``tree.tips``: thumb, index, middle, ring, pinky). vartheta (..., 3 + dof) [rad],
    translation (..., 3) [m] -> (..., 21, 3). They stand for the 21 joints of MPJPE: how far a
    pose moves the hand."""
    rots, origins = link_frames(tree, vartheta, translation)
    wrist = origins[..., 0, :] + rots[..., 0, :, :] @ tree.wrist
    tips = [origins[..., k, :] + rots[..., k, :, :] @ point for k, point in tree.tips]
    return np.concatenate((wrist[..., None, :], origins[..., 1:, :],
                           np.stack(tips, -2)), -2)


def link_ellipsoids(tree: HandTree, vartheta, translation
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 16 link ellipsoids at one pose: centres (16, 3) [m], radii (16, 3) [m] and
    rotations (16, 3, 3) local-to-scene (the link frames' axes are the ellipsoids' axes)."""
    rots, origins = link_frames(tree, vartheta, translation)
    offsets = np.stack([lk.ellipsoid_offset for lk in tree.links])
    centres = origins + np.einsum("kij,kj->ki", rots, offsets)
    return centres, np.stack([lk.radii for lk in tree.links]), rots


def assign_to_links(points, centres, radii, rotations) -> np.ndarray:
    """Label (P,) int of each point (P, 3) [m]: the link k of smallest scaled ellipsoid
    distance ``||R_k^T (x - c_k) / r_k||`` to ellipsoids centres (K, 3), radii (K, 3),
    rotations (K, 3, 3) local-to-outer, all in one frame."""
    x = np.asarray(points, dtype=np.float64)
    local = np.einsum("kji,pkj->pki", rotations, x[:, None] - centres[None]) / radii[None]
    return np.linalg.norm(local, axis=-1).argmin(1)


def ellipsoid_points(tree: HandTree, link: int, n: int = _FALLBACK_POINTS) -> np.ndarray:
    """(n, 3) [m] points on link ``link``'s ellipsoid surface, in the link's frame."""
    from ..geometry.sphere import sphere_directions

    lk = tree.links[link]
    d = sphere_directions(n, dtype=torch.float64).numpy()
    return lk.ellipsoid_offset + lk.radii * d


def _thickness(points: np.ndarray) -> float:
    """RMS spread [m] of points (V, 3) along their thinnest principal axis."""
    centred = points - points.mean(0)
    return float(np.linalg.svd(centred, compute_uv=False)[-1] / np.sqrt(len(points)))


def _segment_problem(points: np.ndarray) -> str | None:
    if len(points) < 4:
        return f"has {len(points)} points, needs at least 4 that span a volume"
    thick = _thickness(points)
    if thick < MIN_THICKNESS:
        return (f"is flat: its {len(points)} points spread {thick:.3g} m along their thinnest "
                f"principal axis (RMS), at least {MIN_THICKNESS:g} m needed for a convex hull")
    return None


def check_link_vertices(vertices, where: str = "link_vertices") -> tuple[np.ndarray, ...]:
    """Validate 16 per-link point sets: a sequence of 16 (V_i, 3) finite float arrays [m]
    (or one (16, V, 3) array), each with at least 4 points spanning a volume. Returns them as
    a tuple of float64 arrays. Raises ValueError naming the link (index and name) and what was
    expected."""
    if isinstance(vertices, np.ndarray) and vertices.ndim == 3:  # equal-sized segments
        vertices = list(vertices)
    if isinstance(vertices, (np.ndarray, str)) or not isinstance(vertices, Sequence):
        raise ValueError(f"{where}: expected a sequence of {N_LINKS} (V_i, 3) point arrays, one "
                         f"per hand link, got {type(vertices).__name__}")
    if len(vertices) != N_LINKS:
        raise ValueError(f"{where}: expected {N_LINKS} segments, one per hand link (MANO "
                         f"order: {', '.join(LINK_NAMES)}), got {len(vertices)}")
    out = []
    for k, pts in enumerate(vertices):
        name = f"{where}: link {k} ({LINK_NAMES[k]})"
        try:
            arr = np.asarray(pts, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}: expected a (V, 3) numeric array [m]: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"{name}: expected a (V, 3) point array [m], got shape {arr.shape}")
        if not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).any(1).sum())
            raise ValueError(f"{name}: expected finite points, {bad} of {len(arr)} contain NaN "
                             "or inf")
        problem = _segment_problem(arr)
        if problem:
            raise ValueError(f"{name}: the segment {problem}")
        out.append(arr)
    return tuple(out)


def to_link_frames(tree: HandTree, vartheta, translation, points) -> tuple[np.ndarray, ...]:
    """Scene-frame segments -> link-frame vertices.

    points: 16 (V_i, 3) [m] in the scene frame with the hand at pose vartheta (3 + dof,)
    [rad], translation (3,) [m]. Returns 16 (V_i, 3) [m] arrays, each in its link body's frame
    (``R_k^T (x - p_k)``, :func:`link_frames`). Raises ValueError for a wrong count, shape,
    NaN or a degenerate segment (naming the link).
    """
    pts = check_link_vertices(points, "link_points")
    rots, origins = link_frames(tree, vartheta, translation)
    return tuple((p - origins[k]) @ rots[k] for k, p in enumerate(pts))


def _split_mesh(verts: np.ndarray, faces: np.ndarray, labels: np.ndarray
                ) -> list[np.ndarray]:
    """Vertex ids of each link's segment: its own vertices plus every corner of a face that
    touches it, so that neighbouring segments share the strip of faces across their boundary
    (their hulls then meet without a gap)."""
    member = np.zeros((len(verts), N_LINKS), dtype=bool)
    member[np.arange(len(verts)), labels] = True
    touches = member[faces].any(1)  # (F, 16): the links among each face's corners
    return [np.union1d(np.flatnonzero(labels == k), faces[touches[:, k]].ravel())
            for k in range(N_LINKS)]


def _extreme_points(points: np.ndarray) -> np.ndarray:
    """The vertices of the points' convex hull (what MuJoCo collides with anyway)."""
    from scipy.spatial import ConvexHull

    return points[np.sort(ConvexHull(points).vertices)]


def default_link_points(tree: HandTree, vartheta, translation, *, segments: int = 48,
                        max_edge: float = DEFAULT_MAX_EDGE) -> tuple[np.ndarray, ...]:
    """The default segments: the smoothed ellipsoid-hand mesh at the pose, split by link.

    Builds :func:`~hoe_train.hand.mesh.hand_mesh` (``smooth=True``, ``segments`` circular
    segments per ellipsoid) of the 16 link ellipsoids at vartheta (3 + dof,) [rad] and
    translation (3,) [m] (:func:`link_ellipsoids`), subdivides it until no edge is longer than
    ``max_edge`` [m], assigns each vertex by :func:`assign_to_links`, adds to each segment the
    corners of the faces that touch it, and returns each segment's convex-hull vertices: 16
    (V_i, 3) [m] point sets in the scene frame. A degenerate segment (see the module
    docstring) is replaced by its ellipsoid's surface points.

    Why subdivide: the smoothing hulls of consecutive finger segments are long triangles
    between the two ellipsoids' silhouettes with no vertex in between, and they swallow the
    ellipsoid vertices near the joint. Split by vertex, each finger segment would keep only a
    band of its ellipsoid, and the hulls would leave gaps of up to 15 mm at the joints (the
    distal segment of a straight finger kept 6 % of its ellipsoid's volume). Subdivided, the
    crease surface is split between the two links at about its middle.
    """
    import trimesh

    from ..hand.mesh import hand_mesh
    from ..hand.model import EllipsoidState

    if not (np.isfinite(max_edge) and max_edge > 0):
        raise ValueError(f"default_link_points: max_edge must be a positive length [m], got "
                         f"{max_edge!r}")
    centres, radii, rots = link_ellipsoids(tree, vartheta, translation)
    # hand_mesh reads the 16 hand rows 1..16 of a 17-row state; row 0 (the object) is unused.
    state = EllipsoidState(*(torch.as_tensor(np.concatenate((a[:1], a)))[None]
                             for a in (centres, radii, rots)),
                           joints=torch.zeros(1, 21, 3, dtype=torch.float64))
    mesh = hand_mesh(state, 0, smooth=True, segments=segments)
    verts, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces,
                                                    max_edge=max_edge, max_iter=20)
    verts = np.asarray(verts, dtype=np.float64)
    labels = assign_to_links(verts, centres, radii, rots)
    out = []
    frames = None
    for k, ids in enumerate(_split_mesh(verts, np.asarray(faces), labels)):
        seg = verts[ids]
        if _segment_problem(seg) is None:
            seg = _extreme_points(seg)
        else:
            if frames is None:
                frames = link_frames(tree, vartheta, translation)
            seg = frames[1][k] + ellipsoid_points(tree, k) @ frames[0][k].T
        out.append(seg)
    return tuple(out)


def with_link_meshes(scene: Scene, link_points=None, *, segments: int = 48,
                     max_edge: float = DEFAULT_MAX_EDGE) -> Scene:
    """``scene`` with mesh-segment hand links (paper Table 3, "w/o Ellipsoids").

    link_points: 16 (V_i, 3) [m] scene-frame point sets at the scene's initial pose
    (``scene.vartheta``, ``scene.translation``), MANO link order; None: the default segments of
    :func:`default_link_points` (``segments``, ``max_edge`` passed on). Returns a copy of the
    scene whose ``link_vertices`` hold them in the link frames (everything else, the links'
    mass and inertia included, unchanged).
    """
    if link_points is None:
        link_points = default_link_points(scene.tree, scene.vartheta, scene.translation,
                                          segments=segments, max_edge=max_edge)
    try:
        local = to_link_frames(scene.tree, scene.vartheta, scene.translation, link_points)
    except ValueError as exc:
        raise ValueError(f"scene {scene.name!r}: {exc}") from exc
    return dataclasses.replace(scene, link_vertices=local)
