"""Plausible hand-object grasps without a physics engine, for the synthetic dataset.

A grasp is built in the palm frame of the hand template (``hoe_train/hand/template.py``):

1. a hand shape: a global log-scale ``s ~ U(-0.15, 0.15)`` plus per-axis noise, ``beta = s + eps``;
2. the object at a random orientation and an offset towards the fingers, laid against the
   palmar face (-z) with a small random gap (raised along the palm normal until its collision
   geometry lies that far from the palm ellipsoid);
3. random finger spreads within the anatomical limits, then every finger closed joint by joint
   (MCP, PIP, DIP; the thumb's CMC, MCP, IP): each flexion is swept from its lower limit and
   stopped at the first angle where one of the moving segments presses ``squeeze`` into the
   object's collision geometry, refined by a second, finer sweep and set midway into the last
   step; a joint whose sweep meets nothing stops at its closest approach, so that the next
   joint can still reach;
4. Gaussian pose noise on the flexions, clipped to the limits;
5. rejection of samples where a hand link lies more than ``max_penetration`` inside the object.

The object is what physics collides with (:class:`GraspObjects`: the convex parts of
``hoe_train.physics.decompose``), or for a bare size the ellipsoid of that size. A segment (an
ellipsoid) and a convex part are compared by their support functions (the separating-axis
test): along a unit direction n their gap is ``n . c - |diag(r) R^T n| - h(n)`` (c, R, r the
segment's centre, axes and radii in the object frame, h the part's support function), and the
signed distance between them is the largest gap over all n; here over the part's face normals
(exact wherever a face is the part's nearest feature) and a uniform set of directions (edges and
vertices). It is a lower bound of the distance, and of a penetration the negative of an upper
bound of its depth (the deepest point of a segment inside the part is no deeper).

Everything is batched in torch (float64) and deterministic for a ``torch.Generator``. The result
is in the palm frame; the caller puts it in front of a camera (``root_rotation``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import torch

from ..constant_cache import constant_cache
from ..geometry.fitting import disambiguate_axes
from ..geometry.rotations import matrix_to_axis_angle, quaternion_to_matrix
from ..geometry.sphere import sphere_directions
from ..hand.dof import hinges, joint_limits, vartheta_to_matrices, vartheta_to_theta
from ..hand.model import HandModel
from ..hand.topology import FINGERS

__all__ = ["GraspConfig", "GraspBatch", "GraspObjects", "grasp_objects", "ellipsoid_objects",
           "sample_grasps", "max_penetration_depth", "shared_hand_model"]

F64 = torch.float64


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Knobs of :func:`sample_grasps` (lengths in metres, angles in radians)."""

    shape_scale: float = 0.15  # global log-scale of the hand, uniform in +-this
    shape_noise: float = 0.04  # per-axis log-radius noise (std)
    gap: tuple[float, float] = (0.0, 0.002)  # palm-object gap before closing [m]
    offset_x: tuple[float, float] = (0.0, 0.035)  # object centre towards the fingers [m]
    offset_y: tuple[float, float] = (-0.015, 0.015)
    pose_noise: float = 0.02  # std of the flexion noise after closing [rad]
    # How deep [m] a closing segment presses into the object: a finger that only touches it
    # holds with no force, so a load slides out; the PD-held hinges turn this into grip.
    squeeze: float = 0.001
    max_penetration: float = 0.005  # [m], deeper samples are rejected
    coarse_steps: int = 12
    fine_steps: int = 6
    directions: int = 128  # uniform directions of the gap tests, beside each part's faces
    max_rounds: int = 20  # resampling rounds for rejected samples
    # Candidates per rejected sample in each later round (the first that passes is kept): up
    # to retry_candidates, as many as keep a round within retry_share of the batch's rows. On
    # a GPU a round costs about the same at 3 rows as at 256 (it is bound by kernel launches),
    # so fewer, wider retry rounds are faster; on a CPU the rows cost compute, hence the cap.
    retry_candidates: int = 8
    retry_share: float = 0.5

    def __post_init__(self):
        if int(self.retry_candidates) < 1 or int(self.max_rounds) < 1:
            raise ValueError(f"GraspConfig: retry_candidates ({self.retry_candidates}) and "
                             f"max_rounds ({self.max_rounds}) must be >= 1")
        if not (self.squeeze >= 0 and int(self.directions) >= 1):
            raise ValueError(f"GraspConfig: squeeze ({self.squeeze}) must be >= 0 [m] and "
                             f"directions ({self.directions}) >= 1")
        if not 0 < self.retry_share <= 1:
            raise ValueError(f"GraspConfig: retry_share must be in (0, 1], got "
                             f"{self.retry_share}")


