"""A fake MANO model that looks like a hand, for tests and benchmarks only.

MANO is licensed and the project never ships it (../shared/reference/formats.md). This module
builds a dict in the official MANO_RIGHT.pkl / MANO_LEFT.pkl layout whose geometry is the
ellipsoid hand template of :mod:`hoe_train.hand.template` (paper Eq. 2 at beta = theta = 0): the
778 vertices lie on 16 rounded boxes (superellipsoids) with the radii and poses of the 16 link
ellipsoids (palm 200 vertices, the finger segments 29 to 55 each, more for larger ones, each
with its six poles), so that the mesh conversion of paper Sec. 3.1 (segments by skinning weight
-> oriented boxes -> ellipsoids) gives the template back (``exponent=2`` puts them on the
ellipsoids themselves, see :func:`fake_mano_raw`). It is no substitute for the real model: the
surface is a union of convex parts, the blend shapes are small smooth random fields, and the PCA
basis is random.

Frame and units: MANO's model frame, metres. The right template's fingers point along -x from
the wrist (at (0.0957, 0.0064, 0.0062), near where MANO v1.2 has it), the thumb towards +z and
the back of the hand towards +y, as in the official right file. The left model is the right one
mirrored in x, with the face winding flipped so the normals still point out; like the official
left file, its ``shapedirs`` x components are NOT mirrored (``load_mano(...,
fix_left_shapedirs=True)`` applies the usual fix).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import nnls
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from hoe_train.hand.template import default_template
from hoe_train.hand.topology import FINGERS, N_LINKS, PARENTS

__all__ = ["fake_mano_raw", "reproportioned_mano_raw", "TEMPLATE_TO_MANO", "MANO_WRIST",
           "REPROPORTION", "BASE_SHIFT"]

N_VERTS = 778
N_FACES = 1538
# Template frame (+x distal, +y towards the thumb, +z dorsal) to MANO's right-hand frame
# (fingers along -x, thumb towards +z, dorsal +y): columns are the images of the template axes.
TEMPLATE_TO_MANO = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
MANO_WRIST = np.array([0.0957, 0.0064, 0.0062])  # [m], about MANO v1.2's right rest wrist
_PALM_VERTS = 200
# Manopth's fingertip vertex ids (thumb, index, middle, ring, pinky), the default of ManoLayer:
# the far poles of the distal links are put there so that the 21 tip joints are the fingertips.
_TIP_VERTS = {15: 745, 3: 317, 6: 444, 12: 556, 9: 673}
_BLEND = 0.45  # peak skinning weight given to the neighbouring part at a joint (< 1: argmax kept)
_REGRESSOR_VERTS = 12  # vertices per joint in J_regressor


def _part_sizes(radii: np.ndarray) -> np.ndarray:
    # The 578 non-palm vertices: half shared equally, half by surface area (Knud Thomsen's
    # approximation, 1% accurate), so the larger thumb segments get more, as in MANO.
    p = 1.6075
    a, b, c = (radii[1:, i] ** p for i in range(3))
    area = ((a * b + a * c + b * c) / 3) ** (1 / p)
    rest = N_VERTS - _PALM_VERTS
    raw = rest * (0.5 * area / area.sum() + 0.5 / len(area))
    sizes = np.floor(raw).astype(int)
    sizes[np.argsort(raw - sizes)[::-1][: rest - sizes.sum()]] += 1
    return np.concatenate(([_PALM_VERTS], sizes))


def _template_state():
    """Centres (16, 3), radii (16, 3), rotations (16, 3, 3) of the template links and the 16 MANO
    joints (16, 3), template frame [m]."""
    t = default_template()
    rot = np.zeros((N_LINKS, 3, 3))
    centres = np.zeros((N_LINKS, 3))
    joints = np.zeros((N_LINKS, 3))
    rot[0] = t.rest_rotations[0]
    joints[0] = rot[0] @ (t.radii[0] * t.attach[0])
    for k in range(1, N_LINKS):  # parents come first in MANO order
        p = PARENTS[k]
        rot[k] = rot[p] @ t.rest_rotations[k]
        joints[k] = centres[p] + rot[p] @ (t.radii[p] * t.attach[k])
        centres[k] = joints[k] - rot[k] @ (t.radii[k] * t.anchor[k])
    return centres, np.array(t.radii), rot, joints


def _fibonacci(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    rho = np.sqrt(1.0 - z * z)
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack((rho * np.cos(phi), rho * np.sin(phi), z), -1)


def _surface(n: int, rng: np.random.Generator, exponent: float) -> np.ndarray:
    """n points on the unit superellipsoid sum |u_i|^exponent = 1: the six poles, then a
    randomly turned Fibonacci lattice of directions, each scaled onto the surface."""
    poles = np.concatenate((np.eye(3), -np.eye(3)))
    lattice = _fibonacci(n - 6) @ Rotation.random(random_state=rng).as_matrix().T
    u = np.concatenate((poles, lattice))
    return u / ((np.abs(u) ** exponent).sum(1, keepdims=True) ** (1.0 / exponent))


def _outward_hull(points: np.ndarray) -> np.ndarray:
    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    a, b, c = (points[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    flip = ((a - points.mean(0)) * normal).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return faces


def _regressor_row(verts: np.ndarray, joint: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Nonnegative weights summing to 1 over the vertices ``cand`` nearest the joint, whose
    weighted mean is (to nnls precision) the joint."""
    d = np.linalg.norm(verts[cand] - joint, axis=1)
    near = cand[np.argsort(d)[:_REGRESSOR_VERTS]]
    dn = np.sort(d)[:_REGRESSOR_VERTS]
    w0 = np.exp(-((dn / (dn.max() + 1e-12)) ** 2))
    w0 /= w0.sum()
    x = (verts[near] - joint) * 1e3  # [mm], so the residual rows weigh like the prior rows
    a = np.vstack((10.0 * x.T, 10.0 * np.ones((1, len(near))), 0.1 * np.eye(len(near))))
    b = np.concatenate((np.zeros(3), [10.0], 0.1 * w0))
    w, _ = nnls(a, b)
    row = np.zeros(len(verts))
    row[near] = w / w.sum()
    return row


