"""The learned models of paper Sec. 3.1: the image network and the joint regressor J(beta, theta).

``network.HOENet`` maps a 256 x 256 crop to pixel-wise maps and the state (beta, theta, phi);
``joint_regressor.JointRegressor`` maps (beta, theta) to 21 joints through the ellipsoids'
surface samples.
"""

from .joint_regressor import (
    JointRegressor,
    fit_joint_regressor,
    load_joint_regressor,
    sample_hand_params,
    save_joint_regressor,
    surface_points,
)
from .network import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    N_POINTS,
    OUTPUT_KEYS,
    HOENet,
    NetConfig,
    load_encoder_weights,
    normalise,
)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "N_POINTS",
    "OUTPUT_KEYS",
    "HOENet",
    "JointRegressor",
    "NetConfig",
    "fit_joint_regressor",
    "load_encoder_weights",
    "load_joint_regressor",
    "normalise",
    "sample_hand_params",
    "save_joint_regressor",
    "surface_points",
]