@dataclasses.dataclass
class GraspBatch:
    """N grasps in the palm frame: beta (N, 16, 3), theta (N, 16, 3) with theta[:, 0] = 0,
    phi (N, 9) (object relative to the palm, paper Eq. 2), vartheta (N, 23), object_radii
    (N, 3) [m] (the object's own half-extents, before canonicalisation), object_rotation
    (N, 3, 3) and object_centre (N, 3) [m] of the object's own frame in the palm frame, and
    penetration (N,) [m]: how deep the hand lies in the object's collision geometry (the
    deepest link's, an upper bound: see the module docstring)."""

    beta: torch.Tensor
    theta: torch.Tensor
    phi: torch.Tensor
    vartheta: torch.Tensor
    object_radii: torch.Tensor
    object_rotation: torch.Tensor
    object_centre: torch.Tensor
    penetration: torch.Tensor


@dataclasses.dataclass(frozen=True)
class GraspObjects:
    """The collision geometry of M objects as :func:`sample_grasps` tests it, each in its own
    frame (the catalogue's: origin at the bounding-box centre) [m], float64 torch.

    size (M, 3): the bounding-box extents (the object ellipsoid's diameters). vertices (M, V, 3):
    the vertices of all its convex parts (padded by repeating one). Per convex part (K, padded
    by repeating part 0): normals (M, K, D, 3), the fixed unit directions of its gap tests (the
    part's face normals, then a uniform set; padded by repeating the first) and support
    (M, K, D), the part's support function along them, ``h(n) = max_v v . n``; edges
    (M, K, E, 4, 3), its sharp edges (exterior angle above :data:`_SHARP_EDGE`) as a point, the
    unit direction t and, for the normals n1, n2 of its two faces ((n1 x n2) . t > 0), t x n1
    and n2 x t (the directions n . t = 0 between n1 and n2 have n . both >= 0; padding: zeros,
    never tested). count (M, 2) int64 (CPU): the directions and edges each
    object uses. Build it with :func:`grasp_objects`."""

    size: torch.Tensor
    vertices: torch.Tensor
    normals: torch.Tensor
    support: torch.Tensor
    edges: torch.Tensor
    count: torch.Tensor

    def __len__(self) -> int:
        return self.size.shape[0]

    def take(self, index) -> GraspObjects:
        """The objects of ``index`` (N,) (ints into these M), e.g. one row per sample."""
        i = torch.as_tensor(index, dtype=torch.long).cpu()
        on = i.to(self.size.device)
        return GraspObjects(*(t[on] for t in (self.size, self.vertices, self.normals,
                                              self.support, self.edges)), self.count[i])

    def to(self, device) -> GraspObjects:
        return GraspObjects(*(t.to(device) for t in (self.size, self.vertices, self.normals,
                                                     self.support, self.edges)), self.count)


# Hull edges whose faces turn by more than this [rad] get a gap test of their own: along the
# arc of directions between the two face normals the support function has a ridge, where a
# fixed direction a little off it loses some half-edge-length x angle (3.5 mm at a cube's edge
# from the 128 uniform directions). Below it (a 64-gon's 5.6 degrees) the two face normals
# are within (1 - cos 0.1) = 0.5 % of the optimum.
_SHARP_EDGE = 0.2


