"""MANO meshes to the 17-ellipsoid ground truth (paper Sec. 3.1, "Mesh conversion", second half).

"Diverse LBS hand meshes are first segmented according to the skinning weights. Then oriented
bounding box is created for each segment, and the final ellipsoid maintains the same radii and
orientation as the box. This approach is used to convert those existing mesh-labeled datasets to
the ground truth of beta*, theta*." Here:

- :func:`segment_labels`: each vertex's part is the argmax of its skinning weights; MANO's 16
  joints are the 16 links of :class:`~hoe_train.hand.model.HandModel` in the same order (0 palm,
  1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb), so no mapping is needed;
- :func:`fit_hand_ellipsoids`: one OBB ellipsoid per segment and frame, batched
  (:func:`~hoe_train.geometry.obb_batched.obb_batched`) or one by one with trimesh
  (:func:`~hoe_train.geometry.fitting.fit_segments`, the reference);
- :func:`object_ellipsoid`: the object's ellipsoid from its rest-pose axis-aligned bounding box,
  posed by the dataset's 6-DoF pose (paper Sec. 3.1: "the object ellipsoid ... bounding box");
- :func:`mano_to_state`: beta*, theta*, phi* (phi relative to the palm E_1) through
  :func:`~hoe_train.hand.inverse.state_from_ellipsoids` (its closed form, then a least-squares
  fit to the boxes), object first, with the field names of the canonical format
  (:mod:`hoe_train.data.schema`), and the label residual (model ellipsoids vs boxes).

Frames: whatever frame the vertices are in (the camera frame for ground truth, or MANO's), metres.
The template is a right hand: left hands are mirrored in x first (``side="left"``, see
:func:`mano_to_state`).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import torch

from hoe_train.geometry.obb_batched import obb_batched, obb_local_minima
from hoe_train.hand.inverse import state_from_ellipsoids
from hoe_train.hand.model import HandModel
from hoe_train.hand.topology import N_LINKS

__all__ = ["segment_labels", "fit_hand_ellipsoids", "object_ellipsoid", "mano_to_state",
           "MIRROR_X"]

N_VERTS = 778
MIRROR_X = (-1.0, 1.0, 1.0)  # left hands: x -> -x (template.py: "mirrored into this frame")
# Segments whose vertex counts differ by less than this factor share one padded batch.
_BUCKET_RATIO = 1.3
# Warm starts found on a reference mesh, by (reference, labels, dtype, count): the global search
# on the 16 reference segments costs as much as the local fits of ~20 frames.
_WARM_CACHE: OrderedDict = OrderedDict()
_WARM_CACHE_SIZE = 8


def _tensor(x, name: str, dtype=None) -> torch.Tensor:
    if torch.is_tensor(x):
        t = x
    else:
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be an array, got {type(x).__name__}") from e
    if dtype is not None:
        t = t.to(dtype)
    return t


def _need(t: torch.Tensor, name: str, expected: str, ok: bool) -> None:
    if not ok:
        raise ValueError(f"{name} must have shape {expected}, got {tuple(t.shape)}")


def segment_labels(weights) -> torch.Tensor:
    """Part of each vertex: argmax of the skinning weights (778, 16) -> (778,) int64 link ids
    (MANO order = HandModel link order). Raises ValueError if a part gets fewer than 4 vertices
    (no box could be fitted to it)."""
    w = _tensor(weights, "weights")
    _need(w, "weights", f"({N_VERTS}, {N_LINKS})", tuple(w.shape) == (N_VERTS, N_LINKS))
    if not w.is_floating_point() or not torch.isfinite(w).all():
        raise ValueError("weights must be finite floating-point skinning weights")
    labels = w.argmax(1)
    counts = torch.bincount(labels, minlength=N_LINKS)
    if (counts < 4).any():
        raise ValueError(f"weights: every part needs >= 4 vertices of its own, got counts "
                         f"{counts.tolist()}")
    return labels


def _check_labels(labels, n_verts: int) -> torch.Tensor:
    lab = _tensor(labels, "labels")
    _need(lab, "labels", f"({n_verts},)", tuple(lab.shape) == (n_verts,))
    if lab.is_floating_point() or lab.dtype == torch.bool:
        raise ValueError(f"labels must be integers, got {lab.dtype}")
    lab = lab.long()
    if lab.min() < 0 or lab.max() >= N_LINKS:
        raise ValueError(f"labels must be in [0, {N_LINKS}), got {int(lab.min())}.."
                         f"{int(lab.max())}")
    counts = torch.bincount(lab, minlength=N_LINKS)
    if (counts < 4).any():
        raise ValueError(f"labels: every part needs >= 4 vertices, got counts {counts.tolist()}")
    return lab


def _buckets(counts: list[int]) -> list[list[int]]:
    """Segments grouped by vertex count: within a group the largest is < _BUCKET_RATIO x the
    smallest, so padding wastes little."""
    order = sorted(range(len(counts)), key=lambda k: counts[k])
    groups: list[list[int]] = []
    for k in order:
        if groups and counts[k] < _BUCKET_RATIO * counts[groups[-1][0]]:
            groups[-1].append(k)
        else:
            groups.append([k])
    return groups


def _gather(v: torch.Tensor, ids: list[torch.Tensor]):
    """Points of several segments as one padded batch: (B * S, P, 3) and mask (B * S, P),
    segment-major."""
    size = max(len(i) for i in ids)
    pad = torch.stack([torch.cat((i, i[:1].expand(size - len(i)))) for i in ids])  # (S, P)
    mask = torch.stack([torch.arange(size) < len(i) for i in ids]).to(v.device)
    pts = v[:, pad.reshape(-1)].view(v.shape[0], len(ids), size, 3).transpose(0, 1)
    return pts.reshape(-1, size, 3), mask[:, None].expand(-1, v.shape[0], -1).reshape(-1, size)


def _kabsch(src: torch.Tensor, dst: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Rotations (N, 3, 3) that best map the centred points ``src`` onto ``dst`` (N, P, 3)."""
    w = mask.to(src.dtype)[..., None]
    n = w.sum(1, keepdim=True)
    a = (src - (src * w).sum(1, keepdim=True) / n) * w
    b = (dst - (dst * w).sum(1, keepdim=True) / n) * w
    u, _, vt = torch.linalg.svd(a.transpose(1, 2) @ b)
    d = torch.det(vt.transpose(1, 2) @ u.transpose(1, 2))
    fix = torch.ones_like(u[..., 0])
    fix[:, 2] = torch.sign(d) + (d == 0).to(d)
    return vt.transpose(1, 2) @ (fix[..., None] * u.transpose(1, 2))


