"""The 16-ellipsoid hand (MANO topology) plus one object ellipsoid, paper Eq. 2.

``HandModel`` poses S(beta, theta, phi) in torch; ``hand_tree`` is the kinematic description of
one personalised hand from which ``hand_urdf`` / ``HandChain`` (pytorch-kinematics) and the
physics scene are built; ``dof`` converts theta to the sampler's Euler form vartheta;
``inverse.state_from_ellipsoids`` goes back from posed ellipsoids to (beta, theta, phi).
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "dof": [
            "clamp_vartheta", "hinges", "joint_limits", "theta_to_vartheta", "vartheta_to_theta",
        ],
        "model": ["PHI_DIM", "EllipsoidState", "HandModel"],
        "template": ["HandTemplate", "default_template"],
        "tree": ["HandTree", "LinkSpec", "hand_tree"],
        "urdf": ["ChainPose", "HandChain", "hand_urdf"],
    },
)