def _part_tests(v: np.ndarray, uniform: np.ndarray, where: str):
    """(directions (D, 3), support (D,), sharp edges (E, 4, 3)) of the convex part with
    vertices ``v`` (V, 3)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(v)
    except (QhullError, ValueError) as e:
        raise ValueError(f"grasp_objects: {where} ({v.shape[0]} vertices) has no volume: "
                         f"{str(e).splitlines()[0]}") from None
    faces = hull.equations[:, :3]
    # Coplanar triangles of one face share its normal (up to rounding): test it once.
    n = np.concatenate((np.unique(np.round(faces, 9), axis=0), uniform))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    edges = []
    for i, simplex in enumerate(hull.simplices):
        for k, j in enumerate(hull.neighbors[i]):
            if j < i or faces[i] @ faces[j] > np.cos(_SHARP_EDGE):
                continue
            p, q = v[np.delete(simplex, k)]  # the edge shared with neighbour j
            t = (q - p) / np.linalg.norm(q - p)
            n1, n2 = faces[i], faces[j]
            if np.cross(n1, n2) @ t < 0:
                t = -t
            # n is in the arc from n1 to n2 iff (n1 x n).t >= 0 and (n x n2).t >= 0, that is
            # n.(t x n1) >= 0 and n.(n2 x t) >= 0
            edges.append((p, t, np.cross(t, n1), np.cross(n2, t)))
    return n, (v @ n.T).max(0), np.array(edges).reshape(-1, 4, 3)


def grasp_objects(parts, sizes=None, *, directions: int = GraspConfig.directions,
                  device=None) -> GraspObjects:
    """:class:`GraspObjects` of M objects. parts: per object, its convex parts as (V_i, 3)
    vertex arrays [m] in the object frame (what the physics collides with:
    :func:`hoe_train.physics.decompose.collision_parts`); sizes (M, 3) [m]: the bounding-box
    extents (default: the parts' vertices' extents); directions: the uniform directions added
    to each part's face normals. Raises ValueError naming an object whose part is flat."""
    uniform = _fibonacci_directions(int(directions))
    objs = []
    for m, obj_parts in enumerate(parts):
        if len(obj_parts) == 0:
            raise ValueError(f"grasp_objects: object {m} has no convex part")
        vs = [np.asarray(p, dtype=np.float64) for p in obj_parts]
        tests = [_part_tests(v, uniform, f"object {m} part {k}") for k, v in enumerate(vs)]
        objs.append((np.concatenate(vs), tests))
    n_obj = len(objs)
    if n_obj == 0:
        raise ValueError("grasp_objects: no objects")
    n_k = max(len(t) for _, t in objs)
    n_d = max(len(n) for _, t in objs for n, _, _ in t)
    n_e = max(1, max(len(e) for _, t in objs for _, _, e in t))
    n_v = max(len(v) for v, _ in objs)
    verts = np.empty((n_obj, n_v, 3))
    normals, support = np.empty((n_obj, n_k, n_d, 3)), np.empty((n_obj, n_k, n_d))
    edges = np.zeros((n_obj, n_k, n_e, 4, 3))
    count = np.empty((n_obj, 2), dtype=np.int64)
    for m, (v, tests) in enumerate(objs):
        verts[m] = v[np.minimum(np.arange(n_v), len(v) - 1)]
        count[m] = (max(len(n) for n, _, _ in tests), max(len(e) for _, _, e in tests))
        for k in range(n_k):
            n, h, e = tests[k] if k < len(tests) else tests[0]
            j = np.where(np.arange(n_d) < len(n), np.arange(n_d), 0)
            normals[m, k], support[m, k] = n[j], h[j]
            edges[m, k, :len(e)] = e
    if sizes is None:
        sizes = np.array([v.max(0) - v.min(0) for v, _ in objs])
    size = np.asarray(sizes, dtype=np.float64)
    if size.shape != (n_obj, 3) or not (size > 0).all():
        raise ValueError(f"grasp_objects: sizes must be ({n_obj}, 3) positive extents [m], got "
                         f"{size.shape}")
    t = functools.partial(torch.as_tensor, dtype=F64, device=device)
    return GraspObjects(t(size), t(verts), t(normals), t(support), t(edges),
                        torch.as_tensor(count))


@functools.lru_cache(maxsize=4)
def _fibonacci_directions(n: int) -> np.ndarray:
    return sphere_directions(n, dtype=F64).numpy().copy()


def ellipsoid_objects(sizes, *, segments: int = 64,
                      directions: int = GraspConfig.directions) -> GraspObjects:
    """:class:`GraspObjects` of the ellipsoids with diameters ``sizes`` (N, 3) [m] along the
    object axes: each the convex hull of the catalogue's ``segments``-segment ellipsoid mesh
    (within 0.12 % of the ellipsoid at 64)."""
    from .objects import ObjectSpec, object_mesh

    sizes = np.asarray(torch.as_tensor(sizes, dtype=F64).cpu())
    unique, inverse = np.unique(sizes, axis=0, return_inverse=True)
    parts = [(np.asarray(object_mesh(ObjectSpec("ellipsoid", "procedural", "ellipsoid",
                                                 tuple(s), 1.0, 0.5, "procedural"),
                                      segments=segments).vertices),) for s in unique]
    return grasp_objects(parts, unique, directions=directions).take(inverse.reshape(-1))


