"""MANO hand model: a chumpy-free, whitelist-only loader and a differentiable torch LBS layer.

``load_mano(path)`` reads MANO_RIGHT.pkl / MANO_LEFT.pkl (or an ``.npz`` copy) into a validated
:class:`ManoModel` (a file that is not one raises :class:`ManoFileError`, a pickle reaching
outside the whitelist :class:`UnsafePickleError`); ``ManoLayer(model)(pose, betas, transl)``
poses it (metres, MANO frame).
The project never ships MANO: users point these at their own licensed copy.
"""

from .layer import FINGERTIP_VERTEX_IDS, TIP_ORDER, ManoLayer, ManoOutput, axis_angle_to_matrix
from .loader import (
    KNOWN_MD5,
    ManoFileError,
    ManoModel,
    UnsafePickleError,
    detect_side,
    file_md5,
    load_mano,
)

__all__ = [
    "FINGERTIP_VERTEX_IDS",
    "KNOWN_MD5",
    "TIP_ORDER",
    "ManoFileError",
    "ManoLayer",
    "ManoModel",
    "ManoOutput",
    "UnsafePickleError",
    "axis_angle_to_matrix",
    "detect_side",
    "file_md5",
    "load_mano",
]
