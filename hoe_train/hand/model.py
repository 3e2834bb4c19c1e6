"""The hand-object state S(beta, theta, phi) of paper Eq. 2: 17 posed ellipsoids and 21 joints.

Parameters (batched, any float dtype, differentiable):
- ``beta``  (B, 16, 3): per-link log-radius offsets, ``r_k = r_bar_k * exp(beta_k)``. The paper
  writes the offset additively (``delta r``); the log form is the same to first order
  (``delta r ~ r_bar * beta``), reproduces the template at zero and keeps every radius positive
  for any network output.
- ``theta`` (B, 16, 3): per-link axis-angle offsets [rad] in the link's local frame, relative to
  its rest orientation: ``R_k = R_parent @ rest_k @ exp(theta_k)``. ``theta_0`` (the palm) is the
  global orientation of the hand in the output frame.
- ``phi``   (B, 9): the object's ``(delta r_0, delta a_0, delta c_0)`` relative to the palm E_1:
  radii ``r_palm * exp(delta r_0)``, rotation ``R_palm @ exp(delta a_0)``, centre
  ``c_palm + R_palm @ (object_offset + delta c_0)`` [m]. Relative to the posed palm, so a rigid
  motion of the hand carries the object with it.

Output frame: the palm centre at the origin (plus an optional ``translation``), axes those of
the frame ``theta_0`` rotates into (the camera frame for network predictions). Joints: each
finger link's joint lies on its parent's surface at ``attach`` and on its own at ``anchor`` (see
``template.py``), so the links stay connected whatever beta and theta are.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from ..geometry.rotations import axis_angle_to_matrix
from .template import HandTemplate, default_template
from .topology import N_LINKS, OPENPOSE_FROM_MANO21, TIP_LINKS

__all__ = ["EllipsoidState", "HandModel", "PHI_DIM"]

PHI_DIM = 9


class EllipsoidState(NamedTuple):
    """Posed ellipsoids and joints; index 0 is the object, 1..16 the hand links (MANO order).

    centres (B, 17, 3) [m]; radii (B, 17, 3) [m]; rotations (B, 17, 3, 3) local-to-output;
    joints (B, 21, 3) [m], OpenPose order.
    """

    centres: torch.Tensor
    radii: torch.Tensor
    rotations: torch.Tensor
    joints: torch.Tensor

    @property
    def hand(self) -> EllipsoidState:
        """The 16 hand links only (joints unchanged)."""
        return EllipsoidState(
            self.centres[:, 1:], self.radii[:, 1:], self.rotations[:, 1:], self.joints
        )


def _check(name: str, value: torch.Tensor, shape: tuple[int, ...]) -> None:
    if value.ndim != len(shape) + 1 or tuple(value.shape[1:]) != shape:
        raise ValueError(f"HandModel: {name} must have shape (B, {', '.join(map(str, shape))}), "
                         f"got {tuple(value.shape)}")


class HandModel(nn.Module):
    """Forward map S(beta, theta, phi) -> :class:`EllipsoidState` (paper Eq. 2).

    The template is held as float64 buffers (``.to(device)`` moves them with the module) and
    cast to the inputs' dtype at every call, so one model serves float32 and float64 inputs.
    """

    def __init__(self, template: HandTemplate | None = None) -> None:
        super().__init__()
        self.template = template or default_template()
        t = self.template
        for key in ("radii", "rest_rotations", "attach", "anchor", "object_offset"):
            self.register_buffer(key, torch.tensor(getattr(t, key)), persistent=False)
        # Output joint k is row _openpose[k] of [wrist, joints of links 1..15, tips in finger
        # order (index, middle, pinky, ring, thumb)]: the MANO+tips ids 16..20 (thumb, index,
        # middle, ring, pinky tips) map to rows 16 + finger.
        finger_of_tip = {link: f for f, link in enumerate((3, 6, 9, 12, 15))}
        rows = [k if k < N_LINKS else N_LINKS + finger_of_tip[TIP_LINKS[k - N_LINKS]]
                for k in OPENPOSE_FROM_MANO21]
        self.register_buffer("_openpose", torch.tensor(rows), persistent=False)

    def _buffers_like(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        kw = {"dtype": x.dtype, "device": x.device}
        return tuple(getattr(self, k).to(**kw) for k in
                     ("radii", "rest_rotations", "attach", "anchor", "object_offset"))

    def zeros(self, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Zero (beta, theta, phi) for ``batch`` samples: the template state."""
        kw = {"dtype": torch.get_default_dtype(), "device": self.radii.device}
        return (torch.zeros(batch, N_LINKS, 3, **kw), torch.zeros(batch, N_LINKS, 3, **kw),
                torch.zeros(batch, PHI_DIM, **kw))

    def forward(
        self,
        beta: torch.Tensor,
        theta: torch.Tensor,
        phi: torch.Tensor | None = None,
        *,
        translation: torch.Tensor | None = None,
    ) -> EllipsoidState:
        """beta (B, 16, 3), theta (B, 16, 3) [rad], phi (B, 9) or None (zeros), translation
        (B, 3) [m] or None (palm centre at the origin). Returns the posed state."""
        _check("beta", beta, (N_LINKS, 3))
        _check("theta", theta, (N_LINKS, 3))
        if beta.shape[0] != theta.shape[0]:
            raise ValueError(f"HandModel: beta has batch {beta.shape[0]}, theta {theta.shape[0]}")
        batch = beta.shape[0]
        if phi is None:
            phi = beta.new_zeros(batch, PHI_DIM)
        _check("phi", phi, (PHI_DIM,))
        # One Rodrigues call for the 16 joints and the object's offset rotation.
        mats = axis_angle_to_matrix(torch.cat((theta, phi[:, None, 3:6]), 1))  # (B, 17, 3, 3)
        return self._pose(beta, mats[:, :N_LINKS], mats[:, N_LINKS], phi, translation)

    def pose(self, beta: torch.Tensor, joint_rotations: torch.Tensor,
             phi: torch.Tensor | None = None, *,
             translation: torch.Tensor | None = None) -> EllipsoidState:
        """:meth:`forward` with the 16 joint rotations given as matrices (B, 16, 3, 3) (each
        ``exp(theta_k)``) instead of axis-angle: for callers that build them from another
        parameterisation (e.g. the hinge angles of :mod:`hoe_train.hand.dof`), which would
        otherwise convert to axis-angle only for this to convert back."""
        _check("beta", beta, (N_LINKS, 3))
        _check("joint_rotations", joint_rotations, (N_LINKS, 3, 3))
        if beta.shape[0] != joint_rotations.shape[0]:
            raise ValueError(f"HandModel: beta has batch {beta.shape[0]}, joint_rotations "
                             f"{joint_rotations.shape[0]}")
        if phi is None:
            phi = beta.new_zeros(beta.shape[0], PHI_DIM)
        _check("phi", phi, (PHI_DIM,))
        return self._pose(beta, joint_rotations, axis_angle_to_matrix(phi[:, 3:6]), phi,
                          translation)

    def _pose(self, beta, joint_rots, obj_offset_rot, phi, translation) -> EllipsoidState:
        batch = beta.shape[0]
        t_radii, t_rest, t_attach, t_anchor, t_offset = self._buffers_like(beta)
        radii = t_radii * torch.exp(beta)  # (B, 16, 3)
        local = t_rest @ joint_rots

        palm_rot = local[:, 0]
        palm_ctr = beta.new_zeros(batch, 3) if translation is None else translation
        wrist = palm_ctr + _apply(palm_rot, radii[:, 0] * t_attach[0])
        # Links 1..15 are finger-major in MANO order (five fingers of three segments), so the
        # tree is walked as three steps over all five fingers at once.
        seg_local = local[:, 1:].view(batch, 5, 3, 3, 3)
        seg_radii = radii[:, 1:].view(batch, 5, 3, 3)
        attach, anchor = t_attach[1:].view(5, 3, 3), t_anchor[1:].view(5, 3, 3)
        joint = palm_ctr[:, None] + _apply(palm_rot[:, None], radii[:, :1] * attach[:, 0])
        rot = palm_rot[:, None]
        rots, ctrs, jnts = [], [], []
        for seg in range(3):
            rot = rot @ seg_local[:, :, seg]  # (B, 5, 3, 3)
            ctr = joint - _apply(rot, seg_radii[:, :, seg] * anchor[:, seg])
            rots.append(rot)
            ctrs.append(ctr)
            jnts.append(joint)
            if seg < 2:
                joint = ctr + _apply(rot, seg_radii[:, :, seg] * attach[:, seg + 1])
        tips = ctr + rot[..., :, 0] * seg_radii[:, :, 2, :1]  # the distal links' far poles
        rotations = torch.cat((palm_rot[:, None], torch.stack(rots, 2).view(batch, 15, 3, 3)), 1)
        centres = torch.cat((palm_ctr[:, None], torch.stack(ctrs, 2).view(batch, 15, 3)), 1)
        all_joints = torch.cat((wrist[:, None], torch.stack(jnts, 2).view(batch, 15, 3), tips), 1)
        joints = all_joints[:, self._openpose]

        obj_radii = radii[:, 0] * torch.exp(phi[:, 0:3])
        obj_rot = palm_rot @ obj_offset_rot
        obj_ctr = palm_ctr + _apply(palm_rot, t_offset + phi[:, 6:9])
        return EllipsoidState(
            torch.cat((obj_ctr[:, None], centres), 1),
            torch.cat((obj_radii[:, None], radii), 1),
            torch.cat((obj_rot[:, None], rotations), 1),
            joints,
        )


def _apply(rot: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors: rot (..., 3, 3) @ v (..., 3) -> (..., 3)."""
    return (rot @ v[..., None])[..., 0]