def _uniform(gen, shape, lo, hi, device=None):
    # Random numbers always come from the CPU generator, so that a seed gives the same grasps
    # on every device. non_blocking: a copy from pageable memory that does not wait for the
    # GPU's queue (a blocking one synchronises the stream, and the sweeps launch thousands of
    # small kernels that would stop overlapping with the host).
    return (lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=F64)).to(
        device, non_blocking=True)


def _normal(gen, shape, device=None):
    return torch.randn(shape, generator=gen, dtype=F64).to(device, non_blocking=True)


@functools.lru_cache(maxsize=8)
def shared_hand_model(device: torch.device) -> HandModel:
    """The default-template hand model on ``device``, made once (its buffers would be copied
    to the device at every call otherwise). Shared: only called, never modified."""
    return HandModel().to(device)


@constant_cache(maxsize=8)
def _indices(device: torch.device) -> dict:
    """Index tensors of the sweeps on ``device``: indexing a device tensor with a Python list
    copies the list to the device (a stream synchronisation) at every use."""
    flex = _flex_index()
    put = functools.partial(torch.tensor, dtype=torch.long, device=device)
    out = {"spread": put([3 + i for i, h in enumerate(hinges(20)) if h.axis == 2]),
           "flex": put(list(flex.values()))}
    for level in range(3):
        joints = [chain[level] for chain in FINGERS.values()]
        moving = [list(chain[level:]) for chain in FINGERS.values()]
        out[level] = {"cols": put([flex[k] for k in joints]), "moving": moving,
                      "links": put([k + 1 for chain in moving for k in chain])}
    out["up"] = torch.tensor([0.0, 0.0, 1.0], dtype=F64, device=device)
    out["hand"] = put(list(range(1, 17)))  # the hand's ellipsoids (0 is the object)
    out["palm"] = put([1])
    return out


def random_rotations(n: int, gen: torch.Generator, device=None) -> torch.Tensor:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    return quaternion_to_matrix(_normal(gen, (n, 4), device))


def max_penetration_depth(points: torch.Tensor, centre, radii, rotation) -> torch.Tensor:
    """Deepest of ``points`` (N, P, 3) [m] inside each object ellipsoid (centre (N, 3), radii
    (N, 3), rotation (N, 3, 3)), measured radially from the centre: (N,) [m], 0 if none is inside.
    """
    d = points - centre[:, None]
    u = (d @ rotation) / radii[:, None]  # unit-sphere coordinates
    k = u.norm(dim=-1).clamp_min(1e-9)
    depth = torch.where(k < 1, d.norm(dim=-1) * (1 / k - 1), torch.zeros_like(k))
    return depth.amax(-1)


@functools.lru_cache(maxsize=1)
def _flex_index() -> dict[int, int]:
    """vartheta column of each link's flexion hinge."""
    return {h.link: 3 + n for n, h in enumerate(hinges(20)) if h.axis == 1}


# Elements of the largest intermediates of a gap test, (rows, segments, parts, directions, 4)
# and (rows, segments, parts, edges, 3) x 5: chunks of rows keep them to some 32 MB (CPU
# caches; a GPU takes larger chunks for fewer kernel launches).
_CHUNK_ELEMENTS = {"cpu": 1 << 22, "cuda": 1 << 26}
_PALM_STEPS = 4  # steps raising the object to the palm (from below: each is a lower bound)


