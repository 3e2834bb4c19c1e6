"""The learned models of paper Sec. 3.1: the image network and the joint regressor J(beta, theta).

``network.HOENet`` maps a 256 x 256 crop to pixel-wise maps and the state (beta, theta, phi);
``joint_regressor.JointRegressor`` maps (beta, theta) to 21 joints through the ellipsoids'
surface samples.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "joint_regressor": [
            "JointRegressor", "fit_joint_regressor", "load_joint_regressor", "sample_hand_params",
            "save_joint_regressor", "surface_points",
        ],
        "network": [
            "IMAGENET_MEAN", "IMAGENET_STD", "N_POINTS", "OUTPUT_KEYS", "HOENet", "NetConfig",
            "load_encoder_weights", "normalise",
        ],
    },
)
