"""The canonical sample format, version 2: what every data source writes (camera frame, SI).

One sample is a 256x256 RGB crop with its annotations. Arrays (numpy, fixed dtype and shape):

| field | dtype | shape | meaning |
|---|---|---|---|
| image | uint8 | (256, 256, 3) | RGB crop |
| hand_mask, object_mask | bool | (256, 256) | visible masks |
| K | float32 | (3, 3) | intrinsics of the crop [px], OpenCV pixel convention |
| joints_3d | float32 | (21, 3) | hand joints, camera frame [m], OpenPose order |
| joints_2d | float32 | (21, 2) | their projections [px] |
| object_centre_3d / _2d | float32 | (3,) / (2,) | object centre [m] / [px] |
| object_rotation | float32 | (3, 3) | object mesh frame to camera (origin: object_centre_3d) |
| beta, theta, phi | float32 | (16, 3), (16, 3), (9,) | ellipsoid ground truth (paper Eq. 2) |
| palm_centre | float32 | (3,) | camera-frame position of the state's origin [m] |
| centres, radii, rotations | float32 | (17, 3), (17, 3), (17, 3, 3) | posed ellipsoids [m] |
| object_mass, object_friction | float32 | () | [kg], Coulomb coefficient |
| has | bool | (7,) | which annotation groups are present, see ``FLAGS`` |

Strings: ``sample_id`` (unique within a dataset), ``source`` (dataset name), ``object_id`` and
``object_mesh`` (a reference the object catalogue or a converter resolves; empty if none).

Absent annotations: their ``has`` flag is False, float fields are NaN and masks all False, so
that a loader can mask each loss term per sample (stage 1 mixes hand-only and object-only data).
``phi`` (the object relative to the palm) is required only when both ``object_pose`` and
``hand_ellipsoids`` are present; it may be NaN in an object-only sample.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SCHEMA_VERSION", "IMAGE_SIZE", "FIELDS", "STRINGS", "FLAGS", "FLAG_FIELDS",
           "SampleError", "empty_sample", "check_sample"]

SCHEMA_VERSION = 2  # 2: object_rotation (the mesh frame's pose)
IMAGE_SIZE = 256

FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "image": (np.dtype(np.uint8), (IMAGE_SIZE, IMAGE_SIZE, 3)),
    "hand_mask": (np.dtype(bool), (IMAGE_SIZE, IMAGE_SIZE)),
    "object_mask": (np.dtype(bool), (IMAGE_SIZE, IMAGE_SIZE)),
    "K": (np.dtype(np.float32), (3, 3)),
    "joints_3d": (np.dtype(np.float32), (21, 3)),
    "joints_2d": (np.dtype(np.float32), (21, 2)),
    "object_centre_3d": (np.dtype(np.float32), (3,)),
    "object_centre_2d": (np.dtype(np.float32), (2,)),
    "object_rotation": (np.dtype(np.float32), (3, 3)),
    "beta": (np.dtype(np.float32), (16, 3)),
    "theta": (np.dtype(np.float32), (16, 3)),
    "phi": (np.dtype(np.float32), (9,)),
    "palm_centre": (np.dtype(np.float32), (3,)),
    "centres": (np.dtype(np.float32), (17, 3)),
    "radii": (np.dtype(np.float32), (17, 3)),
    "rotations": (np.dtype(np.float32), (17, 3, 3)),
    "object_mass": (np.dtype(np.float32), ()),
    "object_friction": (np.dtype(np.float32), ()),
    "has": (np.dtype(bool), (7,)),
}
STRINGS: tuple[str, ...] = ("sample_id", "source", "object_id", "object_mesh")
FLAGS: tuple[str, ...] = ("hand_3d", "hand_2d", "hand_mask", "hand_ellipsoids", "object_pose",
                          "object_mask", "object_physics")
# The fields each flag vouches for (masks are checked as masks, the rest must be finite).
FLAG_FIELDS: dict[str, tuple[str, ...]] = {
    "hand_3d": ("joints_3d",),
    "hand_2d": ("joints_2d",),
    "hand_mask": ("hand_mask",),
    "hand_ellipsoids": ("beta", "theta", "palm_centre"),
    "object_pose": ("object_centre_3d", "object_centre_2d", "object_rotation"),
    "object_mask": ("object_mask",),
    "object_physics": ("object_mass", "object_friction"),
}

# Plausibility bounds, in SI units: values outside them are almost always a unit mistake.
_MAX_DISTANCE = 10.0  # [m] from the camera
_RADIUS = (1e-4, 1.0)  # [m] per ellipsoid axis
_MASS = (1e-5, 50.0)  # [kg]
_FRICTION = (0.0, 2.0)


class SampleError(ValueError):
    """A sample that does not follow the schema; the message names the field and the rule."""


def empty_sample() -> dict:
    """A sample with every annotation absent (NaN floats, empty masks, black image)."""
    out = {}
    for name, (dtype, shape) in FIELDS.items():
        fill = np.nan if dtype.kind == "f" else 0
        out[name] = np.full(shape, fill, dtype=dtype)
    out.update({s: "" for s in STRINGS})
    return out


def _present(has: np.ndarray, flag: str) -> bool:
    return bool(has[FLAGS.index(flag)])


def check_sample(sample: dict, *, where: str = "sample") -> dict:
    """Coerce ``sample`` to the schema's dtypes and check shapes, units and ranges.

    Returns the coerced copy; raises :class:`SampleError` naming ``where``, the field and the
    expectation. The ellipsoid fields (centres, radii, rotations) are required whenever
    ``hand_ellipsoids`` or ``object_pose`` is present (the object is ellipsoid 0).
    """
    missing = [k for k in (*FIELDS, *STRINGS) if k not in sample]
    if missing:
        raise SampleError(f"{where}: missing field(s) {missing}")
    out = {}
    for name, (dtype, shape) in FIELDS.items():
        value = np.asarray(sample[name])
        if value.shape != shape:
            raise SampleError(f"{where}: {name} must have shape {shape}, got {value.shape}")
        if dtype.kind == "b" and value.dtype.kind not in "bui":
            raise SampleError(f"{where}: {name} must be boolean, got {value.dtype}")
        if name == "image" and value.dtype != np.uint8:
            raise SampleError(f"{where}: image must be uint8 RGB, got {value.dtype}")
        out[name] = value.astype(dtype, copy=True)
    for name in STRINGS:
        if not isinstance(sample[name], str):
            raise SampleError(f"{where}: {name} must be a string, got {type(sample[name])}")
        out[name] = sample[name]
    if not out["sample_id"]:
        raise SampleError(f"{where}: sample_id must not be empty")
    k = out["K"].astype(np.float64)
    if not (np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0
            and np.allclose(k[2], (0.0, 0.0, 1.0))):
        raise SampleError(f"{where}: K must be a pinhole intrinsic matrix with fx, fy > 0 and "
                          f"last row (0, 0, 1), got {k.tolist()}")
    has = out["has"]
    for flag, fields in FLAG_FIELDS.items():
        for name in fields:
            if FIELDS[name][0].kind == "f" and _present(has, flag):
                if not np.isfinite(out[name]).all():
                    raise SampleError(f"{where}: {name} has NaN or inf although '{flag}' is "
                                      "present")
    # phi is the object relative to the palm (Eq. 2): defined only when both are annotated, so an
    # object-only frame of a real dataset (DexYCB's no-hand frames) keeps its pose without it.
    if _present(has, "object_pose") and _present(has, "hand_ellipsoids"):
        if not np.isfinite(out["phi"]).all():
            raise SampleError(f"{where}: phi has NaN or inf although 'object_pose' and "
                              "'hand_ellipsoids' are present")
    if _present(has, "hand_3d"):
        z = out["joints_3d"][:, 2]
        if (z <= 0).any() or np.abs(out["joints_3d"]).max() > _MAX_DISTANCE:
            raise SampleError(f"{where}: joints_3d must be in metres in front of the camera "
                              f"(0 < z, |x| < {_MAX_DISTANCE} m); got z in "
                              f"[{z.min():.4g}, {z.max():.4g}] (millimetres?)")
    if _present(has, "hand_ellipsoids") or _present(has, "object_pose"):
        rows = ([0] if _present(has, "object_pose") else []) + (
            list(range(1, 17)) if _present(has, "hand_ellipsoids") else [])
        r = out["radii"][rows]
        if not np.isfinite(out["centres"][rows]).all() or not np.isfinite(r).all():
            raise SampleError(f"{where}: centres and radii of the present ellipsoids must be "
                              "finite")
        if (r < _RADIUS[0]).any() or (r > _RADIUS[1]).any():
            raise SampleError(f"{where}: radii must be in [{_RADIUS[0]}, {_RADIUS[1]}] m, got "
                              f"[{r.min():.4g}, {r.max():.4g}] (millimetres?)")
        rot = out["rotations"][rows].astype(np.float64)
        eye = rot @ rot.transpose(0, 2, 1)
        if not (np.allclose(eye, np.eye(3), atol=1e-4)
                and np.allclose(np.linalg.det(rot), 1.0, atol=1e-4)):
            raise SampleError(f"{where}: rotations of the present ellipsoids must be proper "
                              "rotation matrices")
    if _present(has, "object_pose"):
        rot = out["object_rotation"].astype(np.float64)
        if not (np.allclose(rot @ rot.T, np.eye(3), atol=1e-4)
                and abs(np.linalg.det(rot) - 1.0) < 1e-4):
            raise SampleError(f"{where}: object_rotation must be a proper rotation matrix, got "
                              f"{rot.tolist()}")
    if _present(has, "object_physics"):
        m, f = float(out["object_mass"]), float(out["object_friction"])
        if not (_MASS[0] <= m <= _MASS[1]) or not (_FRICTION[0] <= f <= _FRICTION[1]):
            raise SampleError(f"{where}: object_mass must be in {_MASS} kg and object_friction "
                              f"in {_FRICTION}, got {m:.4g} kg and {f:.4g}")
    return out
