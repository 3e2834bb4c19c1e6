"""Posed ellipsoids -> (beta, theta, phi): the inverse of :class:`~hoe_train.hand.model.HandModel`.

Used to turn ellipsoids fitted to mesh segments (paper Sec. 3.1, "Mesh conversion") into ground
truth. An ellipsoid's (radii, rotation) is one of 24 equivalent descriptions (paper Eq. 1's
non-uniqueness), so each link is first brought to the description nearest to its template,
posed under the already-solved parent (``R_parent @ rest_k``, i.e. theta_k = 0): the unique
(beta, theta) closest to the template. The tree is solved top-down from the palm, whose own
reference is either given or estimated from where the fingers and the thumb are.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..geometry.fitting import disambiguate_axes
from ..geometry.rotations import matrix_to_axis_angle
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
    if (radii <= 0).any():
        raise ValueError("state_from_ellipsoids: every radius must be > 0")
    model = model or HandModel().to(dtype=centres.dtype, device=centres.device)
    has_object = centres.shape[1] == N_LINKS + 1
    h = slice(1, None) if has_object else slice(None)
    c, r, rot = centres[:, h], radii[:, h].clone(), rotations[:, h].clone()
    batch = c.shape[0]
    tmpl_r = model.radii.expand(batch, -1, -1)
    rest = model.rest_rotations

    ref = palm_reference_rotation(c) if palm_rotation is None else palm_rotation
    r[:, 0], rot[:, 0] = disambiguate_axes(r[:, 0], rot[:, 0], tmpl_r[:, 0], ref)
    for level in LEVELS:
        idx = list(level)
        expect = rot[:, [PARENTS[k] for k in idx]] @ rest[idx]
        r[:, idx], rot[:, idx] = disambiguate_axes(r[:, idx], rot[:, idx], tmpl_r[:, idx], expect)

    beta = torch.log(r / tmpl_r)
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device).expand(batch, 1, 3, 3)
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
        phi[:, 6:9] = local_c - model.object_offset
    posed = model(beta, theta, phi, translation=translation)
    error = (posed.centres[:, 1:] - c).norm(dim=-1)
    return InverseResult(beta, theta, phi, translation, error)
