"""The two-stage training objective of paper Sec. 3.1: L_S1 (Eq. 3) and L_S2 (Eq. 5).

    L_S1 = |beta - beta*|^2 + |theta - theta*|^2 + |X - X*|^2 + L_2D + L_in        (Eq. 3)
    L_S2 = L_S1 + |phi - phi*|^2 + |Pi(S) - Pi(S*)|^2                               (Eq. 5)

with L_in the penetration loss of Eq. 4 (:mod:`hoe_train.losses.penetration`) and L_2D the
pixel heads' terms (heatmaps, Z-maps, masks). Every term is a mean over the samples (or
sample-channel pairs) that have its annotation; "some datasets may not have all annotations,
then the corresponding term is also not supervised". A term with no such sample is an exact 0
with a zero gradient. Absent annotations are NaN in the batch (canonical format,
:mod:`hoe_train.data.schema`): they are replaced with ``torch.where`` before any arithmetic,
so no NaN reaches a value or a gradient (NaN * 0 would still be NaN).

Units and scales of the terms (chosen so that each is O(1) at initialisation and ~0.01-0.1
near convergence, so the default weights of :class:`LossWeights` are comparable):

- ``beta`` (log-radius offsets, dimensionless), ``theta`` [rad]: the paper's squared L2 norm,
  summed over the 16 x 3 components, mean over samples.
- ``joints``: ``|X - X*|^2`` in **cm^2**, mean over the 21 joints (a 1 cm error per joint
  gives 1; in metres it would be 1e-4 and vanish against the other terms).
- ``heatmaps``: squared error summed over the grid pixels of a channel and divided by the
  energy ``pi sigma^2`` of a target gaussian, so an all-zero prediction scores ~1 (the plain
  per-pixel MSE would be ~3e-3); mean over the supervised (sample, channel) pairs.
- ``zmaps``: L1 of the Z-map read (bilinear) at the GT 2D point, in **cm**, against the
  point's depth relative to the palm centre; mean over supervised points.
- ``masks``: per-pixel binary cross-entropy (nats), mean over pixels and over the supervised
  (sample, part) pairs.
- ``penetration``: L_in (Eq. 4) divided by the 872 surface samples per ellipsoid, i.e. the
  implicit-function depth summed over the pairs and averaged over one ellipsoid's samples.
  The synthetic ground-truth grasps already reach ~0.7 of this unit (raw L_in ~600, mostly
  finger-finger contact), hence the default weight 0.1.
- ``phi``: squared L2 of ``(delta r_0, delta a_0, delta c_0)`` with ``delta c_0`` in **cm**.
- ``projection``: per part (hand, object), ``sum_px (Pi(S) - Pi(S*))^2 / sum_px Pi(S*)`` on
  the 64 x 64 grid, a relative squared error (1 for an empty prediction); mean over the
  supervised (sample, part) pairs.

Which samples each term uses (flags of ``batch["has"]``, and finite values):

- ``beta``, ``theta``: hand_ellipsoids. ``joints``: hand_3d and hand_ellipsoids (the palm
  centre, to make X* = joints_3d - palm_centre palm-relative).
- ``heatmaps``: joint channels 0-20 where hand_2d, the object channel 21 where object_pose.
- ``zmaps``: joints where hand_3d and hand_2d, the object centre where object_pose; both also
  need the palm centre (hand_ellipsoids), so object-only samples get no Z supervision.
- ``masks``: the hand head where hand_mask, the object head where object_mask.
- ``penetration``: hand self-penetration for every sample with a hand (any hand flag),
  hand-object pairs only where the sample also has an object (any object flag); parent-child
  link pairs are excluded (``penetration_loss``'s default ``exclude_adjacent=True``).
- ``phi``: object_pose. ``projection``: hand where hand_ellipsoids, object where object_pose
  (camera: see :meth:`StageLoss._projection`).

The state S(beta, theta, phi) behind L_in and Pi is built from beta and theta detached for
samples without a hand and phi detached for samples without an object, so e.g. an object-only
sample never trains beta or theta through the object's palm-relative parametrisation.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from ..data.schema import FLAGS
from ..geometry.sphere import N_SURFACE_SAMPLES
from ..hand.model import HandModel
from ..hand.topology import N_ELLIPSOIDS, OBJECT
from .penetration import penetration_loss
from .projection import fit_weak_perspective, project_masks, weak_perspective_from_depth
from .targets import gaussian_energy, gaussian_heatmaps, sample_maps

__all__ = ["LossWeights", "StageLoss", "STAGE1_TERMS", "STAGE2_TERMS", "CM_PER_M"]

CM_PER_M = 100.0  # lengths in metres are compared in centimetres inside the loss
STAGE1_TERMS = ("beta", "theta", "joints", "heatmaps", "zmaps", "masks", "penetration")
STAGE2_TERMS = (*STAGE1_TERMS, "phi", "projection")
_N_HAND_POINTS = 21  # OpenPose joints; channel 21 of the point heads is the object centre
# Harmless stand-ins for absent GT ellipsoids (masked out afterwards): a 1 cm sphere at the
# frame origin.
_DUMMY_RADIUS = 0.01


@dataclasses.dataclass
class LossWeights:
    """Weight of each term of L_S1 / L_S2 (see the module docstring for the terms' units).

    ``total = sum(weight * term)`` over the stage's terms; ``phi`` and ``projection`` are only
    used in stage 2.
    """

    beta: float = 1.0
    theta: float = 1.0
    joints: float = 1.0
    heatmaps: float = 1.0
    zmaps: float = 1.0
    masks: float = 1.0
    penetration: float = 0.1
    phi: float = 1.0
    projection: float = 1.0


def _masked_mean(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the entries where ``ok`` (same shape); 0 with zero gradient if none."""
    total = torch.where(ok, x, 0.0).sum()
    return total / ok.sum().clamp(min=1).to(x.dtype)


def _finite(x: torch.Tensor, keep: int) -> torch.Tensor:
    """(leading ``keep`` dims) bool: all of the trailing entries finite."""
    ok = torch.isfinite(x)
    return ok.reshape(*x.shape[:keep], -1).all(-1)


def _clean(x: torch.Tensor, ok: torch.Tensor, fill=0.0) -> torch.Tensor:
    """``x`` where ``ok`` (broadcast over trailing dims), else ``fill``: NaN-free."""
    ok = ok.reshape(*ok.shape, *([1] * (x.dim() - ok.dim())))
    ok = ok & torch.isfinite(x)
    # A Python scalar, not a tensor made on the device: that would be a host-to-device copy,
    # which synchronises the CUDA stream, at every call.
    return torch.where(ok, x, float(fill))


def _float(x: torch.Tensor) -> torch.Tensor:
    """Half-precision network outputs are lifted to float32 (the Warp penetration op and the
    BCE want float32 or float64)."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


class StageLoss(nn.Module):
    """L_S1 (``stage=1``, paper Eq. 3) or L_S2 (``stage=2``, Eq. 5) on one batch.

    ``penetration=False`` drops L_in (its term is then reported as a constant 0). Other
    keywords: ``heatmap_sigma`` [grid px] of the gaussian targets, ``mask_sigma`` [grid px] of
    the soft projected mask edge, ``projection_chunk`` (ellipsoids rasterised at a time with
    checkpointing, see :func:`hoe_train.geometry.silhouette.soft_union`; None, the default, draws
    all 16 hand ellipsoids at once: on the 64 x 64 grid that is B x 16 x 4096 values per
    intermediate, 17 MB at batch 64, and chunks of 4 cost about 800 more small operations per
    step (forward, recomputation and backward) and 10-15 % of the loss's time on the CPU).

    The HandModel S(beta, theta, phi) (a submodule, moved by ``.to``) turns the predicted
    parameters into the 17 ellipsoids used by L_in and Pi.
    """

    def __init__(
        self,
        stage: int,
        weights: LossWeights | None = None,
        heatmap_size: int = 64,
        image_size: int = 256,
        penetration: bool = True,
        *,
        heatmap_sigma: float = 2.0,
        mask_sigma: float = 0.5,
        projection_chunk: int | None = None,
    ) -> None:
        super().__init__()
        if stage not in (1, 2):
            raise ValueError(f"StageLoss: stage must be 1 or 2, got {stage!r}")
        if image_size % heatmap_size:
            raise ValueError(f"StageLoss: image_size ({image_size}) must be a multiple of "
                             f"heatmap_size ({heatmap_size})")
        self.stage = stage
        self.weights = weights or LossWeights()
        self.heatmap_size = heatmap_size
        self.image_size = image_size
        self.use_penetration = penetration
        self.heatmap_sigma = heatmap_sigma
        self.mask_sigma = mask_sigma
        self.projection_chunk = projection_chunk
        self.hand_model = HandModel()
        self.terms = STAGE2_TERMS if stage == 2 else STAGE1_TERMS
        is_hand = torch.ones(N_ELLIPSOIDS, dtype=torch.bool)
        is_hand[OBJECT] = False
        self.register_buffer("_self_pairs", is_hand[:, None] & is_hand[None, :],
                             persistent=False)
        self.register_buffer("_mutual_pairs", is_hand[:, None] ^ is_hand[None, :],
                             persistent=False)
        # phi's centre offset (the last three) is compared in cm
        self.register_buffer("_phi_scale", torch.tensor([1.0] * 6 + [CM_PER_M] * 3),
                             persistent=False)

    # ------------------------------------------------------------------------------------------
    def forward(
        self, out: dict, batch: dict, joints: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss and its terms for network outputs ``out`` on ``batch``.

        out: ``heatmaps`` (B, 22, H, W) and ``zmaps`` (B, 22, H, W) [m, z relative to the palm
        centre] on the ``heatmap_size`` grid (21 OpenPose joints, then the object centre),
        ``hand_mask`` / ``object_mask`` (B, 1, H, W) logits, ``beta`` (B, 16, 3), ``theta``
        (B, 16, 3) [rad], ``phi`` (B, 9). joints (B, 21, 3) [m]: the palm-relative joints
        X = J(beta, theta) of the joint regressor. batch: canonical-format tensors (camera
        frame, metres, crop pixels; ``has`` (B, 8) in the order of ``FLAGS``).

        Returns ``(total, terms)``: ``total`` a scalar, ``terms`` every term of the stage
        (zeros included; see the module docstring for units) and ``"total"``. Computed in
        float32 (or the outputs' float64) with autocast disabled: the Warp penetration op and
        the silhouette algebra need full precision.
        """
        kind = out["beta"].device.type
        if not torch.amp.is_autocast_available(kind):  # e.g. the meta device (shape checks)
            return self._forward(out, batch, joints)
        with torch.autocast(device_type=kind, enabled=False):
            return self._forward(out, batch, joints)

    def _forward(self, out, batch, joints):
        dtype = _float(out["beta"]).dtype
        dev = out["beta"].device
        has = batch["has"].to(dev).bool()
        flag = {name: has[:, i] for i, name in enumerate(FLAGS)}
        g = {k: v.to(device=dev, dtype=dtype) for k, v in batch.items()
             if isinstance(v, torch.Tensor) and v.is_floating_point()}
        has_hand = flag["hand_3d"] | flag["hand_2d"] | flag["hand_mask"] | flag["hand_ellipsoids"]
        has_obj = flag["object_pose"] | flag["object_mask"] | flag["object_physics"]
        palm_ok = flag["hand_ellipsoids"] & _finite(g["palm_centre"], 1)
        palm = _clean(g["palm_centre"], palm_ok)  # (B, 3)

        beta, theta, phi = (_float(out[k]) for k in ("beta", "theta", "phi"))
        terms: dict[str, torch.Tensor] = {}

        # --- hand 3D reconstruction (Eq. 3, first three terms) ---------------------------------
        ok = flag["hand_ellipsoids"] & _finite(g["beta"], 1)
        terms["beta"] = _masked_mean((beta - _clean(g["beta"], ok)).square().sum((1, 2)), ok)
        ok = flag["hand_ellipsoids"] & _finite(g["theta"], 1)
        terms["theta"] = _masked_mean((theta - _clean(g["theta"], ok)).square().sum((1, 2)), ok)
        ok = flag["hand_3d"] & palm_ok & _finite(g["joints_3d"], 1)
        target = _clean(g["joints_3d"], ok) - palm[:, None]
        err = ((_float(joints) - target) * CM_PER_M).square().sum(-1).mean(-1)
        terms["joints"] = _masked_mean(err, ok)

        # --- L_2D: heatmaps, Z-maps, masks ----------------------------------------------------
        terms["heatmaps"], terms["zmaps"] = self._point_maps(out, g, flag, palm, palm_ok)
        terms["masks"] = self._mask_heads(out, batch, flag, dtype)

        # --- predicted state S(beta, theta, phi) ----------------------------------------------
        # Samples without a hand (object) keep beta/theta (phi) out of the state's gradient, so
        # L_in and Pi of an object-only (hand-only) sample never train the absent part.
        need_state = self.use_penetration or self.stage == 2
        state = None
        if need_state:
            h3 = has_hand[:, None, None]
            state = self.hand_model(torch.where(h3, beta, beta.detach()),
                                    torch.where(h3, theta, theta.detach()),
                                    torch.where(has_obj[:, None], phi, phi.detach()))

        # --- L_in (Eq. 4) ---------------------------------------------------------------------
        if self.use_penetration:
            pair_mask = has_hand[:, None, None] & (
                self._self_pairs | (has_obj[:, None, None] & self._mutual_pairs))
            pen = penetration_loss(state.centres, state.radii, state.rotations, pairs="both",
                                   pair_mask=pair_mask, validate=False) / N_SURFACE_SAMPLES
            terms["penetration"] = _masked_mean(pen, has_hand)
        else:
            terms["penetration"] = beta.new_zeros(())

        # --- stage 2 (Eq. 5) ------------------------------------------------------------------
        if self.stage == 2:
            ok = flag["object_pose"] & _finite(g["phi"], 1)
            err = ((phi - _clean(g["phi"], ok)) * self._phi_scale.to(phi.dtype)).square().sum(-1)
            terms["phi"] = _masked_mean(err, ok)
            terms["projection"] = self._projection(state, g, flag, palm, palm_ok)

        w = dataclasses.asdict(self.weights)
        total = sum(w[k] * terms[k] for k in self.terms)
        terms["total"] = total
        return total, terms

    # ------------------------------------------------------------------------------------------
    def _point_maps(self, out, g, flag, palm, palm_ok):
        """Heatmap (MSE to gaussians) and Z-map (L1 at the GT point) terms of L_2D."""
        heat, zmap = _float(out["heatmaps"]), _float(out["zmaps"])
        size = self.heatmap_size
        if heat.shape[-2:] != (size, size) or zmap.shape[-2:] != (size, size):
            raise ValueError(f"StageLoss: heatmaps and zmaps must be {size}x{size}, got "
                             f"{tuple(heat.shape)} and {tuple(zmap.shape)}")
        pts = torch.cat((g["joints_2d"], g["object_centre_2d"][:, None]), 1)  # (B, 22, 2)
        n = pts.shape[1]
        is_hand = torch.arange(n, device=pts.device) < _N_HAND_POINTS
        ok2d = torch.where(is_hand, flag["hand_2d"][:, None], flag["object_pose"][:, None])
        ok2d = ok2d & _finite(pts, 2)
        pts = _clean(pts, ok2d)
        with torch.no_grad():
            target = gaussian_heatmaps(pts, ok2d, size, self.image_size, self.heatmap_sigma)
        err = (heat - target).square().sum((-1, -2)) / gaussian_energy(self.heatmap_sigma)
        heat_term = _masked_mean(err, ok2d)

        # Z relative to the palm centre [m]: hand joints (hand_3d) and the object centre.
        z3d = torch.cat((g["joints_3d"][..., 2], g["object_centre_3d"][:, None, 2]), 1)
        ok3d = torch.where(is_hand, flag["hand_3d"][:, None], flag["object_pose"][:, None])
        okz = ok3d & ok2d & palm_ok[:, None] & torch.isfinite(z3d)
        target_z = _clean(z3d, okz) - palm[:, None, 2]
        read = sample_maps(zmap, pts, self.image_size)
        zmap_term = _masked_mean((read - target_z).abs() * CM_PER_M, okz)
        return heat_term, zmap_term

    def _mask_heads(self, out, batch, flag, dtype):
        """BCE of the mask logits vs the GT masks area-downsampled to the head's grid."""
        losses, oks = [], []
        for key in ("hand_mask", "object_mask"):
            logits = _float(out[key])[:, 0]  # (B, H, W)
            gt = batch[key].to(device=logits.device, dtype=dtype)
            gt = F.adaptive_avg_pool2d(gt[:, None], logits.shape[-2:])[:, 0]
            bce = F.binary_cross_entropy_with_logits(logits, gt, reduction="none")
            losses.append(bce.mean((-1, -2)))
            oks.append(flag[key])
        return _masked_mean(torch.stack(losses, 1), torch.stack(oks, 1))

    def _projection(self, state, g, flag, palm, palm_ok):
        """|Pi(S) - Pi(S*)|^2 of Eq. 5, hand and object masks separately.

        Camera: one weak perspective ``(s, t)`` per sample applied to both the predicted and
        the GT ellipsoids, in the palm-relative frame (the network's output frame). It is
        fitted to the GT palm-relative 3D joints and GT 2D joints (ground truth only, so it
        carries no gradient; fitting it to the prediction instead would let the network
        shrink the loss by distorting the camera). Hand samples whose fit fails (no joints)
        take the tangent camera at the GT palm centre (``f / z_palm``, ``t`` = its image).
        Object-only samples (no palm centre) use the tangent camera at the object centre
        (``f / z``, ``t`` = ``object_centre_2d``) in an object-centred frame, where the
        predicted object is drawn at the GT object's position: its palm-relative offset is
        unobservable there, so only its radii and orientation are supervised.
        """
        B = palm.shape[0]
        dev, dtype = palm.device, palm.dtype
        # GT ellipsoids, NaN-free (absent ones become a small sphere, masked below).
        ell_ok = _finite(g["centres"], 2) & _finite(g["radii"], 2) & _finite(g["rotations"], 2)
        eye = torch.eye(3, dtype=dtype, device=dev)
        c_gt = _clean(g["centres"], ell_ok)
        r_gt = torch.where(ell_ok[..., None], _clean(g["radii"], ell_ok), _DUMMY_RADIUS)
        rot_gt = torch.where(ell_ok[..., None, None], _clean(g["rotations"], ell_ok), eye)

        # Hand camera: fit to GT joints, else tangent at the palm.
        ok_j = (flag["hand_3d"] & flag["hand_2d"] & palm_ok)[:, None]
        ok_j = ok_j & _finite(g["joints_3d"], 2) & _finite(g["joints_2d"], 2)
        s_fit, t_fit, ok_fit = fit_weak_perspective(
            _clean(g["joints_3d"], ok_j) - palm[:, None], _clean(g["joints_2d"], ok_j), ok_j)
        K = _clean(g["K"], _finite(g["K"], 1))
        palm_px = (K @ palm[:, :, None])[:, :, 0]
        palm_px = palm_px[:, :2] / torch.where(palm_ok, palm_px[:, 2], 1.0)[:, None]
        s_palm, t_palm, ok_palm = weak_perspective_from_depth(K, palm[:, 2], palm_px)
        ok_palm = ok_palm & palm_ok
        s_hand = torch.where(ok_fit, s_fit, s_palm)
        t_hand = torch.where(ok_fit[:, None], t_fit, t_palm)
        ok_hand = ok_fit | ok_palm

        # Object-only camera, object-centred frame.
        obj_ok = flag["object_pose"] & _finite(g["object_centre_3d"], 1) \
            & _finite(g["object_centre_2d"], 1) & ell_ok[:, OBJECT]
        obj_c = _clean(g["object_centre_3d"], obj_ok)
        s_obj, t_obj, ok_obj = weak_perspective_from_depth(
            K, obj_c[:, 2], _clean(g["object_centre_2d"], obj_ok))
        obj_frame = obj_ok & ~palm_ok  # object-only samples
        s = torch.where(obj_frame, s_obj, s_hand)
        t = torch.where(obj_frame[:, None], t_obj, t_hand)
        origin = torch.where(obj_frame[:, None], obj_c, palm)
        c_gt = c_gt - origin[:, None]

        ok_h = flag["hand_ellipsoids"] & palm_ok & ok_hand & ell_ok[:, 1:].all(1)
        ok_o = obj_ok & torch.where(obj_frame, ok_obj, palm_ok & ok_hand)

        pred_obj_c = torch.where(obj_frame[:, None], c_gt[:, OBJECT].detach(),
                                 state.centres[:, OBJECT])
        kw = dict(size=self.heatmap_size, image_size=self.image_size, sigma=self.mask_sigma)
        hand = slice(1, N_ELLIPSOIDS)
        pred_h = project_masks(state.centres[:, hand], state.radii[:, hand],
                               state.rotations[:, hand], s, t, chunk=self.projection_chunk, **kw)
        pred_o = project_masks(pred_obj_c[:, None], state.radii[:, OBJECT, None],
                               state.rotations[:, OBJECT, None], s, t, chunk=None, **kw)
        with torch.no_grad():
            gt_h = project_masks(c_gt[:, hand], r_gt[:, hand], rot_gt[:, hand], s, t, chunk=None,
                                 **kw)
            gt_o = project_masks(c_gt[:, OBJECT, None], r_gt[:, OBJECT, None],
                                 rot_gt[:, OBJECT, None], s, t, chunk=None, **kw)
        err = []
        for pred, gt in ((pred_h, gt_h), (pred_o, gt_o)):
            area = gt.sum((-1, -2)).clamp(min=1.0)
            err.append((pred - gt).square().sum((-1, -2)) / area)
        assert err[0].shape == (B,)
        return _masked_mean(torch.stack(err, 1), torch.stack((ok_h, ok_o), 1))
