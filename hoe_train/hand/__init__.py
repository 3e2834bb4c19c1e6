"""The 16-ellipsoid hand (MANO topology) plus one object ellipsoid, paper Eq. 2.

``HandModel`` poses S(beta, theta, phi) in torch; ``hand_tree`` is the kinematic description of
one personalised hand from which ``hand_urdf`` / ``HandChain`` (pytorch-kinematics) and the
physics scene are built; ``dof`` converts theta to the sampler's Euler form vartheta;
``inverse.state_from_ellipsoids`` goes back from posed ellipsoids to (beta, theta, phi).
"""

from .dof import clamp_vartheta, hinges, joint_limits, theta_to_vartheta, vartheta_to_theta
from .model import PHI_DIM, EllipsoidState, HandModel
from .template import HandTemplate, default_template
from .tree import HandTree, LinkSpec, hand_tree
from .urdf import ChainPose, HandChain, hand_urdf

__all__ = [
    "PHI_DIM",
    "ChainPose",
    "EllipsoidState",
    "HandChain",
    "HandModel",
    "HandTemplate",
    "HandTree",
    "LinkSpec",
    "clamp_vartheta",
    "default_template",
    "hand_tree",
    "hand_urdf",
    "hinges",
    "joint_limits",
    "theta_to_vartheta",
    "vartheta_to_theta",
]
