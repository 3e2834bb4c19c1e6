"""The ellipsoid primitive (paper Eq. 1) and the geometry around it.

Light modules are re-exported here (imported on first use); ``silhouette``, ``raycast``,
``meshing`` (trimesh, manifold3d, scikit-image) and ``fitting`` are imported from their submodules.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "ellipsoid": [
            "ellipsoid_implicit", "ellipsoid_local", "ellipsoid_matrix", "ellipsoid_volume",
            "surface_points",
        ],
        "rotations": [
            "axis_angle_to_matrix", "axis_angle_to_quaternion", "euler_xyz_to_matrix",
            "matrix_to_axis_angle", "matrix_to_euler_xyz", "matrix_to_quaternion",
            "quaternion_to_axis_angle", "quaternion_to_matrix", "rotation_angle",
        ],
        "sphere": ["N_SURFACE_SAMPLES", "sphere_directions"],
    },
)
