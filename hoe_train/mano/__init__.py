"""MANO hand model: a chumpy-free, whitelist-only loader and a differentiable torch LBS layer.

``load_mano(path)`` reads MANO_RIGHT.pkl / MANO_LEFT.pkl (or an ``.npz`` copy) into a validated
:class:`ManoModel` (a file that is not one raises :class:`ManoFileError`, a pickle reaching
outside the whitelist :class:`UnsafePickleError`); ``ManoLayer(model)(pose, betas, transl)``
poses it (metres, MANO frame).
The project never ships MANO: users point these at their own licensed copy.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "layer": [
            "FINGERTIP_VERTEX_IDS", "TIP_ORDER", "ManoLayer", "ManoOutput", "axis_angle_to_matrix",
        ],
        "loader": [
            "KNOWN_MD5", "ManoFileError", "ManoModel", "UnsafePickleError", "detect_side",
            "file_md5", "load_mano",
        ],
    },
)
