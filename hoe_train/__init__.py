"""hoe_train: stability-driven hand-object contact reconstruction on ellipsoids.

Subpackages: ``geometry`` (the ellipsoid primitive, rotations, projection, ray casting, mesh
conversion), ``hand`` (the 16-ellipsoid hand model, its kinematic tree and URDF).
Units everywhere: metres, radians, kilograms, newtons, seconds.
Each package's names are imported on first use (``lazy_loader``), so importing one is cheap.
"""

__version__ = "0.1.0"