def _gaps(state, sel, obj, geom: GraspObjects) -> torch.Tensor:
    """The signed gaps [m] between the ellipsoids ``sel`` (L,) of each hand state (n * S rows,
    S poses per object: ``state`` from :meth:`HandModel.pose`) and its object (``obj``:
    centre (n, 3), rotation (n, 3, 3) in the palm frame; ``geom``: n rows): (n * S, L), < 0
    inside. See the module docstring for the test; beside the fixed directions, each sharp
    edge is tested along the normal of the plane through it that touches the segment, where
    that lies in the edge's arc of normals (the support there is the edge's: h(n) = a . n)."""
    centre, rot = obj
    n = len(geom)
    c, r, ax = state.centres[:, sel], state.radii[:, sel], state.rotations[:, sel]
    s_per = c.shape[0] // n
    seg = s_per * c.shape[1]
    # B = diag(r) R_seg^T R_obj and c' = R_obj^T (c - o): the segment in the object frame,
    # where its support along n is n . c' + |B n|.
    rot_rep = rot.repeat_interleave(s_per, 0)[:, None]  # (n * S, 1, 3, 3)
    b = (r[..., None] * (ax.transpose(-1, -2) @ rot_rep)).reshape(n, seg, 3, 3)
    cp = ((c - centre.repeat_interleave(s_per, 0)[:, None])[..., None, :] @ rot_rep)
    cp = cp.reshape(n, seg, 3)
    q = torch.cat((b, cp[:, :, None]), -2).reshape(n, seg * 4, 3)  # Q n = (B n, n . c')
    n_k = geom.normals.shape[1]
    out = torch.empty(n, seg, dtype=q.dtype, device=q.device)
    budget = _CHUNK_ELEMENTS["cuda" if q.is_cuda else "cpu"]
    count = geom.count.numpy()
    per_row = seg * n_k * np.maximum(4 * count[:, 0], 15 * count[:, 1])
    order = np.argsort(per_row, kind="stable")  # rows of similar sizes together
    start = 0
    while start < n:  # rows order[start:stop], trimmed to the chunk's most directions, edges
        stop = start + 1
        while stop < n and (stop + 1 - start) * per_row[order[stop]] <= budget:
            stop += 1
        rows = order[start:stop]
        d, e = (int(x) for x in count[rows].max(0))
        idx = torch.as_tensor(rows, device=q.device)
        m = len(rows)
        nrm = geom.normals[idx, :, :d]  # (m, K, D, 3)
        y = (q[idx] @ nrm.reshape(m, n_k * d, 3).transpose(-1, -2)).view(m, seg, 4, n_k, d)
        # |B n| summed by hand: linalg.vector_norm over a middle axis is 10x slower on CPU
        size = (y[:, :, 0].square() + y[:, :, 1].square() + y[:, :, 2].square()).sqrt_()
        gap = (y[:, :, 3] - geom.support[idx, None, :, :d] - size).amax(-1)  # (m, seg, K)
        if e:
            gap = torch.maximum(gap, _edge_gaps(b[idx], cp[idx], geom.edges[idx, :, :e]))
        out[idx] = gap.amin(-1)  # the largest gap per part, the nearest part
        start = stop
    return out.view(n * s_per, -1)