def _warm_starts(ref_pts, ref_mask, k: int, cache: bool) -> torch.Tensor:
    """Up to k distinct small boxes (S, k, 3, 3) of each reference segment (S, P, 3)."""
    if not cache:
        return obb_local_minima(ref_pts, ref_mask, k=k)[0]
    digest = hashlib.blake2b(ref_pts.detach().cpu().numpy().tobytes(), digest_size=16)
    digest.update(ref_mask.cpu().numpy().tobytes())
    key = (digest.hexdigest(), ref_pts.dtype, str(ref_pts.device), k)
    if key in _WARM_CACHE:
        _WARM_CACHE.move_to_end(key)
    else:
        _WARM_CACHE[key] = obb_local_minima(ref_pts, ref_mask, k=k)[0]
        while len(_WARM_CACHE) > _WARM_CACHE_SIZE:
            _WARM_CACHE.popitem(last=False)
    return _WARM_CACHE[key]


def fit_hand_ellipsoids(
    vertices,
    labels,
    *,
    method: str = "batched",
    reference=None,
    warm_starts: int = 4,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One OBB ellipsoid per skinning segment and frame (paper Sec. 3.1).

    vertices: (B, 778, 3) [m], posed hands in any frame (camera or MANO); labels: (778,) int
    part ids in [0, 16) (:func:`segment_labels`). Returns ``centres`` (B, 16, 3) [m], ``radii``
    (B, 16, 3) [m] ascending, ``rotations`` (B, 16, 3, 3) proper, local-to-outer, in the
    vertices' frame, row k for MANO link k; dtype of the vertices (float64 for numpy input).

    ``method="batched"``: a global search on each segment of the ``reference`` vertices
    ((778, 3), e.g. MANO's ``v_template``; default the batch's first frame) finds its
    ``warm_starts`` smallest distinct local minima
    (:func:`~hoe_train.geometry.obb_batched.obb_local_minima`, cached per reference); they are
    turned into every frame by the segment's best-fit rotation (Kabsch) and, with the segment's
    principal axes, descended from there (:func:`~hoe_train.geometry.obb_batched.obb_batched`
    with ``init``). A posed segment's volume landscape has several near-equal minima (near-round
    segments), so one warm start is not enough; four keep nearly every box within 1% of trimesh's
    (``bench/convert.py``). A frame's result depends (slightly) on the reference: pass one for
    batch-independent results. ``warm_starts=0``: a global search in every frame instead (no
    reference; about ten times slower, and within 0.3% of trimesh's box on the fake MANO).
    ``method="trimesh"``: :func:`~hoe_train.geometry.fitting.fit_segments` frame by frame
    (trimesh's hull-face search + Nelder-Mead; tens of milliseconds per segment), the reference.
    """
    v = _tensor(vertices, "vertices")
    if not v.is_floating_point():
        v = v.double()
    _need(v, "vertices", f"(B, {N_VERTS}, 3)", v.ndim == 3 and tuple(v.shape[1:]) == (N_VERTS, 3))
    if v.shape[0] == 0:
        raise ValueError("vertices must hold at least one frame, got B = 0")
    if not torch.isfinite(v).all():
        raise ValueError("vertices must be finite")
    lab = _check_labels(labels, N_VERTS).to(v.device)
    if method == "trimesh":
        from hoe_train.geometry.fitting import fit_segments

        out = [fit_segments(frame, lab.cpu(), N_LINKS) for frame in v.detach().cpu()]
        return tuple(torch.as_tensor(np.stack(x), dtype=v.dtype, device=v.device)
                     for x in zip(*out, strict=True))
    if method != "batched":
        raise ValueError(f"method must be 'batched' or 'trimesh', got {method!r}")
    if int(warm_starts) < 0:
        raise ValueError(f"warm_starts must be >= 0, got {warm_starts}")
    if reference is None:
        ref = v[:1]
    else:
        ref = _tensor(reference, "reference", v.dtype).to(v.device)
        _need(ref, "reference", f"({N_VERTS}, 3)", tuple(ref.shape) == (N_VERTS, 3))
        ref = ref[None]
    batch = v.shape[0]
    ids = [torch.nonzero(lab == k).flatten() for k in range(N_LINKS)]
    centres = v.new_empty(batch, N_LINKS, 3)
    radii = v.new_empty(batch, N_LINKS, 3)
    rotations = v.new_empty(batch, N_LINKS, 3, 3)
    for group in _buckets([len(i) for i in ids]):
        seg_ids = [ids[k].to(v.device) for k in group]
        pts, mask = _gather(v, seg_ids)  # (S * B, P, 3), segment-major
        if warm_starts == 0:
            c, r, rot = obb_batched(pts, mask)
        else:
            ref_pts, ref_mask = _gather(ref, seg_ids)  # (S, P, 3)
            ref_rot = _warm_starts(ref_pts, ref_mask, warm_starts, cache=reference is not None)
            rep = ref_pts.repeat_interleave(batch, 0)
            turn = _kabsch(rep, pts, mask)
            init = turn[:, None] @ ref_rot.repeat_interleave(batch, 0)
            c, r, rot = obb_batched(pts, mask, init=init)
        for s, k in enumerate(group):
            rows = slice(s * batch, (s + 1) * batch)
            centres[:, k], radii[:, k], rotations[:, k] = c[rows], r[rows], rot[rows]
    return centres, radii, rotations


def object_ellipsoid(rest_points, rotation, translation):
    """The object's ellipsoid from its rest-pose bounding box, posed (paper Sec. 3.1).

    rest_points: (V, 3) [m] mesh vertices, or the (8, 3) box corners, in the object's own (mesh)
    frame; rotation (..., 3, 3) proper and translation (..., 3) [m]: the dataset's 6-DoF pose,
    ``x_camera = rotation @ x_object + translation``. The box is axis-aligned in the object frame
    (not the minimum box: the paper takes the "bounding box" of the rest pose, which keeps the
    object's own axes). Returns torch (float64 for numpy input) ``centre`` (..., 3) [m], the box
    centre in the camera frame; ``radii`` (3,) [m], the box's half-extents along the object's
    x, y, z; ``rotation`` (..., 3, 3) = the given rotation (the box's axes are the object's, so
    it is also the canonical format's ``object_rotation``, the mesh frame's orientation).
    """
    p = _tensor(rest_points, "rest_points")
    if not p.is_floating_point():
        p = p.double()
    _need(p, "rest_points", "(V, 3) with V >= 4", p.ndim == 2 and p.shape[1] == 3
          and p.shape[0] >= 4)
    rot = _tensor(rotation, "rotation", p.dtype)
    t = _tensor(translation, "translation", p.dtype)
    _need(rot, "rotation", "(..., 3, 3)", rot.ndim >= 2 and tuple(rot.shape[-2:]) == (3, 3))
    _need(t, "translation", f"{(*rot.shape[:-2], 3)}", tuple(t.shape) == (*rot.shape[:-2], 3))
    if not (torch.isfinite(p).all() and torch.isfinite(rot).all() and torch.isfinite(t).all()):
        raise ValueError("rest_points, rotation and translation must be finite")
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
    if not (torch.allclose(rot.transpose(-1, -2) @ rot, eye.expand_as(rot), atol=1e-5)
            and torch.allclose(torch.linalg.det(rot), torch.ones((), dtype=rot.dtype), atol=1e-5)):
        raise ValueError("rotation must be a proper rotation matrix (R^T R = I, det R = +1)")
    lo, hi = p.amin(0), p.amax(0)
    radii = 0.5 * (hi - lo)
    if (radii <= 0).any():
        raise ValueError(f"rest_points are flat: bounding box half-extents {radii.tolist()} m")
    centre = (rot @ (0.5 * (lo + hi)).to(rot)[:, None])[..., 0] + t
    return centre, radii, rot


def mano_to_state(vertices, labels, object=None, *, side: str = "right", reference=None,
                  method: str = "batched", model: HandModel | None = None,
                  return_fit: bool = False, refine: bool = True):
    """Ground truth of the canonical format from posed MANO hands (paper Sec. 3.1 and Eq. 2).

    vertices: (B, 778, 3) [m], camera frame; labels (778,) (:func:`segment_labels`); object:
    None (hand only) or a tuple ``(rest_points (V, 3) [m] in the object frame, rotation (B, 3, 3),
    translation (B, 3) [m])``, the object's pose in the camera frame (:func:`object_ellipsoid`).
    ``reference``, ``method``: see :func:`fit_hand_ellipsoids`.

    Returns a dict of float32 numpy arrays with a leading batch axis, keyed like
    :data:`hoe_train.data.schema.FIELDS`: ``beta`` (B, 16, 3), ``theta`` (B, 16, 3) [rad] (theta_0
    the hand's orientation in the camera frame), ``phi`` (B, 9) (NaN without an object),
    ``palm_centre`` (B, 3) [m], and the posed state S(beta*, theta*, phi*) as ``centres``
    (B, 17, 3) [m], ``radii`` (B, 17, 3) [m], ``rotations`` (B, 17, 3, 3), object first (row 0
    NaN without an object); with an object also ``object_centre_3d`` (B, 3) [m] (the mesh
    frame's origin, the translation) and ``object_rotation`` (B, 3, 3). The 16 hand ellipsoids
    are those of the model, connected by construction, fitted to the boxes by least squares
    (``refine``, :func:`~hoe_train.hand.inverse.state_from_ellipsoids`; False: its closed
    form); they differ from the boxes by the label residual. With ``return_fit`` the result is
    ``(dict, fit)``, fit holding the fitted boxes' ``centres``, ``radii``, ``rotations``
    (B, 17, ...) torch float64 and that residual, ``centre_error`` and ``axis_error``
    (B, 16) [m] (:class:`~hoe_train.hand.inverse.InverseResult`), in the frame of the state
    (mirrored for a left hand).

    ``side="left"``: the template is a right hand, so everything is mirrored in x first
    (vertices, the object's pose as ``S R S`` and ``S t``, and its rest points, ``S =
    diag(-1, 1, 1)``): the result describes the mirror image in the mirrored camera frame, which
    a converter pairs with the horizontally flipped image (and mirrored joints and object mesh).
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    v = _tensor(vertices, "vertices", torch.float64)
    _need(v, "vertices", f"(B, {N_VERTS}, 3)", v.ndim == 3 and tuple(v.shape[1:]) == (N_VERTS, 3))
    batch = v.shape[0]
    mirror = torch.tensor(MIRROR_X if side == "left" else (1.0, 1.0, 1.0), dtype=torch.float64,
                          device=v.device)
    v = v * mirror
    obj = None
    if object is not None:
        if not isinstance(object, (tuple, list)) or len(object) != 3:
            raise ValueError("object must be (rest_points (V, 3), rotation (B, 3, 3), "
                             f"translation (B, 3)), got {type(object).__name__}")
        rest, o_rot, o_t = (_tensor(x, n, torch.float64).to(v.device) for x, n in
                            zip(object, ("rest_points", "rotation", "translation"), strict=True))
        _need(o_rot, "rotation", f"({batch}, 3, 3)", tuple(o_rot.shape) == (batch, 3, 3))
        _need(o_t, "translation", f"({batch}, 3)", tuple(o_t.shape) == (batch, 3))
        _need(rest, "rest_points", "(V, 3)", rest.ndim == 2 and rest.shape[-1] == 3)
        s = torch.diag(mirror)
        obj = object_ellipsoid(rest * mirror, s @ o_rot @ s, o_t * mirror)
    if reference is not None:
        reference = _tensor(reference, "reference", torch.float64).to(v.device) * mirror
    c, r, rot = fit_hand_ellipsoids(v, labels, method=method, reference=reference)
    out = {}
    if obj is not None:
        oc, o_r, o_rot = obj
        c = torch.cat((oc[:, None], c), 1)
        r = torch.cat((o_r.expand(batch, 1, 3), r), 1)
        rot = torch.cat((o_rot[:, None], rot), 1)
        out["object_centre_3d"] = o_t * mirror
        out["object_rotation"] = o_rot
    model = model or HandModel().to(v.device)
    inv = state_from_ellipsoids(c, r, rot, model=model, refine=refine)
    has_object = object is not None
    posed = model(inv.beta, inv.theta, inv.phi, translation=inv.translation)
    nan = torch.full((), float("nan"), dtype=torch.float64)
    out.update(beta=inv.beta, theta=inv.theta, palm_centre=inv.translation,
               phi=inv.phi if has_object else torch.full_like(inv.phi, float("nan")),
               centres=posed.centres.clone(), radii=posed.radii.clone(),
               rotations=posed.rotations.clone())
    if not has_object:
        for key in ("centres", "radii", "rotations"):
            out[key][:, 0] = nan
    result = {k: val.detach().cpu().numpy().astype(np.float32) for k, val in out.items()}
    if not return_fit:
        return result
    fit = {"centres": c, "radii": r, "rotations": rot}
    if not has_object:
        fit = {k: torch.cat((torch.full_like(x[:, :1], float("nan")), x), 1)
               for k, x in fit.items()}
    fit.update(centre_error=inv.centre_error, axis_error=inv.axis_error)
    return result, fit
