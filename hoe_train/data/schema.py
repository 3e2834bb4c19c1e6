"""The canonical sample format (``SCHEMA_VERSION``; stored as in :mod:`.shards`): what every
data source writes (camera frame, SI).

One sample is a 256x256 RGB crop with its annotations. Arrays (numpy, fixed dtype and shape):

| field | dtype | shape | meaning |
|---|---|---|---|
| image | uint8 | (256, 256, 3) | RGB crop |
| hand_mask, object_mask | bool | (256, 256) | visible masks |
| K | float32 | (3, 3) | intrinsics of the crop [px], OpenCV pixel convention |
| joints_3d | float32 | (21, 3) | hand joints, camera frame [m], OpenPose order |
| joints_2d | float32 | (21, 2) | their projections with K [px] |
| object_centre_3d / _2d | float32 | (3,) / (2,) | object centre [m] / [px] |
| object_rotation | float32 | (3, 3) | object mesh frame to camera (origin: object_centre_3d) |
| beta, theta, phi | float32 | (16, 3), (16, 3), (9,) | ellipsoid ground truth (paper Eq. 2) |
| palm_centre | float32 | (3,) | camera-frame position of the state's origin [m] |
| centres, radii, rotations | float32 | (17, 3), (17, 3), (17, 3, 3) | posed ellipsoids [m] |
| object_mass, object_friction | float32 | () | [kg], Coulomb coefficient |
| held | bool | () | the hand holds the object in simulation (``simulation`` flag) |
| sim_displacement | float32 | () | the object's displacement after T = 120 steps, hand fixed [m] |
| stability_cost | float32 | () | the stability cost C of the state (paper Eqs. 5-6, T = 120) |
| has | bool | (8,) | which annotation groups are present, see ``FLAGS`` |

Strings: ``sample_id`` (unique within a dataset), ``source`` (dataset name), ``object_id`` and
``object_mesh`` (a reference the object catalogue or a converter resolves; empty if none).

Absent annotations: their ``has`` flag is False, float fields are NaN and masks all False, so
that a loader can mask each loss term per sample (stage 1 mixes hand-only and object-only data).
``phi`` (the object relative to the palm) is required only when both ``object_pose`` and
``hand_ellipsoids`` are present; it may be NaN in an object-only sample. ``joints_2d`` is the
projection of ``joints_3d`` (when ``hand_2d`` and ``hand_3d`` are both present), and
``object_centre_2d`` that of ``object_centre_3d``, up to float32 rounding.

``simulation`` (the synthetic ground truth's physics verdict, needing both ``hand_ellipsoids``
and ``object_pose``): ``held`` is :func:`hoe_train.physics.rollout.held` of the state's rollout
with the stability cost's reset rule, ``sim_displacement``
:func:`hoe_train.metrics.simulation.simulation_displacement` (Disp.) and ``stability_cost``
:func:`hoe_train.metrics.simulation.state_stability_cost` (SC), both on the scene evaluation
builds from the sample (``evaluation.simulate.scenes_of``); they are >= 0 and +inf where the
rollout failed (non-finite or exploded; such a sample is not held). Without the flag ``held``
is False and the two are NaN.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SCHEMA_VERSION", "SCHEMA_CHANGES", "IMAGE_SIZE", "FIELDS", "STRINGS", "FLAGS",
           "FLAG_FIELDS", "SampleError", "empty_sample", "check_sample", "check_columns",
           "check_samples"]

# What each version of the format added (the reader names them for a dataset of an older one).
SCHEMA_CHANGES = {2: "object_rotation (the mesh frame's pose)",
                  3: "per-file sizes and checksums (checksums.json in each shard)",
                  4: "the simulation verdict: held, sim_displacement, stability_cost (flag "
                     "'simulation')"}
SCHEMA_VERSION = max(SCHEMA_CHANGES)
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
    "held": (np.dtype(bool), ()),
    "sim_displacement": (np.dtype(np.float32), ()),
    "stability_cost": (np.dtype(np.float32), ()),
    "has": (np.dtype(bool), (8,)),
}
STRINGS: tuple[str, ...] = ("sample_id", "source", "object_id", "object_mesh")
FLAGS: tuple[str, ...] = ("hand_3d", "hand_2d", "hand_mask", "hand_ellipsoids", "object_pose",
                          "object_mask", "object_physics", "simulation")
# The fields each flag vouches for (masks and held are booleans, the rest must be finite, but
# for those of _MAY_FAIL).
FLAG_FIELDS: dict[str, tuple[str, ...]] = {
    "hand_3d": ("joints_3d",),
    "hand_2d": ("joints_2d",),
    "hand_mask": ("hand_mask",),
    "hand_ellipsoids": ("beta", "theta", "palm_centre"),
    "object_pose": ("object_centre_3d", "object_centre_2d", "object_rotation"),
    "object_mask": ("object_mask",),
    "object_physics": ("object_mass", "object_friction"),
    "simulation": ("held", "sim_displacement", "stability_cost"),
}
# Present fields that are +inf where their rollout failed (never NaN, never negative).
_MAY_FAIL = ("sim_displacement", "stability_cost")

# Plausibility bounds, in SI units: values outside them are almost always a unit mistake.
_MAX_DISTANCE = 10.0  # [m] from the camera
_RADIUS = (1e-4, 1.0)  # [m] per ellipsoid axis
_MASS = (1e-5, 50.0)  # [kg]
_FRICTION = (0.0, 2.0)
# The projection rule's tolerance, relative to the terms of u = (K p)_x / (K p)_z: float32
# rounding of half an ulp (eps / 2) each for the stored K, p and u, and about two ulps for a
# producer that projects in float32 (a three-term dot product, a division): some 4 eps in all,
# doubled for the terms of higher order that the bound leaves out.
_PROJECTION_ULPS = 8 * float(np.finfo(np.float32).eps)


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
    _check_values({k: (v[None] if k in FIELDS else [v]) for k, v in out.items()},
                  lambda i: where)
    return out


def _rotation_ok(rot: np.ndarray, det_strict: bool) -> np.ndarray:
    """(..., 3, 3) -> (...,) bool: orthonormal (R R^T within atol 1e-4 of I, elementwise, as
    ``np.isclose``) with determinant 1 (within ``np.isclose``'s atol 1e-4, or strictly within
    1e-4 with ``det_strict``, the object_rotation rule), in float64."""
    rot = rot.astype(np.float64)
    ortho = np.isclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-4).all((-1, -2))
    det = np.linalg.det(rot)
    return ortho & ((np.abs(det - 1.0) < 1e-4) if det_strict else np.isclose(det, 1.0, atol=1e-4))


def _projection_error(points: np.ndarray, uv: np.ndarray, k: np.ndarray):
    """(N, P, 3) points [m], (N, P, 2) their stored projections [px], (N, 3, 3) intrinsics ->
    (N, P, 2) |uv - proj(K, p)| and its float32 tolerance [px], in float64: the error bound of
    u = a / w (a = (K p)_x, w = (K p)_z) from the rounding of every term, ``_PROJECTION_ULPS``
    x (|K| |p|)_x / |w| + |u| (|K| |p|)_z / |w|."""
    p, k = points.astype(np.float64), k.astype(np.float64)
    kt, abs_kt = np.swapaxes(k, -1, -2), np.abs(np.swapaxes(k, -1, -2))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        w = p @ kt
        size = np.abs(p) @ abs_kt
        proj = w[..., :2] / w[..., 2:]
        err = np.abs(proj - uv.astype(np.float64))
        tol = _PROJECTION_ULPS * (size[..., :2] + np.abs(proj) * size[..., 2:]) / np.abs(w[..., 2:])
    return err, tol


def _check_values(columns: dict, where) -> None:
    """The value rules of the schema (units, ranges, finiteness of what is present), over N
    samples stacked and coerced field by field (check_sample's is N = 1); raises
    :class:`SampleError` for the first sample that breaks one, named by ``where(i)``, with the
    first rule it breaks in the order below. Batched, because a writer of thousands of samples
    per second cannot afford a Python pass over each; one implementation for one sample and
    for many, so the two cannot disagree."""
    has = columns["has"]
    n = len(has)
    present = {f: has[:, i] for i, f in enumerate(FLAGS)}
    rules = []  # (N,) bool of the rows breaking a rule, and its message for row i

    def rule(bad, message) -> None:
        rules.append((np.asarray(bad, dtype=bool).reshape(n), message))

    rule([s == "" for s in columns["sample_id"]], lambda i: "sample_id must not be empty")
    k = columns["K"].astype(np.float64)
    rule(~(np.isfinite(k).all((1, 2)) & (k[:, 0, 0] > 0) & (k[:, 1, 1] > 0)
           & np.isclose(k[:, 2], (0.0, 0.0, 1.0)).all(1)),
         lambda i: "K must be a pinhole intrinsic matrix with fx, fy > 0 and last row "
                   f"(0, 0, 1), got {k[i].tolist()}")
    for flag, fields in FLAG_FIELDS.items():
        for name in fields:
            if FIELDS[name][0].kind == "f" and name not in _MAY_FAIL:
                rule(present[flag] & ~np.isfinite(columns[name].reshape(n, -1)).all(1),
                     lambda i, name=name, flag=flag:
                         f"{name} has NaN or inf although '{flag}' is present")
    sim = present["simulation"]
    rule(~sim & columns["held"], lambda i: "held is True although 'simulation' is absent")
    rule(sim & ~(present["hand_ellipsoids"] & present["object_pose"]),
         lambda i: "'simulation' needs 'hand_ellipsoids' and 'object_pose' (a verdict of the "
                   "hand-object state)")
    for name in _MAY_FAIL:
        v = columns[name].astype(np.float64)
        with np.errstate(invalid="ignore"):
            rule(sim & ~(v >= 0), lambda i, name=name, v=v:
                 f"{name} must be >= 0 (+inf: the rollout failed) although 'simulation' is "
                 f"present, got {v[i]:.4g}")
        rule(sim & columns["held"] & ~np.isfinite(v), lambda i, name=name:
             f"{name} is inf (a failed rollout) but the sample is held")
    # phi is the object relative to the palm (Eq. 2): defined only when both are annotated, so an
    # object-only frame of a real dataset (DexYCB's no-hand frames) keeps its pose without it.
    rule(present["object_pose"] & present["hand_ellipsoids"]
         & ~np.isfinite(columns["phi"]).all(1),
         lambda i: "phi has NaN or inf although 'object_pose' and 'hand_ellipsoids' are present")
    joints = columns["joints_3d"]
    z = joints[..., 2]
    with np.errstate(invalid="ignore"):
        rule(present["hand_3d"] & ((z <= 0).any(1) | (np.abs(joints).max((1, 2)) > _MAX_DISTANCE)),
             lambda i: "joints_3d must be in metres in front of the camera (0 < z, |x| < "
                       f"{_MAX_DISTANCE} m); got z in [{z[i].min():.4g}, {z[i].max():.4g}] "
                       "(millimetres?)")
    # The 2D points are the projections of the 3D ones (every producer projects its own); a
    # row's NaN (an absent point, or one the finiteness rules above refuse) breaks neither.
    for points, uv, present_both, label in (
            ("joints_3d", "joints_2d", present["hand_3d"] & present["hand_2d"], "joint"),
            ("object_centre_3d", "object_centre_2d", present["object_pose"], None)):
        p3, p2 = columns[points].reshape(n, -1, 3), columns[uv].reshape(n, -1, 2)
        err, tol = _projection_error(p3, p2, columns["K"])
        with np.errstate(invalid="ignore"):
            rule(present_both & (err > tol).any((1, 2)),
                 lambda i, err=err, tol=tol, points=points, uv=uv, label=label:
                     _projection_message(err[i], tol[i], points, uv, label))
    rows = np.zeros((n, 17), dtype=bool)  # the ellipsoids each sample vouches for
    rows[:, 0] = present["object_pose"]
    rows[:, 1:] = present["hand_ellipsoids"][:, None]
    r = columns["radii"]
    rule((rows & ~(np.isfinite(columns["centres"]).all(-1) & np.isfinite(r).all(-1))).any(1),
         lambda i: "centres and radii of the present ellipsoids must be finite")
    with np.errstate(invalid="ignore"):
        rule((rows[..., None] & ((r < _RADIUS[0]) | (r > _RADIUS[1]))).any((1, 2)),
             lambda i: f"radii must be in [{_RADIUS[0]}, {_RADIUS[1]}] m, got "
                       f"[{r[i][rows[i]].min():.4g}, {r[i][rows[i]].max():.4g}] (millimetres?)")
        rule((rows & ~_rotation_ok(columns["rotations"], False)).any(1),
             lambda i: "rotations of the present ellipsoids must be proper rotation matrices")
        rule(present["object_pose"] & ~_rotation_ok(columns["object_rotation"], True),
             lambda i: "object_rotation must be a proper rotation matrix, got "
                       f"{columns['object_rotation'][i].astype(np.float64).tolist()}")
        # float64: the bounds are Python floats, which NumPy compares with a float32 array in
        # float32 (float32(1e-5) would pass the lower mass bound)
        m = columns["object_mass"].astype(np.float64)
        f = columns["object_friction"].astype(np.float64)
        rule(present["object_physics"] & ~((_MASS[0] <= m) & (m <= _MASS[1])
                                           & (_FRICTION[0] <= f) & (f <= _FRICTION[1])),
             lambda i: f"object_mass must be in {_MASS} kg and object_friction in {_FRICTION}, "
                       f"got {m[i]:.4g} kg and {f[i]:.4g}")
    bad = np.stack([b for b, _ in rules])  # (rules, N)
    broken = bad.any(0)
    if broken.any():
        i = int(np.argmax(broken))
        raise SampleError(f"{where(i)}: {rules[int(np.argmax(bad[:, i]))][1](i)}")


def _projection_message(err: np.ndarray, tol: np.ndarray, points: str, uv: str,
                        label: str | None) -> str:
    """The projection rule's message for one sample: (P, 2) errors and tolerances [px]; names
    the point with the largest error."""
    j = int(np.argmax(err.max(-1)))
    at = f" at {label} {j}" if label else ""
    return (f"{uv} must be the projection of {points} with K (up to float32 rounding, "
            f"{tol[j].max():.2g} px here), off by {err[j].max():.3g} px{at}")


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
    _check_values(out, where)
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
