"""URDF of a personalised hand, and its forward kinematics through pytorch-kinematics.

The URDF is generated from :func:`~hoe_train.hand.tree.hand_tree` for any beta: a world link,
three prismatic root joints (the sampler's root translation t), the root rotation as three
hinges (intrinsic XYZ), then per joint one hinge per DoF (three for 45 DoF, one or two for 20),
with the dummy links that URDF needs between hinges in series. Each link carries its ellipsoid as
a scaled unit-sphere mesh (URDF has no ellipsoid primitive) and the solid ellipsoid's inertia;
the wrist and the fingertips are fixed child frames.

pytorch-kinematics is imported lazily: it pulls in matplotlib and costs seconds at import.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .dof import vartheta_dim
from .template import HandTemplate
from .topology import LINK_NAMES, N_LINKS, OPENPOSE_FROM_MANO21
from .tree import HandTree, hand_tree

__all__ = ["hand_urdf", "HandChain", "ChainPose", "UNIT_SPHERE_MESH", "ROOT_TRANSLATION_JOINTS"]

UNIT_SPHERE_MESH = Path(__file__).with_name("assets") / "unit_sphere.obj"
ROOT_TRANSLATION_JOINTS = ("root_tx", "root_ty", "root_tz")
_TIP_NAMES = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip")


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


def _origin(parent: ET.Element, xyz=(0.0, 0.0, 0.0), rot=None) -> None:
    rpy = (0.0, 0.0, 0.0) if rot is None else Rotation.from_matrix(rot).as_euler("xyz")
    ET.SubElement(parent, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))


def _joint(robot, name, kind, parent, child, *, xyz=(0, 0, 0), rot=None, axis=None, limits=None):
    j = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    _origin(j, xyz, rot)
    if axis is not None:
        ET.SubElement(j, "axis", xyz=_fmt(np.eye(3)[axis]))
    if limits is not None:
        ET.SubElement(j, "limit", lower=f"{limits[0]:.10g}", upper=f"{limits[1]:.10g}",
                      effort="10", velocity="10")


def _link(robot, name, spec=None) -> None:
    link = ET.SubElement(robot, "link", name=name)
    if spec is None:
        return
    inertial = ET.SubElement(link, "inertial")
    _origin(inertial, spec.ellipsoid_offset)
    ET.SubElement(inertial, "mass", value=f"{spec.mass:.10g}")
    ixx, iyy, izz = spec.inertia
    ET.SubElement(inertial, "inertia", ixx=f"{ixx:.10g}", iyy=f"{iyy:.10g}", izz=f"{izz:.10g}",
                  ixy="0", ixz="0", iyz="0")
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        _origin(el, spec.ellipsoid_offset)
        geom = ET.SubElement(el, "geometry")
        ET.SubElement(geom, "mesh", filename=UNIT_SPHERE_MESH.as_uri(), scale=_fmt(spec.radii))


def tree_urdf(tree: HandTree, *, name: str = "ellipsoid_hand") -> str:
    """The URDF text of ``tree`` (see the module docstring for its structure)."""
    robot = ET.Element("robot", name=name)
    _link(robot, "world")
    prev = "world"
    for i, jname in enumerate(ROOT_TRANSLATION_JOINTS):
        _link(robot, f"{jname}_link")
        _joint(robot, jname, "prismatic", prev, f"{jname}_link", axis=i, limits=(-1.0, 1.0))
        prev = f"{jname}_link"
    for n, h in enumerate(tree.root_hinges):
        child = "palm" if n == len(tree.root_hinges) - 1 else f"{h.name}_link"
        _link(robot, child, tree.links[0] if child == "palm" else None)
        _joint(robot, h.name, "revolute", prev, child, axis=h.axis, limits=(h.lower, h.upper))
        prev = child
    for k in range(1, N_LINKS):
        spec = tree.links[k]
        parent = LINK_NAMES[spec.parent]
        if not spec.hinges:
            raise ValueError(f"tree_urdf: link {spec.name} has no hinge")
        for n, h in enumerate(spec.hinges):
            last = n == len(spec.hinges) - 1
            child = spec.name if last else f"{h.name}_link"
            _link(robot, child, spec if last else None)
            first = n == 0
            _joint(robot, h.name, "revolute", parent, child,
                   xyz=spec.joint_xyz if first else (0, 0, 0),
                   rot=spec.joint_rotation if first else None,
                   axis=h.axis, limits=(h.lower, h.upper))
            parent = child
    _link(robot, "wrist")
    _joint(robot, "wrist_fixed", "fixed", "palm", "wrist", xyz=tree.wrist)
    for tip_name, (k, point) in zip(_TIP_NAMES, tree.tips, strict=True):
        _link(robot, tip_name)
        _joint(robot, f"{tip_name}_fixed", "fixed", LINK_NAMES[k], tip_name, xyz=point)
    ET.indent(robot)
    return ET.tostring(robot, encoding="unicode")


def hand_urdf(beta=None, *, template: HandTemplate | None = None, dof: int = 20) -> str:
    """URDF text of the hand personalised by beta (16, 3) (None: the template), 20 or 45 DoF."""
    return tree_urdf(hand_tree(beta, template=template, dof=dof))


@functools.lru_cache(maxsize=1)
def _pk():
    import pytorch_kinematics as pk

    return pk


class ChainPose(NamedTuple):
    """Poses from :class:`HandChain`: centres (B, 16, 3) [m], rotations (B, 16, 3, 3), radii
    (16, 3) [m] of the 16 links (MANO order) and joints (B, 21, 3) [m], OpenPose order."""

    centres: torch.Tensor
    rotations: torch.Tensor
    radii: torch.Tensor
    joints: torch.Tensor


class HandChain:
    """pytorch-kinematics chain of one personalised hand, posed by (vartheta, translation)."""

    def __init__(self, beta=None, *, template: HandTemplate | None = None, dof: int = 20,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> None:
        self.tree = hand_tree(beta, template=template, dof=dof)
        self.dof = dof
        self.urdf = tree_urdf(self.tree)
        self.chain = _pk().build_chain_from_urdf(self.urdf.encode()).to(dtype=dtype, device=device)
        names = list(self.chain.get_joint_parameter_names())
        ours = list(ROOT_TRANSLATION_JOINTS) + [h.name for h in self.tree.root_hinges]
        ours += [h.name for spec in self.tree.links for h in spec.hinges]
        if sorted(names) != sorted(ours):
            raise RuntimeError(f"HandChain: URDF joints {names} differ from the tree's {ours}")
        # Column of the chain's joint vector for each of ours: [t (3), vartheta (3 + dof)].
        self._order = torch.tensor([ours.index(n) for n in names], device=device)
        self._names = tuple(ours)
        self._frames = ["wrist", *LINK_NAMES[1:], *_TIP_NAMES]
        self._frame_idx = self.chain.get_frame_indices(*self._frames, *LINK_NAMES[:1])
        kw = {"dtype": dtype, "device": device}
        self.radii = torch.tensor(np.stack([s.radii for s in self.tree.links]), **kw)
        self._offsets = torch.tensor(np.stack([s.ellipsoid_offset for s in self.tree.links]), **kw)

    @property
    def joint_names(self) -> list[str]:
        """Names of [t (3), vartheta (3 + dof)] in order."""
        return list(self._names)

    def forward(self, vartheta: torch.Tensor, translation: torch.Tensor | None = None) -> ChainPose:
        """vartheta (B, 3 + dof) [rad], translation (B, 3) [m] or None -> :class:`ChainPose`."""
        if vartheta.ndim != 2 or vartheta.shape[1] != vartheta_dim(self.dof):
            raise ValueError(f"HandChain.forward: vartheta must be (B, {vartheta_dim(self.dof)}), "
                             f"got {tuple(vartheta.shape)}")
        if translation is None:
            translation = vartheta.new_zeros(vartheta.shape[0], 3)
        q = torch.cat((translation, vartheta), 1)[:, self._order]
        fk = self.chain.forward_kinematics(q, frame_indices=self._frame_idx)
        mats = {name: fk[name].get_matrix() for name in (*self._frames, "palm")}
        link_t = torch.stack([mats[n] for n in LINK_NAMES], 1)  # (B, 16, 4, 4)
        rotations = link_t[..., :3, :3]
        centres = link_t[..., :3, 3] + (rotations @ self._offsets[..., None])[..., 0]
        joints16 = torch.stack([mats["wrist"][:, :3, 3]] + [link_t[:, k, :3, 3]
                                                             for k in range(1, N_LINKS)], 1)
        tips = torch.stack([mats[n][:, :3, 3] for n in _TIP_NAMES], 1)
        joints = torch.cat((joints16, tips), 1)[:, OPENPOSE_FROM_MANO21]
        return ChainPose(centres, rotations, self.radii, joints)

    __call__ = forward

