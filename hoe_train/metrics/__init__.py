"""Evaluation metrics. ``contact``: hand-object max penetration and intersection volume, exact
and peer-compatible (Hasson's surface voxels, CPF's nearest vertex), on meshes [m] and on
ellipsoid scenes; reports in mm and cm3."""

from .contact import (
    ContactGeometry,
    contact_geometry,
    intersection_volume,
    intersection_volume_voxels,
    max_penetration,
    scene_contact_geometry,
)

__all__ = [
    "ContactGeometry",
    "contact_geometry",
    "intersection_volume",
    "intersection_volume_voxels",
    "max_penetration",
    "scene_contact_geometry",
]
