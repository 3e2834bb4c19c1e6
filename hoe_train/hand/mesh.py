"""Hand and object meshes from a posed :class:`~hoe_train.hand.model.EllipsoidState`.

The hand mesh is the zero isosurface of ``M(x) = min_i E_i(x)`` over the 16 hand links (paper
Eq. 3), by manifold3d boolean union (default) or marching cubes; ``smooth=True`` adds the convex
hull of every pair of consecutive finger segments (the paper's "additional convex hull
calculations"), which fills the crease on the inside of a flexed joint. The palm-to-finger
joints are left unsmoothed: the hull of the palm and a proximal segment would fill the web
between the fingers.
"""

from __future__ import annotations

import trimesh

from ..geometry.meshing import ellipsoids_to_mesh
from .model import EllipsoidState
from .topology import FINGERS

__all__ = ["SMOOTHING_PAIRS", "hand_mesh", "object_mesh"]

# Consecutive finger segments, as indices into the 16 hand links.
SMOOTHING_PAIRS: tuple[tuple[int, int], ...] = tuple(
    pair for a, b, c in FINGERS.values() for pair in ((a, b), (b, c))
)


def _sample(state: EllipsoidState, index: int, links: slice):
    if not 0 <= index < state.centres.shape[0]:
        raise ValueError(f"index {index} is outside the state's batch of {state.centres.shape[0]}")
    return tuple(x[index, links].detach().cpu().double().numpy()
                 for x in (state.centres, state.radii, state.rotations))


def hand_mesh(state: EllipsoidState, index: int = 0, *, method: str = "manifold",
              smooth: bool = False, segments: int = 48, voxel: float | None = None
              ) -> trimesh.Trimesh:
    """Watertight mesh [m] of sample ``index``'s hand, in the state's frame."""
    c, r, rot = _sample(state, index, slice(1, None))
    return ellipsoids_to_mesh(c, r, rot, method=method, segments=segments, voxel=voxel,
                              hull_pairs=SMOOTHING_PAIRS if smooth else None)


def object_mesh(state: EllipsoidState, index: int = 0, *, segments: int = 48) -> trimesh.Trimesh:
    """Watertight mesh [m] of sample ``index``'s object ellipsoid E_0, in the state's frame."""
    c, r, rot = _sample(state, index, slice(0, 1))
    return ellipsoids_to_mesh(c, r, rot, segments=segments)
