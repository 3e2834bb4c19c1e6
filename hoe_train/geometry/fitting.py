"""Mesh segments to ellipsoids (paper Sec. 3.1, "Mesh conversion", second half).

A skinned hand mesh is split into segments by its skinning weights; "oriented bounding box is
created for each segment, and the final ellipsoid maintains the same radii and orientation as
the box". An ellipsoid ``(c, r, R)`` (conventions of :mod:`hoe_train.geometry.ellipsoid`) has 24
equal descriptions ``(r P, R P S)``; :func:`disambiguate_axes` picks the one closest to a
template, which is how the paper's ``A((a,b,c), 0) = A((b,a,c), (0,0,pi/2))`` is resolved.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
import torch
import trimesh
from scipy.optimize import minimize
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from hoe_train.geometry.rotations import rotation_angle

__all__ = ["fit_obb_ellipsoid", "fit_segments", "disambiguate_axes", "equivalent_axes"]

# Relative spread below which points count as coplanar (the OBB would have a zero extent).
_FLAT_TOL = 1e-9


def _as_points(points, name: str) -> np.ndarray:
    if torch.is_tensor(points):
        points = points.detach().cpu().numpy()
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite")
    return p


def _log_box_volume(pts: np.ndarray, rot: np.ndarray) -> float:
    return float(np.log(np.ptp(pts @ rot, axis=0)).sum())


def _refine(pts: np.ndarray, rot: np.ndarray) -> np.ndarray:
    # Local minimum of the box volume over rotations rot @ exp([w]_x); w of 0.1 rad first steps.
    simplex = np.vstack((np.zeros(3), 0.1 * np.eye(3)))
    res = minimize(
        lambda w: _log_box_volume(pts, rot @ Rotation.from_rotvec(w).as_matrix()),
        np.zeros(3),
        method="Nelder-Mead",
        options={"initial_simplex": simplex, "xatol": 1e-6, "fatol": 1e-12, "maxiter": 3000},
    )
    return rot @ Rotation.from_rotvec(res.x).as_matrix()


def fit_obb_ellipsoid(points, *, refine: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ellipsoid inscribed in the oriented bounding box of ``points`` (N, 3) [m].

    points: numpy or torch, any float dtype, any frame. Returns float64 numpy
    ``(centre (3,) [m], radii (3,) [m], rotation (3, 3))`` in the points' frame: the box centre,
    half its edge lengths, and its edge directions as the columns of a proper rotation
    (local-to-outer, det +1). Radii come in ascending order; the rotation is one of 24 equal
    choices (see :func:`disambiguate_axes`).

    The box starts from ``trimesh.bounds.oriented_bounds``, which only tries boxes with a face
    flush with a hull face. With ``refine`` (default) the box volume is then minimised locally
    (Nelder-Mead over rotations) from that box and from the principal axes of the hull vertices,
    and the smallest of the boxes is kept; the result is never larger than trimesh's box. This
    matters for near-round segments: on 48-segment ellipsoids with axis ratios 1.15, trimesh's
    box alone was off by up to 30 degrees, the refined one by 6 (the minimum-volume box of a
    tessellated ellipsoid is itself tilted; near-round shapes are ill-conditioned).
    """
    p = _as_points(points, "points")
    n = len(p)
    spread = np.linalg.svd(p - p.mean(0), compute_uv=False) if n >= 4 else np.zeros(3)
    if n < 4 or spread[2] <= _FLAT_TOL * max(spread[0], 1e-300):
        flat = ", all coplanar" if n >= 4 else ""
        raise ValueError(f"fit_obb_ellipsoid needs >= 4 non-coplanar points, got {n} points{flat}")
    to_box, _ = trimesh.bounds.oriented_bounds(p)
    # to_box maps points INTO the box frame (x_box = T x + t): its rotation rows are the box axes.
    candidates = [to_box[:3, :3].T]
    if refine:
        hull = p[ConvexHull(p).vertices]
        _, _, vt = np.linalg.svd(hull - hull.mean(0), full_matrices=False)
        candidates += [_refine(hull, candidates[0]), _refine(hull, vt.T)]
    else:
        hull = p
    rot = min(candidates, key=lambda q: _log_box_volume(hull, q))
    rot = rot[:, np.argsort(np.ptp(hull @ rot, axis=0))]
    if np.linalg.det(rot) < 0:  # flipping one axis keeps the box and makes R proper
        rot[:, 0] = -rot[:, 0]
    local = p @ rot
    lo, hi = local.min(0), local.max(0)
    return rot @ (0.5 * (lo + hi)), 0.5 * (hi - lo), rot


