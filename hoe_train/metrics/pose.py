"""State-estimation metrics of the paper's Table 1 (Sec. 4, "State Error"): MPJPE, mask IoU, MPVPE.

- :func:`mpjpe_mm`: mean per-joint position error of the 21 hand joints [mm], absolute
  (``root=None``) or root-relative (both joint sets re-centred at one joint first: the wrist,
  joint 0 of the OpenPose order, as the training module reports; obman_train and
  handobjectconsist centre at joint 9, the middle-finger MCP, :data:`ROOT_MIDDLE_MCP`).
- :func:`mask_iou`: intersection over union of boolean masks; :func:`state_masks` draws the
  visible hand and object masks of an ellipsoid state. The paper projects the hand "converted to
  the mesh" with its "additional convex hull calculations" (Sec. 3.1), so ``hand="mesh"`` (the
  default) ray-casts that smoothed mesh (:func:`hoe_train.hand.mesh.hand_mesh` with
  ``smooth=True``). The exact silhouettes of :mod:`hoe_train.geometry.silhouette` are *not* the
  same thing, for two reasons: they are the union of the 16 ellipsoids without the crease-filling
  hulls (on the flat template hand at 0.5 m the hull mesh covers ~17 % more pixels), and they
  ignore occlusion, whereas the canonical format's masks are the *visible* ones (hand pixels
  hidden by the object belong to the object mask). ``hand="ellipsoids"`` gives the exact
  visible union of the ellipsoids (no hulls, no tessellation), for comparison.
- :func:`mpvpe_mm`: the object's reference mesh posed by the estimated ellipsoid, against the
  same mesh in its true pose (:func:`align_reference_mesh` says how, including the 24-fold axis
  ambiguity of an ellipsoid).

Every function takes numpy arrays or torch tensors (any float dtype, any device), computes in
float64 numpy and returns per-sample numpy arrays; lengths come in metres, errors go out in mm.
Missing annotations give NaN (a ``valid`` flag False, or a non-finite input); :func:`summarise`
averages what is left and counts both.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["ROOT_WRIST", "ROOT_MIDDLE_MCP", "MetricSummary", "summarise", "mpjpe_mm",
           "mask_iou", "state_masks", "align_reference_mesh", "mpvpe_mm"]

ROOT_WRIST = 0  # OpenPose order: wrist
ROOT_MIDDLE_MCP = 9  # OpenPose order: middle-finger MCP (obman_train's centring joint)
_AXES = ("match", "min", "none")


def _np(x, name: str, dtype=np.float64) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}") from exc


def _shaped(x, name: str, tail: tuple[int, ...]) -> np.ndarray:
    """x as float64 (B, *tail); an unbatched (*tail) input becomes B = 1."""
    a = _np(x, name)
    if a.shape == tail:
        a = a[None]
    if a.ndim != len(tail) + 1 or a.shape[1:] != tail:
        dims = ", ".join(map(str, tail))
        raise ValueError(f"{name} must have shape (B, {dims}) or ({dims}), got {a.shape}")
    return a


def _valid(valid, n: int) -> np.ndarray:
    if valid is None:
        return np.ones(n, dtype=bool)
    v = _np(valid, "valid", dtype=bool)
    if v.shape != (n,):
        raise ValueError(f"valid must be a (B,) = ({n},) boolean flag, got shape {v.shape}")
    return v


class MetricSummary(NamedTuple):
    """Mean and median over the samples that have a value; count of those; missing: NaN ones
    (absent annotation or failed computation). mean / median are NaN when count is 0."""

    mean: float
    median: float
    count: int
    missing: int


def summarise(values) -> MetricSummary:
    """Summary of per-sample values (B,) (any unit; NaN or inf entries are missing)."""
    v = _np(values, "values").reshape(-1)
    ok = np.isfinite(v)
    if not ok.any():
        return MetricSummary(float("nan"), float("nan"), 0, int(v.size))
    return MetricSummary(float(v[ok].mean()), float(np.median(v[ok])), int(ok.sum()),
                         int((~ok).sum()))


def mpjpe_mm(pred, gt, *, root: int | None = None, valid=None) -> np.ndarray:
    """Mean per-joint position error (B,) [mm] of 21 hand joints (paper Table 1, MPJPE_H).

    pred, gt: (B, 21, 3) or (21, 3) [m], one frame (camera frame for ``root=None``), OpenPose
    order. ``root``: None compares the joints as given (absolute MPJPE); an index re-centres
    both sets at that joint first (root-relative: :data:`ROOT_WRIST` or
    :data:`ROOT_MIDDLE_MCP`), so a pure translation of the prediction costs nothing. valid (B,)
    bool or None. A sample with valid False or any non-finite joint in either set is NaN.
    """
    p, g = _shaped(pred, "pred", (21, 3)), _shaped(gt, "gt", (21, 3))
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt {g.shape} must hold the same number of samples")
    if root is not None:
        if isinstance(root, bool) or not isinstance(root, (int, np.integer)) \
                or not 0 <= root < 21:
            raise ValueError(f"root must be None or a joint index in [0, 21), got {root!r}")
        p, g = p - p[:, root:root + 1], g - g[:, root:root + 1]
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(p - g, axis=-1).mean(-1) * 1e3
    ok = _valid(valid, len(p)) & np.isfinite(err)
    return np.where(ok, err, np.nan)


def mask_iou(pred, gt, *, valid=None) -> np.ndarray:
    """Intersection over union (B,) in [0, 1] of boolean masks (paper Table 1 reports mIoU %).

    pred, gt: (B, H, W) or (H, W), bool (or 0/1). NaN where valid (B,) is False or where both
    masks are empty (the IoU is undefined; such samples are missing, not perfect).
    """
    p, g = _np(pred, "pred", bool), _np(gt, "gt", bool)
    if p.ndim == 2:
        p = p[None]
    if g.ndim == 2:
        g = g[None]
    if p.ndim != 3 or p.shape != g.shape:
        raise ValueError(f"pred and gt must be (B, H, W) masks of one shape, got {p.shape} and "
                         f"{g.shape}")
    inter = (p & g).reshape(len(p), -1).sum(1)
    union = (p | g).reshape(len(p), -1).sum(1)
    ok = _valid(valid, len(p)) & (union > 0)
    return np.where(ok, inter / np.maximum(union, 1), np.nan)


def state_masks(state, K, height: int = 256, width: int = 256, *, hand: str = "mesh",
                segments: int = 32, object_meshes=None) -> tuple[np.ndarray, np.ndarray]:
    """Visible (hand_mask, object_mask) (B, H, W) bool of ellipsoid states seen by a pinhole.

    state: an :class:`~hoe_train.hand.model.EllipsoidState` (centres (B, 17, 3) [m], 0 the
    object, 1..16 the hand) in the OpenCV camera frame (a network state is palm-centred: pose
    it with ``translation = palm_centre``). K (B, 3, 3) or (3, 3) intrinsics [px]. ``hand``:
    "mesh" (the paper's smoothed hull mesh of ``segments`` segments, see the module docstring)
    or "ellipsoids" (the exact union). The object is its ellipsoid, or with ``object_meshes``
    (a list of B ``trimesh.Trimesh`` in the camera frame [m], or None per sample) that mesh: the
    paper's object mIoU poses the object's reference mesh by the estimate. Each pixel belongs to
    what its ray hits first. Uses the Warp ray caster of :mod:`hoe_train.render` (CPU or CUDA, where
    the state lives).
    """
    from ..hand.mesh import hand_mesh
    from ..render import render, visible_masks

    if hand not in ("mesh", "ellipsoids"):
        raise ValueError(f"hand must be 'mesh' or 'ellipsoids', got {hand!r}")
    c, r, rot = (t.detach().float() for t in (state.centres, state.radii, state.rotations))
    if c.dim() != 3 or c.shape[1] != 17:
        raise ValueError(f"state.centres must be (B, 17, 3), got {tuple(c.shape)}")
    K = torch.as_tensor(K).to(c.device, torch.float32)
    n_ell = c.shape[1]
    meshes = None if hand == "ellipsoids" else \
        [hand_mesh(state, b, smooth=True, segments=segments) for b in range(len(c))]
    if object_meshes is None:
        if hand == "ellipsoids":
            out = render(c, r, rot, K, height, width)
            masks = visible_masks(out.ids, range(1, 17), (0,))
        else:
            keep = torch.zeros(c.shape[:2], dtype=torch.bool, device=c.device)
            keep[:, 0] = True  # the object ellipsoid; the hand is the image's mesh (id 17)
            out = render(c, r, rot, K, height, width, meshes=meshes, ellipsoid_mask=keep)
            masks = visible_masks(out.ids, (n_ell,), (0,))
        return tuple(m.cpu().numpy() for m in masks)
    if len(object_meshes) != len(c):
        raise ValueError(f"object_meshes must hold B = {len(c)} meshes or None, got "
                         f"{len(object_meshes)}")
    # The renderer takes one mesh per image, so the hand (without the object) and the object
    # (its mesh, or its ellipsoid where it has none) are cast apart and merged by depth.
    hand_keep = torch.ones(c.shape[:2], dtype=torch.bool, device=c.device)
    hand_keep[:, 0] = False
    if hand == "ellipsoids":
        h = render(c, r, rot, K, height, width, ellipsoid_mask=hand_keep)
        hand_hit = h.ids >= 1
    else:
        h = render(c, r, rot, K, height, width, meshes=meshes,
                   ellipsoid_mask=torch.zeros_like(hand_keep))
        hand_hit = h.ids == n_ell
    obj_keep = torch.zeros_like(hand_keep)
    obj_keep[:, 0] = torch.as_tensor([m is None for m in object_meshes], device=c.device)
    o = render(c, r, rot, K, height, width, meshes=list(object_meshes), ellipsoid_mask=obj_keep)
    obj_hit = o.ids >= 0
    dh = h.depth.masked_fill(~hand_hit, float("inf"))
    do = o.depth.masked_fill(~obj_hit, float("inf"))
    hand_mask, obj_mask = hand_hit & (dh < do), obj_hit & (do <= dh)
    return hand_mask.cpu().numpy(), obj_mask.cpu().numpy()


def _ellipsoid(x, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not (isinstance(x, (tuple, list)) and len(x) == 3):
        raise ValueError(f"{name} must be a (centre, radii, rotation) triple")
    return (_shaped(x[0], f"{name} centre", (3,)), _shaped(x[1], f"{name} radii", (3,)),
            _shaped(x[2], f"{name} rotation", (3, 3)))


def _candidates(pr: np.ndarray, pR: np.ndarray, gr: np.ndarray, gR: np.ndarray, axes: str):
    """Descriptions (B, k, 3), (B, k, 3, 3) of the predicted ellipsoid to try."""
    from ..geometry.fitting import disambiguate_axes, equivalent_axes

    if axes == "none":
        return pr[:, None], pR[:, None]
    if axes == "match":
        r, R = disambiguate_axes(*(torch.from_numpy(a) for a in (pr, pR, gr, gR)))
        return r.numpy()[:, None], R.numpy()[:, None]
    q = equivalent_axes().numpy()  # (24, 3, 3): R' = R Q, r'_k = r_perm(k)
    return np.einsum("kji,bj->bki", q * q, pr), pR[:, None] @ q


def align_reference_mesh(vertices, gt_rotation, gt_centre, gt_ellipsoid, pred_ellipsoid, *,
                         scale: bool = False) -> np.ndarray:
    """The object's reference mesh posed by the estimated ellipsoid: (B, V, 3) [m].

    vertices (V, 3) or (B, V, 3) [m]: the reference mesh in its own frame; gt_rotation
    (B, 3, 3) mesh-to-camera and gt_centre (B, 3) [m] its true pose (the canonical format's
    ``object_rotation`` and ``object_centre_3d``); gt_ellipsoid and pred_ellipsoid: (centre
    (B, 3) [m], radii (B, 3) [m], rotation (B, 3, 3) local-to-camera), the true and the
    estimated object ellipsoid E_0, all in one frame. The mesh rides rigidly on its true
    ellipsoid: in that ellipsoid's local frame it is ``u = R_e^T (R_gt v + c_gt - c_e)``, and
    the estimate places it at ``R_hat diag(s) u + c_hat`` with ``s = 1`` (the reference mesh
    keeps its size) or, with ``scale``, ``s = r_hat / r_e`` (stretched with the estimate).
    (r_hat, R_hat) is the one of the estimate's 24 equal descriptions closest to the true
    ellipsoid (:func:`~hoe_train.geometry.fitting.disambiguate_axes`).
    """
    return _posed(vertices, gt_rotation, gt_centre, gt_ellipsoid, pred_ellipsoid, scale,
                  "match")[2][:, 0]


def _posed(vertices, gt_rotation, gt_centre, gt_ellipsoid, pred_ellipsoid, scale, axes):
    gRm, gc = _shaped(gt_rotation, "gt_rotation", (3, 3)), _shaped(gt_centre, "gt_centre", (3,))
    ec, er, eR = _ellipsoid(gt_ellipsoid, "gt_ellipsoid")
    pc, pr, pR = _ellipsoid(pred_ellipsoid, "pred_ellipsoid")
    n = len(gRm)
    if not all(len(a) == n for a in (gc, ec, er, eR, pc, pr, pR)):
        raise ValueError("gt_rotation, gt_centre, gt_ellipsoid and pred_ellipsoid must hold "
                         f"the same number of samples B = {n}")
    v = _np(vertices, "vertices")
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3 or len(v) not in (1, n) or v.shape[1] == 0:
        raise ValueError(f"vertices must be (V, 3) or (B, V, 3) with B = {n}, got {v.shape}")
    true = v @ gRm.transpose(0, 2, 1) + gc[:, None]  # (B, V, 3) camera frame
    local = (true - ec[:, None]) @ eR  # rows u^T = (x - c_e)^T R_e
    # Rows with NaN (absent annotations) must not reach the axis search (log of NaN radii).
    ok = np.isfinite(pr).all(1) & np.isfinite(pR).all((1, 2)) & (pr > 0).all(1) \
        & np.isfinite(er).all(1) & np.isfinite(eR).all((1, 2)) & (er > 0).all(1)
    safe = lambda a, d: np.where(ok.reshape(-1, *[1] * (a.ndim - 1)), a, d)  # noqa: E731
    eye = np.broadcast_to(np.eye(3), pR.shape)
    cr, cR = _candidates(safe(pr, 1.0), safe(pR, eye), safe(er, 1.0), safe(eR, eye), axes)
    s = cr / er[:, None] if scale else np.ones_like(cr)  # (B, k, 3)
    posed = np.einsum("bkij,bkvj->bkvi", cR, local[:, None] * s[:, :, None]) \
        + pc[:, None, None]
    return ok, true, posed


def mpvpe_mm(vertices, gt_rotation, gt_centre, gt_ellipsoid, pred_ellipsoid, *,
             axes: str = "match", scale: bool = False, valid=None) -> np.ndarray:
    """Mean per-vertex position error (B,) [mm] of the object (paper Table 1, MPVPE_O).

    Arguments as in :func:`align_reference_mesh`: the reference mesh posed by the estimate
    against the same mesh in its true pose, averaged over the V vertices. An ellipsoid's
    description (r, R) is one of 24 equal ones (``equivalent_axes``), and an estimated box-like
    object cannot tell its symmetric poses apart, so ``axes`` says which description poses the
    mesh: "match" (default) the one closest to the true ellipsoid in rotation and radii
    (``disambiguate_axes``); "min" the one with the smallest MPVPE (the symmetric minimum over
    the 24, a lower bound); "none" the estimate as given (penalises a mere relabelling of axes).
    NaN where valid (B,) is False or an input is non-finite.
    """
    if axes not in _AXES:
        raise ValueError(f"axes must be one of {_AXES}, got {axes!r}")
    ok, true, posed = _posed(vertices, gt_rotation, gt_centre, gt_ellipsoid, pred_ellipsoid,
                             scale, axes)
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(posed - true[:, None], axis=-1).mean(-1).min(-1) * 1e3
    ok &= _valid(valid, len(err)) & np.isfinite(err)
    return np.where(ok, err, np.nan)
