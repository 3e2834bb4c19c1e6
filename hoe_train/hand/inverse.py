"""Posed ellipsoids -> (beta, theta, phi): the inverse of :class:`~hoe_train.hand.model.HandModel`.

Used to turn ellipsoids fitted to mesh segments (paper Sec. 3.1, "Mesh conversion") into ground
truth. An ellipsoid's (radii, rotation) is one of 24 equivalent descriptions (paper Eq. 1's
non-uniqueness), so each link is brought to the description that makes it the hand link nearest
to its template: the tree is solved top-down from the palm, and for link k each candidate is
scored by

- its rotation away from ``R_parent @ rest_k`` (the link at theta_k = 0), squared [rad^2];
- its log-radii away from the template's, squared;
- how far its own joint point (``anchor``) lies from the joint on the parent, in units of the
  link's smallest template radius, squared and weighted by ten, so that this term decides
  whenever it can: for connected input only the four descriptions with the bone along local x
  and the proximal pole on the joint score near zero. Without it a finger flexed far would be
  read with swapped or reversed axes (an ellipsoid is symmetric under a half turn about any
  axis, and only connectivity tells its proximal end from its distal one); among those four the
  rotation and radius terms choose.

The palm's reference is given, or estimated from where the fingers and the thumb are.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..geometry.fitting import disambiguate_axes, equivalent_axes
from ..geometry.rotations import matrix_to_axis_angle, rotation_angle
from .model import HandModel
from .topology import LEVELS, N_LINKS, PARENTS

__all__ = ["InverseResult", "state_from_ellipsoids", "palm_reference_rotation"]


class InverseResult(NamedTuple):
    """beta (B, 16, 3); theta (B, 16, 3) [rad]; phi (B, 9) (zeros without an object);
    translation (B, 3) [m], the palm centre; centre_error (B, 16) [m]: distance between each
    given link centre and the centre the model places it at from (beta, theta), which is large
    when the input ellipsoids are not a connected hand."""

    beta: torch.Tensor
    theta: torch.Tensor
    phi: torch.Tensor
    translation: torch.Tensor
    centre_error: torch.Tensor


def _orthonormal(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    x = x / x.norm(dim=-1, keepdim=True)
    y = y - x * (x * y).sum(-1, keepdim=True)
    y = y / y.norm(dim=-1, keepdim=True)
    return torch.stack((x, y, torch.cross(x, y, dim=-1)), -1)


def palm_reference_rotation(centres: torch.Tensor) -> torch.Tensor:
    """A palm orientation (B, 3, 3) estimated from the 16 hand link centres (B, 16, 3) [m]:
    +x towards the four fingers' proximal segments, +y towards the thumb's first segment."""
    palm = centres[:, 0]
    fingers = centres[:, [1, 4, 7, 10]].mean(1) - palm
    thumb = centres[:, 13] - palm
    return _orthonormal(fingers, thumb)


_GAP_WEIGHT = 10.0


def _pick_connected(c, r, rot, ref_rot, tmpl_r, joint, anchor):
    """Per link, the equivalent description with the lowest score (module docstring).

    c, r (B, n, 3); rot, ref_rot (B, n, 3, 3); tmpl_r (B, n, 3); joint (B, n, 3) the joint on
    the parent; anchor (n, 3). Returns (r', rot') (B, n, 3) and (B, n, 3, 3).
    """
    q = equivalent_axes().to(rot)  # (24, 3, 3)
    cand_rot = rot[:, :, None] @ q  # (B, n, 24, 3, 3)
    cand_r = (r[:, :, None, :, None] * q.abs()).sum(-2)  # r'_j = r_perm(j)
    angle = rotation_angle(ref_rot[:, :, None].expand_as(cand_rot), cand_rot)
    log_r = torch.log(cand_r / tmpl_r[:, :, None]).square().sum(-1)
    own_joint = c[:, :, None] + (cand_rot @ (cand_r * anchor[:, None])[..., None])[..., 0]
    scale = tmpl_r.min(-1).values[:, :, None]
    gap = ((own_joint - joint[:, :, None]).norm(dim=-1) / scale).square()
    best = (angle.square() + log_r + _GAP_WEIGHT * gap).argmin(-1)  # (B, n)
    take = best[..., None, None]
    return (cand_r.gather(2, take.expand(*best.shape, 1, 3))[:, :, 0],
            cand_rot.gather(2, take[..., None].expand(*best.shape, 1, 3, 3))[:, :, 0])


def state_from_ellipsoids(
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    *,
    model: HandModel | None = None,
    palm_rotation: torch.Tensor | None = None,
) -> InverseResult:
    """centres (B, E, 3) [m], radii (B, E, 3) [m], rotations (B, E, 3, 3) with E = 16 (hand links
    in MANO order) or E = 17 (object first, as in :class:`EllipsoidState`). ``palm_rotation``
    (B, 3, 3): a reference for the palm's axes (default: :func:`palm_reference_rotation`)."""
    if centres.ndim != 3 or centres.shape[1] not in (N_LINKS, N_LINKS + 1):
        raise ValueError(f"state_from_ellipsoids: centres must be (B, 16 or 17, 3), "
                         f"got {tuple(centres.shape)}")
    if radii.shape != centres.shape or rotations.shape != (*centres.shape, 3):
        raise ValueError(f"state_from_ellipsoids: radii {tuple(radii.shape)} and rotations "
                         f"{tuple(rotations.shape)} must match centres {tuple(centres.shape)}")
    if not (radii > 0).all():
        raise ValueError("state_from_ellipsoids: every radius must be > 0 (and not NaN)")
    model = model or HandModel().to(centres.device)
    kw = {"dtype": centres.dtype, "device": centres.device}
    tmpl_r, rest, attach, anchor, offset = (getattr(model, k).to(**kw) for k in (
        "radii", "rest_rotations", "attach", "anchor", "object_offset"))
    has_object = centres.shape[1] == N_LINKS + 1
    h = slice(1, None) if has_object else slice(None)
    c, r, rot = centres[:, h], radii[:, h].clone(), rotations[:, h].clone()
    batch = c.shape[0]
    tmpl_r = tmpl_r.expand(batch, -1, -1)

    ref = palm_reference_rotation(c) if palm_rotation is None else palm_rotation.to(**kw)
    r[:, 0], rot[:, 0] = disambiguate_axes(r[:, 0], rot[:, 0], tmpl_r[:, 0], ref)
    for level in LEVELS:
        idx = list(level)
        par = [PARENTS[k] for k in idx]
        joint = c[:, par] + (rot[:, par] @ (r[:, par] * attach[idx])[..., None])[..., 0]
        r[:, idx], rot[:, idx] = _pick_connected(c[:, idx], r[:, idx], rot[:, idx],
                                                 rot[:, par] @ rest[idx], tmpl_r[:, idx], joint,
                                                 anchor[idx])

    beta = torch.log(r / tmpl_r)
    eye = torch.eye(3, **kw).expand(batch, 1, 3, 3)
    parent_rot = torch.cat((eye, rot[:, list(PARENTS[1:])]), 1)
    theta = matrix_to_axis_angle((parent_rot @ rest).transpose(-1, -2) @ rot)
    translation = c[:, 0]

    phi = c.new_zeros(batch, 9)
    if has_object:
        palm_r, palm_rot = r[:, 0], rot[:, 0]
        obj_r, obj_rot = disambiguate_axes(radii[:, 0], rotations[:, 0], palm_r, palm_rot)
        phi[:, 0:3] = torch.log(obj_r / palm_r)
        phi[:, 3:6] = matrix_to_axis_angle(palm_rot.transpose(-1, -2) @ obj_rot)
        local_c = (palm_rot.transpose(-1, -2) @ (centres[:, 0] - translation)[..., None])[..., 0]
        phi[:, 6:9] = local_c - offset
    posed = model(beta, theta, phi, translation=translation)
    error = (posed.centres[:, 1:] - c).norm(dim=-1)
    return InverseResult(beta, theta, phi, translation, error)
