"""Dataset conversion: one parser per public dataset, one pipeline into the canonical format.

``hoe-convert NAME --root ... --mano ... --out ...``. Parsers (``freihand``, ``dexycb``,
``ho3d``, ``contactpose``, ``grab``, ``obman``) read each dataset's own layout into
:class:`Frame` objects in one convention (camera frame, OpenCV axes, metres); the pipeline poses
MANO, fits the ellipsoids (paper Sec. 3.1, "Mesh conversion"), crops and writes shards.
"""

from .frame import DatasetRootError, Frame, FrameError, ManoParams, ObjectPose
from .registry import DatasetParser, available, get_parser, register

__all__ = ["DatasetParser", "DatasetRootError", "Frame", "FrameError", "ManoParams",
           "ObjectPose", "available", "get_parser", "register"]