def fit_segments(vertices, labels, n_segments: int):
    """One OBB ellipsoid (:func:`fit_obb_ellipsoid`) per segment of a labelled mesh.

    vertices (V, 3) [m], labels (V,) int in ``[0, n_segments)`` (e.g. the argmax of skinning
    weights); numpy or torch. Returns float64 numpy centres (n, 3) [m], radii (n, 3) [m] and
    rotations (n, 3, 3) local-to-outer, in the vertices' frame, row k for label k.
    """
    v = _as_points(vertices, "vertices")
    lab = labels.detach().cpu().numpy() if torch.is_tensor(labels) else np.asarray(labels)
    if lab.shape != (len(v),) or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be ({len(v)},) integers, got {lab.shape} {lab.dtype}")
    if n_segments < 1:
        raise ValueError(f"n_segments must be positive, got {n_segments}")
    if len(lab) and (lab.min() < 0 or lab.max() >= n_segments):
        raise ValueError(f"labels must be in [0, {n_segments}), got {lab.min()}..{lab.max()}")
    out = []
    for k in range(n_segments):
        try:
            out.append(fit_obb_ellipsoid(v[lab == k]))
        except ValueError as e:
            raise ValueError(f"segment label {k}: {e}") from e
    c, r, R = (np.stack(x) for x in zip(*out, strict=True))
    return c, r, R


@functools.lru_cache(maxsize=1)
def _signed_permutations() -> np.ndarray:
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            q = np.zeros((3, 3))
            q[list(perm), range(3)] = signs  # column k is +-e_perm(k)
            if np.linalg.det(q) > 0:
                mats.append(q)
    out = np.stack(mats)
    out.setflags(write=False)
    return out


def equivalent_axes() -> torch.Tensor:
    """The 24 signed permutation matrices Q with det +1, (24, 3, 3) float64; Q[0] = I.

    ``(r', R') = (Q^T-permuted r, R Q)`` describes the same ellipsoid as ``(r, R)``: column k of
    ``R Q`` is +-column perm(k) of R, and ``r'_k = r_perm(k)``.
    """
    return torch.from_numpy(_signed_permutations().copy())


def disambiguate_axes(radii, rotations, ref_radii, ref_rotations, *, radius_weight: float = 1.0):
    """Of the 24 descriptions of each ellipsoid, the one closest to a reference (template).

    radii (..., 3) [m], rotations (..., 3, 3) local-to-outer; ref_radii (..., 3) [m],
    ref_rotations (..., 3, 3) in the same outer frame; torch, float32 or float64, broadcast
    together. Minimises, per element, ``angle(ref_R^T R')^2 [rad^2] + radius_weight *
    |log(r' / ref_r)|^2`` over ``R' = R Q``, ``r'_k = r_perm(k)`` (:func:`equivalent_axes`).
    Returns ``(radii' (..., 3), rotations' (..., 3, 3))``; both give the same ellipsoid matrix A.
    The choice is discrete; gradients (if any) flow through the chosen description.
    """
    shape = torch.broadcast_shapes(
        radii.shape[:-1], rotations.shape[:-2], ref_radii.shape[:-1], ref_rotations.shape[:-2]
    )
    q = equivalent_axes().to(dtype=rotations.dtype, device=rotations.device)  # (24, 3, 3)
    cand_rot = rotations.expand(*shape, 3, 3)[..., None, :, :] @ q  # (..., 24, 3, 3)
    cand_r = ((q * q).transpose(-1, -2) @ radii.expand(*shape, 3)[..., None, :, None])[..., 0]
    ang = rotation_angle(ref_rotations.expand(*shape, 3, 3)[..., None, :, :], cand_rot)
    log_ratio = torch.log(cand_r / ref_radii.expand(*shape, 3)[..., None, :])
    best = (ang**2 + radius_weight * (log_ratio**2).sum(-1)).argmin(-1)  # (...,)
    idx = best[..., None, None]
    out_r = torch.gather(cand_r, -2, idx.expand(*shape, 1, 3))[..., 0, :]
    out_rot = torch.gather(cand_rot, -3, idx[..., None].expand(*shape, 1, 3, 3))[..., 0, :, :]
    return out_r, out_rot