def _mirror_pose_signs() -> np.ndarray:
    """Per entry of a 45-vector of axis-angles, the sign a mirror in x gives it: (1, -1, -1)."""
    return np.tile([1.0, -1.0, -1.0], 15)


def fake_mano_raw(seed: int = 0, side: str = "right", *, exponent: float = 4.0) -> dict:
    """The dict a MANO pickle holds (formats.md's keys, shapes and dtypes), built to look like a
    hand: FOR TESTS AND BENCHMARKS ONLY (module docstring).

    Keys: v_template (778, 3) [m]; f (1538, 3) uint32 (per part the convex hull of its vertices,
    topped up with triangles bridging each joint); weights (778, 16), peaked on the owning part
    (argmax = part, MANO order) and blended towards the parent / child near each joint;
    kintree_table (2, 16) int64 (root parent 4294967295 as in the official files); J_regressor
    scipy.sparse csc (16, 778), 12 nonnegative weights per joint; J (16, 3) = J_regressor @
    v_template, the template's joints; shapedirs (778, 3, 10) [m per unit beta]: overall scale,
    finger length, then smooth random fields of a few mm; posedirs (778, 3, 135) [m]: a few mm of
    correctives around each joint; hands_components (45, 45) orthonormal rows; hands_mean (45,)
    [rad], a slight curl of every finger joint; bs_style 'lbs', bs_type 'lrotmin'.
    ``seed`` turns the sampling lattices and draws the blend shapes; ``side``: 'right' / 'left';
    ``exponent``: the parts' surfaces are superellipsoids ``sum |x_i / r_i|^exponent = 1`` with
    the template links' radii and poses. 2 puts the vertices on the link ellipsoids themselves;
    but the minimum box of a few dozen points on an ellipsoid is tilted and up to 20% smaller
    than the ellipsoid's (the palm's by 18 degrees), so the mesh conversion could not give the
    template back. The default 4 (rounded boxes, as the segments of a real hand mesh are closer
    to) keeps every part's minimum box the template ellipsoid's own: radii within about 1%, the
    palm's axes within a degree, only the roll of the near-round finger segments loose (up to
    about 20 degrees).
    """
    if side not in ("right", "left"):
        raise ValueError(f"fake_mano_raw: side must be 'right' or 'left', got {side!r}")
    if not exponent >= 1.0:
        raise ValueError(f"fake_mano_raw: exponent must be >= 1 (a convex surface), got "
                         f"{exponent}")
    rng = np.random.default_rng(seed)
    centres, radii, rot, joints_t = _template_state()
    sizes = _part_sizes(radii)
    part = np.repeat(np.arange(N_LINKS), sizes)
    unit = np.concatenate([_surface(n, rng, exponent) for n in sizes])
    verts_t = centres[part] + np.einsum("vij,vj->vi", rot[part], radii[part] * unit)

    # Move the far poles of the distal links (local +x) to the fingertip vertex ids.
    order = np.arange(N_VERTS)
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    for link, vid in _TIP_VERTS.items():
        pole = starts[link]  # _surface puts +x first
        i, j = np.flatnonzero(order == pole)[0], vid
        order[i], order[j] = order[j], order[i]
    verts_t, part = verts_t[order], part[order]

    to_mano = TEMPLATE_TO_MANO
    shift = MANO_WRIST - to_mano @ joints_t[0]
    verts = verts_t @ to_mano.T + shift
    joints = joints_t @ to_mano.T + shift
    world_rot = to_mano @ rot  # (16, 3, 3) link axes in the MANO frame

    # Skinning weights: 1 on the owner, up to _BLEND on the part across a nearby joint.
    weights = np.zeros((N_VERTS, N_LINKS))
    weights[np.arange(N_VERTS), part] = 1.0
    for k in range(1, N_LINKS):
        p = PARENTS[k]
        scale = 0.8 * radii[k, 1:].min()
        fall = _BLEND * np.exp(-((np.linalg.norm(verts - joints[k], axis=1) / scale) ** 2))
        weights[part == p, k] += fall[part == p]
        weights[part == k, p] += fall[part == k]
    weights /= weights.sum(1, keepdims=True)

    # J_regressor: the vertices of the two parts meeting at each joint (the palm at the wrist).
    jreg = np.zeros((N_LINKS, N_VERTS))
    for k in range(N_LINKS):
        owners = [k] if k == 0 else [k, PARENTS[k]]
        jreg[k] = _regressor_row(verts, joints[k], np.flatnonzero(np.isin(part, owners)))

    faces = _faces(verts, part, joints)

    # Shape blend shapes [m per unit beta]: 3% scale about the wrist, 3% finger length (along the
    # wrist-to-fingers direction, -x), then eight smooth fields of per-part random offsets.
    shapedirs = np.zeros((N_VERTS, 3, 10))
    shapedirs[:, :, 0] = 0.03 * (verts - joints[0])
    distal = -to_mano[:, 0]
    along = (verts - joints[0]) @ distal
    shapedirs[:, :, 1] = 0.03 * np.where(part > 0, along, 0.0)[:, None] * distal
    shapedirs[:, :, 2:] = np.einsum("vk,kcj->vcj", weights, rng.normal(scale=2e-3,
                                                                       size=(N_LINKS, 3, 8)))
    # Pose correctives [m per unit of (R_k - I)]: Gaussian bumps of a few mm around each joint.
    posedirs = np.zeros((N_VERTS, 3, 9 * (N_LINKS - 1)))
    for k in range(1, N_LINKS):
        bump = np.exp(-((np.linalg.norm(verts - joints[k], axis=1) / (2 * radii[k, 1])) ** 2))
        posedirs[:, :, 9 * (k - 1): 9 * k] = bump[:, None, None] * rng.normal(
            scale=2e-3, size=(1, 3, 9))
    comps = np.linalg.qr(rng.normal(size=(45, 45)))[0].T
    # Mean pose: each finger joint flexed by 0.1-0.3 rad about its link's flexion axis (local +y).
    flex = rng.uniform(0.1, 0.3, size=15)
    hands_mean = (world_rot[1:, :, 1] * flex[:, None]).ravel()

    if side == "left":
        m = np.array([-1.0, 1.0, 1.0])
        verts, joints = verts * m, joints * m
        faces = faces[:, ::-1]
        # (S R S - I)[a, b] = s_a s_b (R - I)[a, b] and a displacement's x flips: posedirs'
        # entry (c, a, b) takes s_c s_a s_b. shapedirs keep their x, as in the official file.
        s_ab = np.outer(m, m).ravel()
        posedirs = posedirs * m[None, :, None] * np.tile(s_ab, N_LINKS - 1)[None, None]
        signs = _mirror_pose_signs()
        comps, hands_mean = comps * signs, hands_mean * signs
    kintree = np.array([[4294967295, *PARENTS[1:]], list(range(N_LINKS))], dtype=np.int64)
    j_sparse = sp.csc_matrix(jreg)
    return {
        "v_template": verts,
        "f": np.ascontiguousarray(faces, dtype=np.uint32),
        "weights": weights,
        "kintree_table": kintree,
        "J_regressor": j_sparse,
        "J": j_sparse @ verts,
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "hands_components": comps,
        "hands_mean": hands_mean,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def _faces(verts: np.ndarray, part: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Per part the outward convex hull of its vertices, then bridging triangles (a vertex of the
    parent and two of the child nearest each joint, in turn) up to exactly 1538 faces."""
    faces = []
    for k in range(N_LINKS):
        ids = np.flatnonzero(part == k)
        faces.append(ids[_outward_hull(verts[ids])])
    faces = np.concatenate(faces)
    rings = []
    for k in range(1, N_LINKS):
        near = []
        for owner in (PARENTS[k], k):
            ids = np.flatnonzero(part == owner)
            d = np.linalg.norm(verts[ids] - joints[k], axis=1)
            ids, d = ids[d > 1e-6], d[d > 1e-6]  # not the poles that sit on the joint
            near.append(ids[np.argsort(d)[:8]])
        rings.append(near)
    extra, i = [], 0
    while len(faces) + len(extra) < N_FACES:
        parent_ids, child_ids = rings[i % len(rings)]
        r = i // len(rings)
        extra.append((parent_ids[r % 8], child_ids[r % 8], child_ids[(r + 1) % 8]))
        i += 1
    if extra:
        faces = np.concatenate((faces, np.array(extra)))
    return faces[:N_FACES]


# The default proportions of :func:`reproportioned_mano_raw`: bone-length factors per finger
# (each 10-20 % off, two shorter and three longer: a pattern that no overall scale or
# finger-length blend shape gives), the palm's width factor, and each finger's base moved along
# the hand [m] (+: towards the fingertips; the knuckle arch, which the template fixes).
REPROPORTION = {"index": 1.15, "middle": 0.85, "pinky": 1.20, "ring": 0.88, "thumb": 1.12,
                "palm_width": 1.15}
BASE_SHIFT = {"index": 0.004, "middle": 0.006, "pinky": -0.005, "ring": 0.002, "thumb": -0.004}


def reproportioned_mano_raw(raw: dict | None = None, factors: dict | None = None,
                            base_shift: dict | None = None) -> dict:
    """A MANO-layout dict (the keys, shapes and dtypes of :func:`fake_mano_raw`) whose hand has
    proportions the ellipsoid template has not: FOR TESTS AND BENCHMARKS ONLY.

    ``raw``: a MANO-layout dict (default ``fake_mano_raw(0)``); ``factors``: each finger's
    bone-length factor and the palm's width factor (default :data:`REPROPORTION`);
    ``base_shift``: each finger's base moved along the hand [m] (default :data:`BASE_SHIFT`).
    Made from the rest mesh, skinning weights and joint regressor alone, never the template:
    joints ``J = J_regressor @ v_template``; finger link k gets the affine map ``A_k(x) = J'_k +
    S_k (x - J_k)``, stretching by its finger's factor along its bone (joint to child joint; the
    distal link to manopth's fingertip vertex); the palm's ``A_0`` stretches by the width factor
    across the hand (pinky MCP towards index MCP, square to the wrist-to-middle-MCP line) about
    the wrist; each joint follows its parent, ``J'_k = A_parent(J_k)`` (plus the base shift for
    the five attached to the palm), so the parts stay joined. Vertices move by the maps blended
    with their skinning weights, ``v' = sum_k w_vk A_k(v)`` (MANO's linear blend skinning,
    ``smplx.lbs.lbs``'s ``T = W A``, with affine maps for rigid ones), the shape and pose blend
    shapes by the blend of the maps' linear parts. Faces, weights, J_regressor (J recomputed),
    kinematic tree, PCA basis and mean pose are kept.
    """
    raw = fake_mano_raw(0) if raw is None else raw
    factors = dict(REPROPORTION if factors is None else factors)
    shift = dict(BASE_SHIFT if base_shift is None else base_shift)
    for name, given, keys in (("factors", factors, REPROPORTION), ("base_shift", shift,
                                                                   BASE_SHIFT)):
        if set(given) != set(keys):
            raise ValueError(f"reproportioned_mano_raw: {name} must have the keys "
                             f"{sorted(keys)}, got {sorted(given)}")
        if not all(np.isfinite(x) for x in given.values()):
            raise ValueError(f"reproportioned_mano_raw: {name} must be finite, got {given}")
    if not all(x > 0 for x in factors.values()):
        raise ValueError(f"reproportioned_mano_raw: factors must be > 0, got {factors}")
    v = np.asarray(raw["v_template"], dtype=np.float64)
    jreg = sp.csc_matrix(raw["J_regressor"])
    weights = np.asarray(raw["weights"], dtype=np.float64)
    joints = jreg @ v
    fwd = joints[4] - joints[0]  # wrist to middle MCP
    fwd /= np.linalg.norm(fwd)
    across = joints[1] - joints[7]  # pinky MCP to index MCP
    across -= fwd * (across @ fwd)
    across /= np.linalg.norm(across)
    lin = np.tile(np.eye(3), (N_LINKS, 1, 1))  # S_k
    lin[0] += (factors["palm_width"] - 1.0) * np.outer(across, across)
    new_joints = joints.copy()
    for finger, links in FINGERS.items():
        for i, k in enumerate(links):
            end = v[_TIP_VERTS[k]] if i == 2 else joints[links[i + 1]]
            bone = (end - joints[k]) / np.linalg.norm(end - joints[k])
            lin[k] += (factors[finger] - 1.0) * np.outer(bone, bone)
            p = PARENTS[k]  # parents come first
            new_joints[k] = new_joints[p] + lin[p] @ (joints[k] - joints[p])
        new_joints[links[0]] += shift[finger] * fwd
        for k in links[1:]:  # the finger's later joints again, after its base moved
            p = PARENTS[k]
            new_joints[k] = new_joints[p] + lin[p] @ (joints[k] - joints[p])
    mapped = np.einsum("kij,vkj->vki", lin, v[:, None] - joints[None]) + new_joints[None]
    blend = np.einsum("vk,kij->vij", weights, lin)  # (778, 3, 3) the linear part per vertex
    out = dict(raw)
    out["v_template"] = np.einsum("vk,vki->vi", weights, mapped)
    out["J"] = jreg @ out["v_template"]
    out["shapedirs"] = np.einsum("vij,vjb->vib", blend, raw["shapedirs"])
    out["posedirs"] = np.einsum("vij,vjb->vib", blend, raw["posedirs"])
    return out
