"""Dataset conversion: one parser per public dataset, one pipeline into the canonical format.

``hoe-convert NAME --root ... --mano ... --out ...``. Parsers (``freihand``, ``dexycb``,
``ho3d``, ``contactpose``, ``grab``, ``obman``) read each dataset's own layout into
:class:`Frame` objects in one convention (camera frame, OpenCV axes, metres); the pipeline poses
MANO, fits the ellipsoids (paper Sec. 3.1, "Mesh conversion"), crops and writes shards.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "frame": ["DatasetRootError", "Frame", "FrameError", "ManoParams", "ObjectPose"],
        "registry": ["DatasetParser", "available", "get_parser", "register"],
    },
)
