"""The kinematic tree of one personalised hand: the single description that the URDF (and so
pytorch-kinematics) and the physics scene are generated from.

Link frames: the palm's frame sits at the palm centre; every other link's frame sits at its
joint (on the parent's surface), axes along the link's ellipsoid axes. A link's joint origin is
given in its parent's frame; its hinges rotate about the axes of that joint frame in the order
x, y, z (see ``dof.py``); its ellipsoid centre is offset from its own frame by
``ellipsoid_offset``. Everything is in metres and radians, and follows from the template and one
beta, so that :class:`~hoe_train.hand.model.HandModel` and this tree pose the same hand.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .dof import ROOT_HINGES, Hinge, hinges
from .template import HandTemplate, default_template
from .topology import LINK_NAMES, N_LINKS, PARENTS, TIP_LINKS

__all__ = ["LinkSpec", "HandTree", "hand_tree", "HAND_DENSITY"]

HAND_DENSITY = 1050.0  # kg/m^3, soft tissue and bone (used for the links' mass and inertia)


@dataclasses.dataclass(frozen=True)
class LinkSpec:
    """One link of the tree.

    parent: parent link index (-1 for the palm); joint_xyz (3,) [m] and joint_rotation (3, 3):
    the joint frame in the parent's frame; hinges: the revolute DoF of the joint, in order;
    radii (3,) [m]; ellipsoid_offset (3,) [m] in the link frame; mass [kg]; inertia (3,) [kg m^2]
    about the ellipsoid's principal axes (the link's axes) at its centre.
    """

    name: str
    parent: int
    joint_xyz: np.ndarray
    joint_rotation: np.ndarray
    hinges: tuple[Hinge, ...]
    radii: np.ndarray
    ellipsoid_offset: np.ndarray
    mass: float
    inertia: np.ndarray


@dataclasses.dataclass(frozen=True)
class HandTree:
    """All 16 links (MANO order), the wrist and the five fingertips as fixed points.

    wrist: (3,) [m] in the palm frame; tips: five (link, point (3,) [m] in that link's frame) in
    the MANO+tips order (thumb, index, middle, ring, pinky); root_hinges: the root rotation
    (intrinsic XYZ), applied to the palm before every other joint.
    """

    links: tuple[LinkSpec, ...]
    wrist: np.ndarray
    tips: tuple[tuple[int, np.ndarray], ...]
    root_hinges: tuple[Hinge, ...]
    dof: int


def _as_beta(beta) -> np.ndarray:
    if beta is None:
        return np.zeros((N_LINKS, 3))
    arr = np.asarray(beta.detach().cpu() if hasattr(beta, "detach") else beta, dtype=np.float64)
    if arr.shape != (N_LINKS, 3):
        raise ValueError(f"hand_tree: beta must have shape (16, 3) for one hand, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("hand_tree: beta contains NaN or inf")
    return arr


def hand_tree(beta=None, *, template: HandTemplate | None = None, dof: int = 20) -> HandTree:
    """The personalised tree for one hand: beta (16, 3) log-radius offsets (None: template)."""
    t = template or default_template()
    radii = t.radii * np.exp(_as_beta(beta))
    offsets = np.zeros((N_LINKS, 3))  # ellipsoid centre in each link frame
    offsets[1:] = -radii[1:] * t.anchor[1:]
    per_link: dict[int, list[Hinge]] = {k: [] for k in range(N_LINKS)}
    for h in hinges(dof):
        per_link[h.link].append(h)
    links = []
    for k in range(N_LINKS):
        p = PARENTS[k]
        if p < 0:
            xyz = np.zeros(3)
        else:
            # The joint on the parent's surface, from the parent's frame origin.
            xyz = offsets[p] + radii[p] * t.attach[k]
        a, b, c = radii[k]
        mass = HAND_DENSITY * 4.0 / 3.0 * np.pi * a * b * c
        inertia = mass / 5.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
        links.append(LinkSpec(LINK_NAMES[k], p, xyz, t.rest_rotations[k].copy(),
                              tuple(per_link[k]), radii[k], offsets[k], float(mass), inertia))
    tips = tuple((k, offsets[k] + radii[k] * np.array([1.0, 0.0, 0.0])) for k in TIP_LINKS)
    return HandTree(tuple(links), radii[0] * t.attach[0], tips, ROOT_HINGES, dof)
