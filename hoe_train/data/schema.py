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
           "SampleError", "empty_sample", "check_sample", "check_columns", "check_samples"]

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


def _rotation_ok(rot: np.ndarray, det_strict: bool) -> np.ndarray:
    """(..., 3, 3) -> (...,) bool: orthonormal with determinant 1, to check_sample's
    tolerances (``np.allclose`` elementwise, atol 1e-4; the determinant as ``np.allclose``, or
    strictly within 1e-4 with ``det_strict``, as check_sample has it for object_rotation)."""
    rot = rot.astype(np.float64)
    ortho = np.isclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-4).all((-1, -2))
    det = np.linalg.det(rot)
    return ortho & ((np.abs(det - 1.0) < 1e-4) if det_strict else np.isclose(det, 1.0, atol=1e-4))


def _bad_rows(columns: dict) -> np.ndarray:
    """(N,) bool: the rows of stacked, coerced ``columns`` that break one of check_sample's
    value rules (the shapes and dtypes are checked before). The same rules, batched: a writer
    of thousands of samples per second cannot afford a Python pass over each."""
    has = columns["has"]
    n = len(has)
    present = {f: has[:, i] for i, f in enumerate(FLAGS)}
    bad = np.array([s == "" for s in columns["sample_id"]], dtype=bool).reshape(n)
    k = columns["K"].astype(np.float64)
    bad |= ~(np.isfinite(k).all((1, 2)) & (k[:, 0, 0] > 0) & (k[:, 1, 1] > 0)
             & np.isclose(k[:, 2], (0.0, 0.0, 1.0)).all(1))
    for flag, fields in FLAG_FIELDS.items():
        for name in fields:
            if FIELDS[name][0].kind == "f":
                finite = np.isfinite(columns[name].reshape(n, -1)).all(1)
                bad |= present[flag] & ~finite
    both = present["object_pose"] & present["hand_ellipsoids"]
    bad |= both & ~np.isfinite(columns["phi"]).all(1)
    joints = columns["joints_3d"]
    with np.errstate(invalid="ignore"):
        off = (joints[..., 2] <= 0).any(1) | (np.abs(joints).max((1, 2)) > _MAX_DISTANCE)
    bad |= present["hand_3d"] & off
    rows = np.zeros((n, 17), dtype=bool)  # the ellipsoids each sample vouches for
    rows[:, 0] = present["object_pose"]
    rows[:, 1:] = present["hand_ellipsoids"][:, None]
    r = columns["radii"]
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(columns["centres"]).all(-1) & np.isfinite(r).all(-1)
              & (r >= _RADIUS[0]).all(-1) & (r <= _RADIUS[1]).all(-1)
              & _rotation_ok(columns["rotations"], False))
    bad |= (rows & ~ok).any(1)
    with np.errstate(invalid="ignore"):
        bad |= present["object_pose"] & ~_rotation_ok(columns["object_rotation"], True)
        # float64, as check_sample compares them (Python floats), not float32
        m = columns["object_mass"].astype(np.float64)
        f = columns["object_friction"].astype(np.float64)
        physical = (_MASS[0] <= m) & (m <= _MASS[1]) & (_FRICTION[0] <= f) & (f <= _FRICTION[1])
    bad |= present["object_physics"] & ~physical
    return bad


def check_columns(columns: dict, *, where=None) -> dict:
    """:func:`check_sample` for N samples stacked field by field: ``columns`` maps each array
    field to an (N, *shape) array and each string field to a list of N strings.

    Returns the columns coerced to the schema's dtypes (arrays already of the right dtype are
    not copied); raises :class:`SampleError` with check_sample's message for the first bad
    sample, named by ``where(i)`` (default: its sample_id).
    """
    missing = [k for k in (*FIELDS, *STRINGS) if k not in columns]
    if missing:
        raise SampleError(f"{where(0) if where else 'samples'}: missing field(s) {missing}")
    n = len(columns["sample_id"])
    for name in (*FIELDS, *STRINGS):  # whole columns first: the rows below need them all
        try:
            rows = len(columns[name])
        except TypeError:  # a scalar
            rows = None
        if rows != n:
            raise SampleError(f"columns: {name} has {rows} rows, sample_id {n} (each field "
                              "must hold one entry per sample)")
    where = where or (lambda i: f"sample {columns['sample_id'][i]!r}")

    def row(i: int) -> dict:
        return {**{f: columns[f][i] for f in FIELDS}, **{s: columns[s][i] for s in STRINGS}}

    out = {}
    for name, (dtype, shape) in FIELDS.items():
        value = np.asarray(columns[name])
        if (value.shape != (n, *shape) or (dtype.kind == "b" and value.dtype.kind not in "bui")
                or (name == "image" and value.dtype != np.uint8)):
            for i in range(n):  # the sample and message check_sample gives
                check_sample(row(i), where=where(i))
            raise SampleError(f"{where(0)}: {name} must be {dtype} of shape (N, *{shape}) with "
                              f"N = {n}, got {value.dtype} {value.shape}")
        out[name] = value.astype(dtype, copy=False)
    for name in STRINGS:
        values = list(columns[name])
        if not all(isinstance(v, str) for v in values):
            for i in range(n):
                check_sample(row(i), where=where(i))
            raise SampleError(f"{where(0)}: {name} must hold strings")
        out[name] = values
    bad = np.flatnonzero(_bad_rows(out))
    for i in bad:
        check_sample(row(int(i)), where=where(int(i)))  # raises with the rule broken
    if len(bad):  # the batched rules and check_sample disagree: a bug here, not in the data
        raise RuntimeError(f"check_columns flagged {where(int(bad[0]))} but check_sample "
                           "passes it")
    return out


def check_samples(samples: list[dict], *, where=None) -> dict:
    """:func:`check_columns` for a list of sample dicts: the samples stacked and checked as
    one batch. Returns the coerced columns; raises :class:`SampleError` naming the first bad
    sample (``where(i)``, default its sample_id)."""
    if not samples:
        raise ValueError("check_samples: no samples")
    where = where or (lambda i: f"sample {samples[i].get('sample_id', '?')!r}")
    flags = [f for f, (dtype, _) in FIELDS.items() if dtype.kind == "b"]
    for i, s in enumerate(samples):
        # per sample what stacking would hide: missing fields, shapes, and the dtypes that
        # check_sample requires (a float image among uint8 ones would make the column float)
        if any(k not in s for k in (*FIELDS, *STRINGS)) or any(
                np.shape(s[f]) != shape for f, (_, shape) in FIELDS.items()) or any(
                np.asarray(s[f]).dtype.kind not in "bui" for f in flags) or (
                np.asarray(s["image"]).dtype != np.uint8):
            check_sample(s, where=where(i))
    columns = {f: np.stack([np.asarray(s[f]) for s in samples]) for f in FIELDS}
    columns.update({f: [s[f] for s in samples] for f in STRINGS})
    return check_columns(columns, where=where)
