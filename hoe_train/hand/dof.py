"""Joint parameterisations for the sampler: the Euler form vartheta (paper Sec. 3.2).

``vartheta`` (B, 3 + n) holds the hand root's rotation as intrinsic XYZ Euler angles [rad]
followed by n local hinge angles [rad], n = 45 (three hinges per joint) or n = 20 (the anatomical
form: flexion on all 15 joints, spread on the four finger MCPs and the thumb CMC). So
``|vartheta|`` is 48 or 23 as in the paper. A joint's hinges act in the order flexion (local y),
spread (local z), twist (local x): its rotation relative to rest is
``Ry(flex) @ Rz(spread) @ Rx(twist)``, intrinsic "yzx", with absent hinges at zero, and the
generated URDF puts its hinges in series in the same order. Flexion comes first because it is the
one angle that exceeds 90 degrees (the PIP flexes to 110): an Euler angle in the middle position
is confined to [-pi/2, pi/2], the outer two are not.

``theta -> vartheta`` is exact for 45 DoF (away from gimbal lock, |spread| = pi/2); for 20 DoF
it projects: the twist and the spread where there is none are dropped, and with ``clamp=True``
the angles are clipped to the anatomical limits. ``vartheta -> theta`` is exact for both.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch

from ..constant_cache import constant_cache
from ..geometry.rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler,
)
from .topology import LINK_NAMES, MCP_LINKS, N_LINKS

__all__ = [
    "Hinge",
    "hinges",
    "joint_limits",
    "vartheta_dim",
    "vartheta_to_theta",
    "vartheta_to_matrices",
    "theta_to_vartheta",
    "clamp_vartheta",
    "ROOT_HINGES",
]

AXES = "xyz"
ROOT_ORDER = "xyz"  # intrinsic Euler order of the root rotation
JOINT_ORDER = "yzx"  # intrinsic Euler order of every finger joint: flexion, spread, twist


class Hinge(NamedTuple):
    """One revolute DoF: on ``link`` about its local ``axis`` (0 x, 1 y, 2 z), limits [rad]."""

    name: str
    link: int
    axis: int
    lower: float
    upper: float


# Anatomical limits [rad] of the 20-DoF form: (flexion lower, upper), (spread lower, upper).
# Positive flexion curls towards the palm; positive spread turns towards the thumb side.
_FINGER_LIMITS = {
    1: ((-0.35, 1.60), (-0.35, 0.35)),  # MCP
    2: ((-0.10, 1.90), None),  # PIP
    3: ((-0.20, 1.40), None),  # DIP
}
_THUMB_LIMITS = {
    1: ((-0.60, 1.00), (-0.60, 0.80)),  # CMC
    2: ((-0.30, 1.00), None),  # MCP
    3: ((-0.35, 1.40), None),  # IP
}

ROOT_HINGES: tuple[Hinge, ...] = tuple(
    Hinge(f"root_r{a}", 0, i, -math.pi, math.pi) for i, a in enumerate(AXES)
)


@functools.lru_cache(maxsize=2)
def hinges(dof: int) -> tuple[Hinge, ...]:
    """The local hinges of the ``dof``-form (20 or 45), ordered by link then axis."""
    _check_dof(dof)
    out = []
    for link in range(1, N_LINKS):
        seg = (link - 1) % 3 + 1
        limits = (_THUMB_LIMITS if link >= 13 else _FINGER_LIMITS)[seg]
        name = LINK_NAMES[link]
        if dof == 45:
            # Unconstrained but for the Euler range: the middle angle (spread) is +-pi/2.
            out += [Hinge(f"{name}_r{a}", link, AXES.index(a), -lim, lim)
                    for a, lim in zip(JOINT_ORDER, (math.pi, math.pi / 2, math.pi), strict=True)]
            continue
        out.append(Hinge(f"{name}_ry", link, 1, *limits[0]))
        if link in MCP_LINKS:
            out.append(Hinge(f"{name}_rz", link, 2, *limits[1]))
    return tuple(out)


def _check_dof(dof: int) -> None:
    if dof not in (20, 45):
        raise ValueError(f"dof must be 20 (anatomical) or 45 (three hinges per joint), got {dof}")


def vartheta_dim(dof: int) -> int:
    """``|vartheta|`` = 3 root angles + ``dof`` local hinges (23 or 48)."""
    _check_dof(dof)
    return 3 + dof


def joint_limits(dof: int, *, dtype=torch.float32, device=None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper limits (3 + dof,) [rad] of vartheta; the root only to [-pi, pi]."""
    lo, hi = _limits(dof, dtype, torch.device("cpu") if device is None else torch.device(device))
    return lo.clone(), hi.clone()  # a device copy, not a host-to-device one


