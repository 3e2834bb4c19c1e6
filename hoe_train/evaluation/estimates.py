"""Hand-object estimates of a canonical-format dataset: the network's, the ground truth's, and
either refined by the stability-driven sampler (paper Sec. 3.2), all in one form.

An :class:`Estimates` holds B hand-object states in the **camera frame** (OpenCV axes, metres):
the hand as ``beta`` (B, 16, 3), ``theta`` (B, 16, 3) [rad] and its palm centre ``palm`` (B, 3)
[m]; the object as its own posed ellipsoid E_0 (``object_centre`` (B, 3) [m], ``object_radii``
(B, 3) [m], ``object_rotation`` (B, 3, 3) local-to-camera) rather than as phi, because phi is
relative to the palm (``HandModel``) and the sampler moves the hand while the object stays where
it was estimated. ``joints`` (B, 21, 3) [m] are the 21 joints (camera frame, OpenPose order):
J(beta, theta) of the joint regressor for network estimates (paper Sec. 3.1), the annotation for
the ground truth. ``ok`` (B,) says which rows hold an estimate at all (a network estimate needs
the weak-perspective fit that places it; a ground-truth one needs the hand-ellipsoid and
object-pose annotations). ``dof`` is the hinge form the pose is exact in (20 unless refined in
45). Rows that are not ``ok`` hold NaN. ``absolute`` (B,) says which rows' camera-frame position
is known, as an annotation's is; a network's is not: its palm depth is f / s, s the scale of
the weak-perspective camera fitted to its own 2D joints, so a wrong or collapsed 2D estimate
puts the hand metres away. Errors of absolute positions are computed for those rows only
(:func:`state_metrics`), root-relative ones for every row.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

__all__ = ["Estimates", "network_estimates", "gt_estimates", "refine_estimates", "state_of",
           "state_metrics", "load_samples"]

_HAND, _OBJECT = "hand_ellipsoids", "object_pose"


@dataclasses.dataclass
class Estimates:
    """B hand-object estimates in the camera frame (see the module docstring for every field)."""

    beta: np.ndarray
    theta: np.ndarray
    palm: np.ndarray
    object_centre: np.ndarray
    object_radii: np.ndarray
    object_rotation: np.ndarray
    joints: np.ndarray
    ok: np.ndarray
    dof: int = 20
    cost_before: np.ndarray | None = None  # (B,) the sampler's C at the estimate it refined
    cost_after: np.ndarray | None = None  # (B,) ... at its result (paper Eqs. 5-6)
    terms_after: dict | None = None  # term name -> (B,): each term of cost_after
    held_before: np.ndarray | None = None  # (B,) bool: the estimate's rollout held the object
    held_after: np.ndarray | None = None  # (B,) bool: the refined one's did
    # The HandTemplate that poses beta, theta (None: the default template), e.g. a bundle's.
    template: object | None = None
    absolute: np.ndarray | None = None  # (B,) bool: the camera-frame position is known

    def known_position(self) -> np.ndarray:
        """(B,) bool: rows with an estimate whose camera-frame position is known."""
        known = np.zeros(len(self), bool) if self.absolute is None else self.absolute
        return np.asarray(known, dtype=bool) & self.ok

    def __len__(self) -> int:
        return len(self.ok)


def load_samples(dataset, limit: int | None = None) -> list[dict]:
    """The first ``limit`` (all if None) samples of a :class:`CanonicalDataset`, as dicts."""
    n = len(dataset) if limit is None else min(int(limit), len(dataset))
    return [dataset[i] for i in range(n)]


def _flag(sample: dict, name: str) -> bool:
    from ..data.schema import FLAGS

    return bool(sample["has"][FLAGS.index(name)])


def _nan(*shape) -> np.ndarray:
    return np.full(shape, np.nan)


def state_of(est: Estimates, rows=None):
    """The :class:`EllipsoidState` (float64, camera frame; 0 the object, 1..16 the hand) of the
    estimates ``rows`` (default all): the hand posed by HandModel (with ``est.template``) at
    ``palm``, the object E_0 as stored. NaN rows stay NaN."""
    from ..hand.model import EllipsoidState, HandModel

    rows = np.arange(len(est)) if rows is None else np.asarray(rows)
    t = lambda a: torch.as_tensor(np.nan_to_num(a[rows]), dtype=torch.float64)  # noqa: E731
    hand = HandModel(est.template).double()(t(est.beta), t(est.theta), translation=t(est.palm))
    bad = torch.as_tensor(~est.ok[rows])[:, None, None]
    centres = torch.cat((t(est.object_centre)[:, None], hand.centres[:, 1:]), 1)
    radii = torch.cat((t(est.object_radii)[:, None], hand.radii[:, 1:]), 1)
    rots = torch.cat((t(est.object_rotation)[:, None], hand.rotations[:, 1:]), 1)
    nan = torch.tensor(float("nan"), dtype=torch.float64)
    return EllipsoidState(torch.where(bad, nan, centres), torch.where(bad, nan, radii),
                          torch.where(bad[..., None], nan, rots), hand.joints)


def network_estimates(predictor, samples: list[dict], *, batch_size: int = 32) -> Estimates:
    """The network's estimates of ``samples`` (canonical dicts with ``image`` (256, 256, 3)
    uint8 and crop intrinsics ``K`` (3, 3) [px]) through ``predictor``
    (:class:`~hoe_train.inference.predict.Predictor`): beta, theta, phi regressed, the palm
    placed by the weak-perspective camera fitted to the predicted 2D joints and K (rows where
    that fit fails are not ``ok``), joints J(beta, theta) + palm; the object E_0 as the
    predictor posed it (with the bundle's template, which the estimates keep), moved by the
    palm."""
    images = np.stack([s["image"] for s in samples])
    K = np.stack([s["K"] for s in samples]).astype(np.float64)
    results = predictor.predict(images, K=K, batch_size=batch_size)
    n = len(results)
    palm = np.stack([r["palm_translation"] if r["palm_translation"] is not None
                     else _nan(3) for r in results])
    ok = np.isfinite(palm).all(1)
    get = lambda k: np.stack([r[k] for r in results]).astype(np.float64)  # noqa: E731
    mask = lambda a: np.where(ok.reshape(n, *[1] * (a.ndim - 1)), a, np.nan)  # noqa: E731
    return Estimates(get("beta"), get("theta"), palm, mask(get("centres")[:, 0] + palm),
                     mask(get("radii")[:, 0]), mask(get("rotations")[:, 0]),
                     get("joints_3d") + palm[:, None], ok,
                     template=predictor.hand_model.template)


def gt_estimates(samples: list[dict]) -> Estimates:
    """The ground truth of ``samples`` as estimates: beta*, theta*, the palm centre and the
    posed object ellipsoid E_0 of the canonical format, the annotated joints. Rows without hand
    ellipsoids or object pose are not ``ok``."""
    n = len(samples)
    ok = np.array([_flag(s, _HAND) and _flag(s, _OBJECT) for s in samples], dtype=bool)
    g = lambda k: np.stack([s[k] for s in samples]).astype(np.float64)  # noqa: E731
    mask = lambda a: np.where(ok.reshape(n, *[1] * (a.ndim - 1)), a, np.nan)  # noqa: E731
    joints = np.stack([s["joints_3d"] if _flag(s, "hand_3d") else _nan(21, 3)
                       for s in samples]).astype(np.float64)
    return Estimates(mask(g("beta")), mask(g("theta")), mask(g("palm_centre")),
                     mask(g("centres")[:, 0]), mask(g("radii")[:, 0]),
                     mask(g("rotations")[:, 0]), joints, ok, absolute=ok.copy())


def refine_estimates(est: Estimates, scenes: list, settings, *, joint_regressor=None,
                     progress=None) -> Estimates:
    """Refine every ``ok`` estimate with the stability-driven sampler (paper Sec. 3.2).

    scenes: the physics scene of each row (``None`` where not ok), as
    :func:`hoe_train.evaluation.simulate.scenes_of` builds them with ``settings.dof``;
    settings: a :class:`~hoe_train.refine.config.RefineConfig` (its backend, workers and
    devices included: :func:`~hoe_train.refine.service.refine_states`). The sampler moves the
    hand (root rotation, root translation, ``dof`` hinges); the object stays. Joints of the
    refined hand: ``joint_regressor`` (J(beta, theta)) when given, else the HandModel's.
    Returns new Estimates with ``cost_before``/``cost_after``/``terms_after``,
    ``held_before``/``held_after`` (the rollouts' verdicts) and
    ``dof = settings.dof``. The sampler's hand terms of C_S measure the distance from the
    estimate it started from; scored as an estimate of its own (the metrics), a refined state
    has no such distance, so its SC is the sampler's cost less those two terms.
    progress(done, total) is called after every sampler iteration.
    """
    from ..hand.model import HandModel
    from ..physics.scene import vartheta_to_theta_np
    from ..refine.service import refine_states

    rows = [i for i, s in enumerate(scenes) if s is not None]
    theta, palm = est.theta.copy(), est.palm.copy()
    before, after = _nan(len(est)), _nan(len(est))
    held_before, held_after = np.zeros(len(est), bool), np.zeros(len(est), bool)
    terms: dict[str, np.ndarray] = {}
    if rows:
        # scene_ids: each row keeps its own random stream whatever else is refined with it.
        report = refine_states([scenes[i] for i in rows],
                               dataclasses.replace(settings, contacts=False), scene_ids=rows,
                               progress=progress)
        for i, item in zip(rows, report.results, strict=True):
            r = item.result
            theta[i] = vartheta_to_theta_np(r.vartheta, settings.dof)
            palm[i] = est.palm[i] + r.translation  # scene frame = camera axes, palm at origin
            before[i], after[i] = r.initial_cost, r.cost
            held_before[i], held_after[i] = r.initial_held, r.held
            for k, v in r.terms.items():
                terms.setdefault(k, _nan(len(est)))[i] = v
    b = torch.as_tensor(np.nan_to_num(est.beta))
    th = torch.as_tensor(np.nan_to_num(theta))
    with torch.no_grad():
        if joint_regressor is not None:
            p = next(joint_regressor.parameters(), None)
            dev = p.device if p is not None else torch.device("cpu")
            rel = joint_regressor(b.float().to(dev), th.float().to(dev)).double().cpu()
        else:
            rel = HandModel(est.template).double()(b, th).joints
    joints = rel.numpy() + palm[:, None]
    ok = est.ok & np.isin(np.arange(len(est)), rows)
    joints = np.where(ok[:, None, None], joints, np.nan)
    return dataclasses.replace(est, theta=theta, palm=palm, joints=joints, ok=ok,
                               dof=settings.dof, cost_before=before, cost_after=after,
                               terms_after=terms, held_before=held_before,
                               held_after=held_after)


def state_metrics(est: Estimates, samples: list[dict], gt: Estimates, *,
                  segments: int = 32) -> dict[str, np.ndarray]:
    """Per-sample state errors of the paper's Table 1 (arrays (B,), NaN where the estimate or
    the annotation is missing): ``mpjpe_mm`` (absolute, camera frame) and ``mpjpe_rr_mm``
    (root-relative, wrist) of the 21 joints [mm]; ``miou_hand`` / ``miou_object``: IoU of the
    visible masks of the estimate (hand as its smoothed hull mesh, object as its reference mesh
    aligned with E_0, or E_0 where the sample has no mesh; ray-cast through the sample's K) with
    the annotated masks; ``mpvpe_object_mm``: the reference mesh aligned with the estimated
    E_0 against its true pose [mm] (samples with a mesh and an object pose only), and
    ``mpvpe_object_rr_mm`` the same with each mesh relative to its hand's wrist (samples with
    3D joints too). The absolute errors are NaN where the estimate's camera-frame position is
    not known (``est.known_position()``: a network's is not)."""
    from ..metrics.pose import ROOT_WRIST, mask_iou, mpjpe_mm, mpvpe_mm, state_masks
    from .simulate import object_mesh_of, posed_object_mesh

    n = len(est)
    flag = lambda name: np.array([_flag(s, name) for s in samples], dtype=bool)  # noqa: E731
    gt_joints = np.stack([s["joints_3d"] for s in samples]).astype(np.float64)
    valid = flag("hand_3d") & est.ok
    known = est.known_position()
    out = {"mpjpe_mm": mpjpe_mm(est.joints, gt_joints, valid=valid & known),
           "mpjpe_rr_mm": mpjpe_mm(est.joints, gt_joints, root=ROOT_WRIST, valid=valid)}
    out["miou_hand"], out["miou_object"] = np.full(n, np.nan), np.full(n, np.nan)
    rows = np.flatnonzero(est.ok)
    if len(rows):
        K = np.stack([samples[i]["K"] for i in rows]).astype(np.float32)
        meshes = [posed_object_mesh(samples[i], est, i, gt, est is gt) for i in rows]
        hand, obj = state_masks(state_of(est, rows), K, segments=segments,
                                object_meshes=meshes)
        for key, pred, name in (("miou_hand", hand, "hand_mask"),
                                ("miou_object", obj, "object_mask")):
            truth = np.stack([samples[i][name] for i in rows])
            out[key][rows] = mask_iou(pred, truth, valid=flag(name)[rows])
    out["mpvpe_object_mm"] = np.full(n, np.nan)
    out["mpvpe_object_rr_mm"] = np.full(n, np.nan)

    for i in rows:
        s = samples[i]
        mesh = object_mesh_of(s) if _flag(s, _OBJECT) and gt.ok[i] else None
        if mesh is None:
            continue
        # Row 0 the estimate as placed, row 1 moved by its wrist's error: the posed mesh moves
        # with E_0's centre, so row 1 compares the two meshes relative to their own wrists.
        two = [i, i]
        wrist = gt_joints[i, ROOT_WRIST] - est.joints[i, ROOT_WRIST]
        err = mpvpe_mm(
            np.asarray(mesh.vertices), s["object_rotation"][None].astype(np.float64).repeat(2, 0),
            s["object_centre_3d"][None].astype(np.float64).repeat(2, 0),
            (gt.object_centre[two], gt.object_radii[two], gt.object_rotation[two]),
            (est.object_centre[two] + np.stack((np.zeros(3), wrist)), est.object_radii[two],
             est.object_rotation[two]))
        if known[i]:
            out["mpvpe_object_mm"][i] = err[0]
        if valid[i]:
            out["mpvpe_object_rr_mm"][i] = err[1]
    return out
