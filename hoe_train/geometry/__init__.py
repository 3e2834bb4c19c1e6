"""The ellipsoid primitive (paper Eq. 1) and the geometry around it.

Light modules are re-exported here; ``silhouette``, ``raycast``, ``meshing`` (trimesh,
manifold3d, scikit-image) and ``fitting`` are imported from their submodules.
"""

from .ellipsoid import (
    ellipsoid_implicit,
    ellipsoid_local,
    ellipsoid_matrix,
    ellipsoid_volume,
    surface_points,
)
from .rotations import (
    axis_angle_to_matrix,
    axis_angle_to_quaternion,
    euler_xyz_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler_xyz,
    matrix_to_quaternion,
    quaternion_to_axis_angle,
    quaternion_to_matrix,
    rotation_angle,
)
from .sphere import N_SURFACE_SAMPLES, sphere_directions

__all__ = [
    "N_SURFACE_SAMPLES",
    "axis_angle_to_matrix",
    "axis_angle_to_quaternion",
    "ellipsoid_implicit",
    "ellipsoid_local",
    "ellipsoid_matrix",
    "ellipsoid_volume",
    "euler_xyz_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_euler_xyz",
    "matrix_to_quaternion",
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "rotation_angle",
    "sphere_directions",
    "surface_points",
]