@constant_cache(maxsize=16)
def _limits(dof: int, dtype: torch.dtype, device: torch.device):
    hs = ROOT_HINGES + hinges(dof)
    return (torch.tensor([h.lower for h in hs], dtype=dtype, device=device),
            torch.tensor([h.upper for h in hs], dtype=dtype, device=device))


@constant_cache(maxsize=16)
def _device_index(dof: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor,
                                                          torch.Tensor]:
    """:func:`_index` on ``device``: (flat slot in the (15 * 3) Euler buffer, link - 1, slot)."""
    links, slots = _index(dof)
    return tuple(torch.as_tensor(a, device=device) for a in ((links - 1) * 3 + slots,
                                                             links - 1, slots))


@functools.lru_cache(maxsize=2)
def _index(dof: int) -> tuple[np.ndarray, np.ndarray]:
    hs = hinges(dof)
    # Each hinge's slot among its joint's three Euler angles (in JOINT_ORDER).
    slots = [JOINT_ORDER.index(AXES[h.axis]) for h in hs]
    return np.array([h.link for h in hs]), np.array(slots)


def _check_vartheta(vartheta: torch.Tensor, dof: int) -> None:
    if vartheta.ndim != 2 or vartheta.shape[1] != vartheta_dim(dof):
        raise ValueError(
            f"vartheta must have shape (B, {vartheta_dim(dof)}) for dof={dof}, "
            f"got {tuple(vartheta.shape)}"
        )


def vartheta_to_matrices(vartheta: torch.Tensor, dof: int) -> torch.Tensor:
    """vartheta (B, 3 + dof) [rad] -> the 16 joint rotations (B, 16, 3, 3), ``exp(theta_k)``
    (for :meth:`HandModel.pose <hoe_train.hand.model.HandModel.pose>`)."""
    _check_vartheta(vartheta, dof)
    flat = _device_index(dof, vartheta.device)[0]
    # Scatter into a flat (B, 15 * 3) buffer out of place, so autograd reaches vartheta.
    euler = vartheta.new_zeros(vartheta.shape[0], (N_LINKS - 1) * 3).index_copy(
        1, flat, vartheta[:, 3:]).view(-1, N_LINKS - 1, 3)
    root = euler_to_matrix(vartheta[:, None, :3], ROOT_ORDER)
    return torch.cat((root, euler_to_matrix(euler, JOINT_ORDER)), 1)


def vartheta_to_theta(vartheta: torch.Tensor, dof: int) -> torch.Tensor:
    """vartheta (B, 3 + dof) [rad] -> theta (B, 16, 3) axis-angle [rad] (exact)."""
    return matrix_to_axis_angle(vartheta_to_matrices(vartheta, dof))


def theta_to_vartheta(theta: torch.Tensor, dof: int, *, clamp: bool = True) -> torch.Tensor:
    """theta (B, 16, 3) [rad] -> vartheta (B, 3 + dof) [rad].

    Exact for dof=45 away from gimbal lock; for dof=20 a projection onto the anatomical hinges,
    clipped to their limits when ``clamp`` (see the module docstring).
    """
    if theta.ndim != 3 or tuple(theta.shape[1:]) != (N_LINKS, 3):
        raise ValueError(f"theta must have shape (B, 16, 3), got {tuple(theta.shape)}")
    mats = axis_angle_to_matrix(theta)
    root = matrix_to_euler(mats[:, 0], ROOT_ORDER)
    euler = matrix_to_euler(mats[:, 1:], JOINT_ORDER)
    _, link, slot = _device_index(dof, euler.device)
    out = torch.cat((root, euler[:, link, slot]), 1)
    return clamp_vartheta(out, dof) if clamp else out


def clamp_vartheta(vartheta: torch.Tensor, dof: int) -> torch.Tensor:
    """vartheta (B, 3 + dof) clipped to :func:`joint_limits`."""
    _check_vartheta(vartheta, dof)
    lo, hi = joint_limits(dof, dtype=vartheta.dtype, device=vartheta.device)
    return torch.maximum(torch.minimum(vartheta, hi), lo)