def _edge_gaps(b: torch.Tensor, cp: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """The gaps (m, seg, K) of segments (B (m, seg, 3, 3), c' (m, seg, 3)) to the sharp edges
    (m, K, E, 4, 3) of their objects, each along the normal of the plane through the edge's
    line that touches the segment (-inf where that normal is outside the edge's arc, where a
    face normal is the better direction). In the segment's unit-sphere coordinates
    u = M (x - c'), M = diag(r)^-2 B, that plane is the one perpendicular to the line's point
    u* nearest the origin; its normal is M^T u* = G (w - s t) with G = M^T M, w = a - c' and
    s = w.G t / t.G t (perpendicular to the edge), and |B n|^2 = n.(B^T B) n. Vectors are laid
    out (m, seg, 3, K E), edges last, so that every product is a wide batched matmul or an
    elementwise sum of three slices."""
    m, seg = cp.shape[:2]
    a, t, c1, c2 = (edges[..., i, :].reshape(m, -1, 3).transpose(1, 2)[:, None]
                    for i in range(4))  # (m, 1, 3, KE)
    mm = b / b.square().sum(-1, keepdim=True)  # rows of B have norms r
    g_mat = mm.transpose(-1, -2) @ mm  # (m, seg, 3, 3), symmetric
    h_mat = b.transpose(-1, -2) @ b

    def dot(x, y):  # over the component axis 2
        return x[:, :, 0] * y[:, :, 0] + x[:, :, 1] * y[:, :, 1] + x[:, :, 2] * y[:, :, 2]

    def apply(mat, x):  # (m, seg, 3, 3) @ (m, 1 or seg, 3, KE), one wide matmul
        return (mat.reshape(m, seg * 3, 3) @ x[:, 0]).view(m, seg, 3, -1) if x.shape[1] == 1 \
            else mat @ x

    w = a - cp[..., None]  # (m, seg, 3, KE)
    gw = apply(g_mat, a) - (g_mat @ cp[..., None])  # G w
    gt = apply(g_mat, t)
    s = dot(w, gt) / dot(t, gt).clamp_min(1e-30)
    g = gw - s[:, :, None] * gt  # towards the edge from the centre
    length = dot(g, g).sqrt()
    nrm = g / -length.clamp_min(1e-30)[:, :, None]  # the object's outward normal
    inside = (dot(nrm, c1) >= 0) & (dot(nrm, c2) >= 0) & (length > 0) & (
        dot(t, t) > 0)  # padding (t = 0) is never inside
    gap = -dot(nrm, w) - dot(h_mat @ nrm, nrm).sqrt()  # n.(c' - a) - |B n|
    gap = torch.where(inside, gap, torch.full_like(gap, -torch.inf))
    return gap.view(m, seg, edges.shape[1], -1).amax(-1)


def _sweep(model, beta, vartheta, level, obj, geom, cfg) -> torch.Tensor:
    """Close the ``level``-th joint (0 MCP/CMC, 1 PIP/MCP, 2 DIP/IP) of all five fingers."""
    dev = beta.device
    lo, hi = joint_limits(20, dtype=F64, device=dev)
    n = beta.shape[0]
    ix = _indices(dev)[level]
    cols, moving = ix["cols"], ix["moving"]
    start, stop = lo[cols].expand(n, -1).clone(), hi[cols].expand(n, -1).clone()
    contact_any = torch.zeros(n, len(cols), dtype=torch.bool, device=dev)
    for steps in (cfg.coarse_steps, cfg.fine_steps):
        t = torch.linspace(0, 1, steps, dtype=F64, device=dev)
        angles = start[:, :, None] + (stop - start)[:, :, None] * t  # (N, 5, S)
        cand = vartheta[:, None].repeat(1, steps, 1)  # (N, S, 23)
        cand[:, :, cols] = angles.transpose(1, 2)
        flat = cand.reshape(n * steps, -1)
        # no axis-angle round trip
        state = model.pose(beta.repeat_interleave(steps, 0), vartheta_to_matrices(flat, 20))
        e = _gaps(state, ix["links"], obj, geom).view(n, steps, -1)
        # per finger: the closest approach of its moving segments at each candidate angle
        closest, pos = [], 0
        for chain in moving:
            closest.append(e[:, :, pos:pos + len(chain)].amin(-1))
            pos += len(chain)
        closest = torch.stack(closest, -1)  # (N, S, 5)
        touch = closest < -cfg.squeeze
        has = touch.any(1)
        if steps == cfg.coarse_steps:
            nearest = angles.gather(-1, closest.argmin(1)[..., None])[..., 0]
        first = torch.where(has, touch.float().argmax(1), torch.full_like(has, steps - 1,
                                                                           dtype=torch.long))
        idx = first[..., None]
        hit_angle = angles.gather(-1, idx)[..., 0]
        prev_angle = angles.gather(-1, (idx - 1).clamp_min(0))[..., 0]
        contact_any |= has
        start = torch.where(has, prev_angle, start)
        stop = torch.where(has, hit_angle, stop)
    # contact: midway between the last free and the first pressing angle of the fine sweep;
    # none: the angle of closest approach, so that the next joint can still reach the object
    out = vartheta.clone()
    out[:, cols] = torch.where(contact_any, 0.5 * (start + stop), nearest)
    return out


def _one_round(n, model, geom: GraspObjects, cfg, gen) -> GraspBatch:
    dev = geom.size.device
    lo, hi = joint_limits(20, dtype=F64, device=dev)
    s = _uniform(gen, (n, 1, 1), -cfg.shape_scale, cfg.shape_scale, dev)
    beta = s + cfg.shape_noise * _normal(gen, (n, 16, 3), dev)
    palm_r = model.radii[0].to(F64) * torch.exp(beta[:, 0])

    obj_r = geom.size / 2
    obj_rot = random_rotations(n, gen, dev)
    ix = _indices(dev)
    # The object's highest point (its collision vertices' support along the palm normal) at
    # the palm's lowest, then raised until it lies ``gap`` from the palm's curved face: each
    # step moves it by the gap test's distance (a lower bound: it never overshoots).
    support = (geom.vertices @ (obj_rot.transpose(-1, -2) @ ix["up"])[..., None]).amax((1, 2))
    gap = _uniform(gen, (n,), *cfg.gap, dev)
    centre = torch.stack((_uniform(gen, (n,), *cfg.offset_x, dev),
                          _uniform(gen, (n,), *cfg.offset_y, dev),
                          -(palm_r[:, 2] + support + gap)), -1)
    vartheta = torch.zeros(n, 23, dtype=F64, device=dev)
    rest = model.pose(beta, vartheta_to_matrices(vartheta, 20))
    for _ in range(_PALM_STEPS):
        to_palm = _gaps(rest, ix["palm"], (centre, obj_rot), geom)[:, 0] - gap
        centre = centre + to_palm.clamp_min(0)[:, None] * ix["up"]
    obj = (centre, obj_rot)

    spread = ix["spread"]
    vartheta[:, spread] = lo[spread] + (hi[spread] - lo[spread]) * _uniform(
        gen, (n, len(spread)), 0.3, 0.7, dev)
    for level in range(3):
        vartheta = _sweep(model, beta, vartheta, level, obj, geom, cfg)
    flex = ix["flex"]
    vartheta[:, flex] += cfg.pose_noise * _normal(gen, (n, len(flex)), dev)
    vartheta[:, 3:] = torch.maximum(torch.minimum(vartheta[:, 3:], hi[3:]), lo[3:])
    theta = vartheta_to_theta(vartheta, 20)
    state = model(beta, theta)
    depth = (-_gaps(state, ix["hand"], obj, geom)).clamp_min(0).amax(-1)

    # phi relative to the posed palm, in the description nearest to the palm (as the inverse
    # of the hand model reads it back), so that the ground truth is unique.
    c_r, c_rot = disambiguate_axes(obj_r, obj_rot, palm_r, state.rotations[:, 1])
    phi = torch.cat((torch.log(c_r / palm_r), matrix_to_axis_angle(c_rot),
                     centre - model.object_offset.to(F64)), -1)
    return GraspBatch(beta, theta, phi, vartheta, obj_r, obj_rot, centre, depth)


def sample_grasps(objects, *, generator: torch.Generator, config: GraspConfig | None = None,
                  device=None) -> GraspBatch:
    """One grasp per object of ``objects``: a :class:`GraspObjects` of N rows (the collision
    geometry, e.g. ``catalogue_geometry.take(choice)``), or an (N, 3) tensor of bounding-box
    extents [m], whose objects are then the ellipsoids of those diameters
    (:func:`ellipsoid_objects`). Computed on ``device`` (default: that of the objects) from
    the CPU ``generator``.

    Rejected samples (too deep) are redrawn with the same object until all pass or
    ``config.max_rounds`` is reached, which raises ``RuntimeError`` naming how many failed;
    after the first round each rejected sample gets up to ``config.retry_candidates``
    candidates (see :class:`GraspConfig`) and keeps the first that passes. The number of
    candidates depends only on the counts, so the grasps are the same on every device.
    """
    cfg = config or GraspConfig()
    if not isinstance(objects, GraspObjects):
        sizes = torch.as_tensor(objects, dtype=F64)
        if sizes.ndim != 2 or sizes.shape[1] != 3 or not (sizes > 0).all():
            raise ValueError(f"object_sizes must be (N, 3) positive extents [m], got "
                             f"{tuple(sizes.shape)}")
        device = device if device is not None else sizes.device
        objects = ellipsoid_objects(sizes, directions=cfg.directions)
    device = torch.device(device) if device is not None else objects.size.device
    objects = objects.to(device)
    model = shared_hand_model(device)
    n_all = len(objects)
    todo = torch.arange(n_all, device=device)
    result: GraspBatch | None = None
    for _ in range(cfg.max_rounds):
        k = 1 if result is None else max(1, min(int(cfg.retry_candidates), math.ceil(
            cfg.retry_share * n_all / len(todo))))
        rows = todo.repeat_interleave(k)  # candidates of one sample are adjacent
        batch = _one_round(len(rows), model, objects.take(rows.cpu()), cfg, generator)
        passed = (batch.penetration <= cfg.max_penetration).view(-1, k)
        ok = passed.any(1)
        if result is None:
            result = batch  # rows that failed are overwritten by later rounds
        else:
            first = passed.float().argmax(1)  # the first candidate that passes
            pick = (torch.arange(len(todo), device=device) * k + first)[ok]
            for f in dataclasses.fields(GraspBatch):
                getattr(result, f.name)[todo[ok]] = getattr(batch, f.name)[pick]
        todo = todo[~ok]
        if len(todo) == 0:
            return result
    raise RuntimeError(f"sample_grasps: {len(todo)} of {n_all} grasps still exceed "
                       f"max_penetration={cfg.max_penetration} m after {cfg.max_rounds} rounds")
