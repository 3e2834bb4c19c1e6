"""The object catalogue of the synthetic dataset: the paper's 22 CBF objects plus procedural ones.

The CBF table (supplementary, "Object physical attributes") gives each object's bounding-box
size in its rest pose, its weighed mass and its measured friction against skin. Those rows
ship as ``cbf_objects.csv`` beside this module and are read into :class:`ObjectSpec` in SI
units (m, kg). :func:`object_mesh` builds a procedural, watertight stand-in for each shape
whose axis-aligned bounding box is exactly that size (the paper's CAD meshes of the regular
geometries were also "created based on the measured sizes"; its scanned and downloaded meshes
of the everyday objects are not public). :func:`random_objects` draws further shapes with
sizes in the table's ranges and the paper's default density of 500 kg/m3 (Sec. 3.2), their
masses and frictions kept within what a hand holds (:data:`HAND_HELD_MASS`,
:data:`HAND_HELD_FRICTION`; :func:`hand_held` brings a CBF row into those ranges for the
synthetic data).

Object frame: origin at the centre of the bounding box, axes along its edges, extents
``size = (x, y, z)``; rotationally symmetric shapes (cone, disk, column, cylinder, capsule) have
their axis along +z. The centre of mass is *not* the origin for the cone and the prism.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
from functools import lru_cache
from importlib import resources

import manifold3d
import numpy as np
import trimesh

__all__ = [
    "CBF_SHAPES",
    "HAND_HELD_FRICTION",
    "HAND_HELD_MASS",
    "PROCEDURAL_SHAPES",
    "ObjectSpec",
    "catalogue",
    "spec_by_id",
    "cbf_objects",
    "density_mass",
    "hand_held",
    "inertia",
    "object_mesh",
    "random_objects",
]

CBF_SHAPES = ("cone", "prism", "cube", "sphere", "disk", "column")  # categories A..F
PROCEDURAL_SHAPES = ("ellipsoid", "capsule", "box", "cylinder")
_SHAPES = CBF_SHAPES + PROCEDURAL_SHAPES
_SOURCES = ("cbf", "procedural")
_FRICTION_MAX = 2.0  # beyond any dry skin contact; a larger value is a unit or typing error
_DEFAULT_DENSITY = 500.0  # [kg/m3] paper Sec. 3.2, for objects without a measured mass
_COLUMNS = ("id", "category", "shape", "size_x_mm", "size_y_mm", "size_z_mm", "mass_g", "friction")
_CSV_NAME = "cbf_objects.csv"
_MAX_TRIES = 1000  # rejection sampling of capsule sizes (half accepted at the default ranges)

# What a synthetic object may weigh [kg] and its friction against skin, as the CBF table measured
# for the objects the paper's hands held. Mass: the table's range, 0.64 g (A2) to 414 g (F3).
# A procedural object is 500 kg/m3 x its volume (paper Sec. 3.2) clipped into it: the largest
# (a 152 x 152 x 300 mm box, 6.9 l) weighs 414 g, 60 kg/m3 (a rigid foam), the smallest
# (a 10 x 10 x 2 mm ellipsoid) 0.64 g, 6,100 kg/m3 (a metal); 500 kg/m3 alone made capsules of
# 1-3 kg, beyond any object of the table. Friction: 20 of the table's 22 objects measure 0.336
# (E2) to 0.854 (D1). The other two are no skin contact a grasp can rely on: A0's 0.010 is
# below PTFE on steel (about 0.04, the slipperiest dry pair), a typing or measurement error,
# and D0's 0.086 is a quarter of the next lowest; both are raised to 0.336 in the synthetic
# data, where no grasp short of a full cage holds an object at 0.01.
HAND_HELD_MASS = (0.000636, 0.4142)
HAND_HELD_FRICTION = (0.336, 0.854)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One rigid object of the catalogue.

    id: unique name ("C0", "proc_box_0003").
    category: the CBF category letter "A".."F", or "procedural".
    shape: one of ``CBF_SHAPES + PROCEDURAL_SHAPES``; how :func:`object_mesh` builds it.
    size: (3,) tuple of floats [m], the axis-aligned bounding-box extents (x, y, z) in the
        object frame (the table's "length, width, height"); ``np.asarray(spec.size)`` for an
        array. A tuple keeps the spec hashable and comparable with ``==``.
    mass: [kg], measured (CBF) or density x mesh volume (procedural).
    friction: Coulomb coefficient between the object and skin, in [0, 2].
    source: "cbf" (the paper's table) or "procedural".
    """

    id: str
    category: str
    shape: str
    size: tuple[float, float, float]
    mass: float
    friction: float
    source: str

    def __post_init__(self):
        for name in ("id", "category"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"ObjectSpec.{name} must be a non-empty string, got {value!r}")
        if self.shape not in _SHAPES:
            raise ValueError(f"ObjectSpec.shape must be one of {_SHAPES}, got {self.shape!r}")
        if self.source not in _SOURCES:
            raise ValueError(f"ObjectSpec.source must be one of {_SOURCES}, got {self.source!r}")
        try:
            size = np.asarray(self.size, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"ObjectSpec.size must be 3 numbers [m], got {self.size!r}") from None
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"ObjectSpec.size must be 3 positive finite metres, got {self.size!r}")
        mass, friction = _real(self.mass, "mass"), _real(self.friction, "friction")
        if not (math.isfinite(mass) and mass > 0):
            raise ValueError(f"ObjectSpec.mass must be positive and finite [kg], got {self.mass!r}")
        if not 0.0 <= friction <= _FRICTION_MAX:
            raise ValueError(f"ObjectSpec.friction must be in [0, 2], got {self.friction!r}")
        # Normalise to plain floats, so that specs built from numpy scalars compare and hash alike.
        object.__setattr__(self, "size", tuple(float(s) for s in size))
        object.__setattr__(self, "mass", mass)
        object.__setattr__(self, "friction", friction)


def _real(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"ObjectSpec.{name} must be a real number, got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------------------
# The CBF table


def _parse_rows(text: str, where: str) -> tuple[ObjectSpec, ...]:
    reader = csv.DictReader(io.StringIO(text))
    header = tuple(reader.fieldnames or ())
    if header != _COLUMNS:
        raise ValueError(f"{where}: columns must be {','.join(_COLUMNS)}, got {','.join(header)}")
    specs, seen = [], set()
    for row in reader:
        line = reader.line_num
        rid = (row["id"] or "").strip()
        at = f"{where}: row {rid or '<no id>'!r} (line {line})"
        if None in row:  # DictReader files surplus fields under the key None
            raise ValueError(f"{at}: {len(row[None])} value(s) beyond column 'friction'")
        for col in _COLUMNS:
            if row[col] is None or not row[col].strip():
                raise ValueError(f"{at}, column {col!r}: missing value")
        if rid in seen:
            raise ValueError(f"{at}, column 'id': duplicate id {rid!r}")
        seen.add(rid)
        shape = row["shape"].strip()
        if shape not in _SHAPES:
            raise ValueError(f"{at}, column 'shape': {shape!r} is not one of {_SHAPES}")

        def number(col, *, low, high=math.inf, closed=False, at=at, row=row):
            raw = row[col].strip()
            try:
                value = float(raw)
            except ValueError:
                raise ValueError(f"{at}, column {col!r}: {raw!r} is not a number") from None
            ok = (low <= value if closed else low < value) and value <= high
            if not (math.isfinite(value) and ok):
                bound = f"in [{low:g}, {high:g}]" if closed else "positive and finite"
                raise ValueError(f"{at}, column {col!r}: must be {bound}, got {raw!r}")
            return value

        size_mm = [number(f"size_{a}_mm", low=0.0) for a in "xyz"]
        mass_g = number("mass_g", low=0.0)
        friction = number("friction", low=0.0, high=_FRICTION_MAX, closed=True)
        specs.append(
            ObjectSpec(
                id=rid,
                category=row["category"].strip(),
                shape=shape,
                size=tuple(s / 1000.0 for s in size_mm),  # mm -> m
                mass=mass_g / 1000.0,  # g -> kg
                friction=friction,
                source="cbf",
            )
        )
    if not specs:
        raise ValueError(f"{where}: no object rows")
    return tuple(specs)


@lru_cache(maxsize=1)
def _packaged() -> tuple[ObjectSpec, ...]:
    # importlib.resources, not a path relative to __file__: works from wheels and zips too.
    text = resources.files(__package__).joinpath(_CSV_NAME).read_text(encoding="utf-8")
    return _parse_rows(text, _CSV_NAME)


def cbf_objects(path: str | os.PathLike | None = None) -> tuple[ObjectSpec, ...]:
    """The paper's object table as specs in SI units, in table order (A0 .. F6, 22 rows).

    path: optional CSV with the same columns (``id,category,shape,size_x_mm,size_y_mm,
        size_z_mm,mass_g,friction``; sizes [mm], mass [g]); default the packaged table.
    Every row is validated (known shape, positive sizes and mass, friction in [0, 2], unique
    ids); a bad row raises ValueError naming the file, the row id, its line and the column.
    """
    if path is None:
        return _packaged()
    with open(path, encoding="utf-8", newline="") as f:
        return _parse_rows(f.read(), os.fspath(path))


# ---------------------------------------------------------------------------------------------
# Meshes


def _segments(segments) -> int:
    if isinstance(segments, bool) or not isinstance(segments, int | np.integer) or segments < 4:
        raise ValueError(f"segments must be an int >= 4, got {segments!r}")
    # A multiple of 4 puts polygon vertices on the +-x and +-y axes (manifold3d starts its
    # circles at angle 0), so the bounding box of every round shape is exactly the size.
    return int(-(-segments // 4) * 4)


def _to_trimesh(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        raise RuntimeError(f"manifold3d failed to build the object: {solid.status()}")
    m = solid.to_mesh64()
    verts = np.asarray(m.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(m.tri_verts, dtype=np.int64)
    # process=False keeps manifold3d's 2-manifold topology as built (no merging by position).
    return trimesh.Trimesh(verts, faces, process=False)


def _round(solid: manifold3d.Manifold, size: np.ndarray, radius: float) -> manifold3d.Manifold:
    # Round solids are built circular with this radius in x-y, then stretched to the size.
    return solid.scale((size[0] / (2 * radius), size[1] / (2 * radius), 1.0))


def _solid(shape: str, size: np.ndarray, n: int) -> manifold3d.Manifold:
    sx, sy, sz = size
    if shape in ("cube", "box"):
        return manifold3d.Manifold.cube(tuple(size), True)
    if shape in ("sphere", "ellipsoid"):
        # Geodesic unit sphere: vertices on it, including the six axis points, so the extents
        # are exact and the volume about 0.6 % low at 64 segments.
        return manifold3d.Manifold.sphere(1.0, n).scale(tuple(size / 2))
    if shape in ("disk", "column", "cylinder"):
        return _round(manifold3d.Manifold.cylinder(sz, 1.0, -1.0, n, True), size, 1.0)
    if shape == "cone":
        # Base at z = -sz/2, apex at +sz/2: the bounding-box centre is the origin, the centre of
        # mass sits at z = -sz/4.
        return _round(manifold3d.Manifold.cylinder(sz, 1.0, 0.0, n, True), size, 1.0)
    if shape == "prism":
        # Triangular prism: isosceles triangle (base sx along x at y = -sy/2, apex at y = +sy/2)
        # extruded along z; object_mesh says why triangular.
        tri = manifold3d.CrossSection([[(-sx / 2, -sy / 2), (sx / 2, -sy / 2), (0.0, sy / 2)]])
        return manifold3d.Manifold.extrude(tri, sz).translate((0.0, 0.0, -sz / 2))
    if shape == "capsule":
        r = min(sx, sy) / 2
        if sz < 2 * r:
            raise ValueError(
                f"a capsule needs size_z >= min(size_x, size_y), got size {tuple(size)} m"
            )
        return _round(manifold3d.Manifold.revolve(_capsule_profile(r, sz, n), n), size, r)
    raise ValueError(f"shape must be one of {_SHAPES}, got {shape!r}")


def _capsule_profile(r: float, sz: float, n: int) -> manifold3d.CrossSection:
    """The half outline (radius x >= 0, height z) of a capsule of radius r and length sz, from
    pole to pole: two quarter circles of n / 4 segments joined by the straight side. Revolved,
    it is exact to float rounding; the hull of two sphere meshes it replaces made degenerate
    faces for thin, long capsules (an edge of four faces: not a closed solid)."""
    half = sz / 2 - r  # the straight part's half-length, >= 0
    ang = np.linspace(-np.pi / 2, 0.0, n // 4 + 1)
    arc = np.stack((r * np.cos(ang), r * np.sin(ang)), -1)
    arc[0] = (0.0, -r)  # exactly on the axis (cos(-pi/2) is 6e-17)
    bottom = arc + (0.0, -half)
    top = arc[::-1] * (1.0, -1.0) + (0.0, half)
    pts = np.concatenate((bottom, top[1:] if half == 0 else top))
    return manifold3d.CrossSection([pts.tolist()])


def _shape_mesh(shape: str, size, segments: int) -> trimesh.Trimesh:
    mesh = _to_trimesh(_solid(shape, np.asarray(size, dtype=np.float64), _segments(segments)))
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise RuntimeError(f"the {shape} mesh of size {tuple(size)} m is not a closed solid")
    return mesh


def object_mesh(spec: ObjectSpec, *, segments: int = 64) -> trimesh.Trimesh:
    """A procedural watertight mesh of ``spec`` in its object frame [m], float64.

    The axis-aligned bounding box is centred at the origin with extents ``spec.size``
    (exactly, up to float rounding); faces are wound outwards (positive volume). Round
    outlines are polygons of ``segments`` sides (rounded up to a multiple of 4); the vertices
    lie on the ideal surface, so volumes are slightly low (-0.16 % for a cylinder, -0.6 % for
    an ellipsoid at 64).

    Shapes (x-y outlines become ellipses where size_x != size_y):

    - cube, box: the box.
    - sphere, ellipsoid: the ellipsoid with semi-axes size / 2 (D3 is an oblate one).
    - disk, column, cylinder: an elliptic cylinder along z.
    - cone: elliptic base in the plane z = -size_z / 2, apex at (0, 0, +size_z / 2).
    - prism: a *triangular* prism along z, cross-section the isosceles triangle with base
      size_x on y = -size_y / 2 and apex at (0, +size_y / 2). The table does not say which
      prism; triangular because (a) a square or rectangular prism would duplicate the cubes'
      category, and (b) at the density of the other wooden objects (700-850 kg/m3 for C0-C1 and
      D2-D3) the measured masses fit the triangle, not the box: B2 (30 x 30 x 48 mm, 18.3 g)
      is 847 kg/m3 as a triangle but 424 as a box.
    - capsule: a cylinder along z with hemispherical caps of radius r = min(size_x,
      size_y) / 2 (stretched to half-ellipsoids in x-y where size_x != size_y), a revolved
      outline with ``segments / 4`` segments per quarter circle; needs size_z >= 2 r, else
      ValueError.
    """
    if not isinstance(spec, ObjectSpec):
        raise ValueError(f"spec must be an ObjectSpec, got {type(spec).__name__}")
    return _shape_mesh(spec.shape, spec.size, segments)


def _check_solid(mesh) -> None:
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if not mesh.is_watertight or not mesh.volume > 0:
        raise ValueError(
            f"mesh must be watertight with positive volume (outward faces), got watertight="
            f"{mesh.is_watertight}, volume={mesh.volume:.3g} m3"
        )


def density_mass(mesh: trimesh.Trimesh, density: float = _DEFAULT_DENSITY) -> float:
    """Mass [kg] of a solid of uniform ``density`` [kg/m3] filling the watertight ``mesh`` [m].

    Default 500 kg/m3: the paper's setting for objects without a measured mass (Sec. 3.2).
    """
    if not (math.isfinite(density) and density > 0):
        raise ValueError(f"density must be positive and finite [kg/m3], got {density!r}")
    _check_solid(mesh)
    return float(density * mesh.volume)


def inertia(mesh: trimesh.Trimesh, mass: float) -> np.ndarray:
    """Inertia tensor (3, 3) [kg m2] of the uniform solid ``mesh`` [m] of total ``mass`` [kg].

    About the centre of mass (``mesh.center_mass``, not the frame origin), with axes along the
    mesh's frame (the object frame for :func:`object_mesh`); symmetric positive definite.
    """
    if not (math.isfinite(mass) and mass > 0):
        raise ValueError(f"mass must be positive and finite [kg], got {mass!r}")
    _check_solid(mesh)
    # trimesh integrates at mesh.density (default 1): rescale to the wanted total mass.
    return np.asarray(mesh.moment_inertia, dtype=np.float64) * (mass / mesh.mass)


# ---------------------------------------------------------------------------------------------
# Procedural objects


def _table_sizes() -> np.ndarray:
    """(2, 3) [m]: the per-axis min and max of the CBF table's sizes."""
    sizes = np.array([s.size for s in _packaged()])
    return np.stack([sizes.min(0), sizes.max(0)])


def _check_range(size_range) -> np.ndarray:
    if size_range is None:
        return _table_sizes()
    r = np.asarray(size_range, dtype=np.float64)
    if r.shape != (2, 3) or not np.all(np.isfinite(r)) or np.any(r[0] <= 0) or np.any(r[0] > r[1]):
        raise ValueError(
            f"size_range must be (2, 3) [m]: per-axis (min, max) with 0 < min <= max, got "
            f"{np.asarray(size_range).tolist()}"
        )
    if min(r[0, 0], r[0, 1]) > r[1, 2]:
        raise ValueError(
            f"size_range admits no capsule (needs size_z >= min(size_x, size_y)): min x-y "
            f"{min(r[0, 0], r[0, 1]):.3g} m > max z {r[1, 2]:.3g} m, got {r.tolist()}"
        )
    return r


def hand_held(spec: ObjectSpec) -> ObjectSpec:
    """``spec`` with its mass and friction clipped into :data:`HAND_HELD_MASS` and
    :data:`HAND_HELD_FRICTION` (the same spec where they are in range): the physics the
    synthetic data give a catalogue object (see the ranges for why; CBF's A0 and D0 change)."""
    mass = float(np.clip(spec.mass, *HAND_HELD_MASS))
    friction = float(np.clip(spec.friction, *HAND_HELD_FRICTION))
    if (mass, friction) == (spec.mass, spec.friction):
        return spec
    return dataclasses.replace(spec, mass=mass, friction=friction)


def random_objects(n: int, *, seed: int, size_range=None) -> list[ObjectSpec]:
    """``n`` procedural objects, deterministic for ``seed`` (a non-negative int).

    shape: uniform over ``PROCEDURAL_SHAPES``. size (3,) [m]: each axis log-uniform in
    ``size_range`` (2, 3) [m] rows (min, max), default the per-axis min..max of the CBF table
    (x, y 10-152 mm, z 2-300 mm); log-uniform because the range spans two decades, where a
    uniform draw would make nearly every object larger than the table's median. Capsules are
    redrawn until size_z >= min(size_x, size_y). mass [kg]: 500 kg/m3 times the volume of
    :func:`object_mesh` (paper Sec. 3.2), clipped into :data:`HAND_HELD_MASS`. friction:
    uniform in :data:`HAND_HELD_FRICTION`. ids are ``proc_<shape>_<index:04d>``; category
    "procedural".

    Object i depends only on (seed, i), so ``random_objects(8, seed=s)`` is the prefix of
    ``random_objects(16, seed=s)``.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    log_range = tuple(map(tuple, np.log(_check_range(size_range))))
    return [_random_object(int(seed), i, log_range) for i in range(int(n))]


@lru_cache(maxsize=4096)
def _random_object(seed: int, i: int, log_range: tuple) -> ObjectSpec:
    """Procedural object i of ``seed`` (sizes log-uniform in ``log_range``, (2, 3) as tuples);
    cached, as its mesh is built for the mass (spec_by_id asks for one object at a time)."""
    lo, hi = np.asarray(log_range)
    rng = np.random.default_rng((seed, i))
    shape = PROCEDURAL_SHAPES[int(rng.integers(len(PROCEDURAL_SHAPES)))]
    for _ in range(_MAX_TRIES):
        size = np.exp(rng.uniform(lo, hi))
        if shape != "capsule" or size[2] >= min(size[0], size[1]):
            break
    else:  # only for ranges where capsules are possible but vanishingly rare
        raise ValueError(f"no capsule size found in {_MAX_TRIES} draws from size_range")
    friction = rng.uniform(*HAND_HELD_FRICTION)
    mass = density_mass(_shape_mesh(shape, size, 64), _DEFAULT_DENSITY)
    return ObjectSpec(
        id=f"proc_{shape}_{i:04d}",
        category="procedural",
        shape=shape,
        size=tuple(size),
        mass=float(np.clip(mass, *HAND_HELD_MASS)),
        friction=friction,
        source="procedural",
    )


def catalogue(n_random: int = 0, *, seed: int = 0) -> tuple[ObjectSpec, ...]:
    """The 22 CBF objects (table order) followed by ``random_objects(n_random, seed=seed)``."""
    return cbf_objects() + tuple(random_objects(n_random, seed=seed))


@lru_cache(maxsize=256)
def spec_by_id(object_id: str, *, seed: int = 0) -> ObjectSpec:
    """The catalogue object named ``object_id``: a CBF id (``C1``) or a procedural one
    (``proc_<shape>_<index>``, of ``random_objects(..., seed=seed)``; the synthetic dataset's
    mesh references ``catalogue:<id>`` use seed 0). Raises ValueError for an unknown id."""
    cbf = {s.id: s for s in cbf_objects()}
    if object_id in cbf:
        return cbf[object_id]
    parts = object_id.split("_")
    if len(parts) == 3 and parts[0] == "proc" and parts[1] in PROCEDURAL_SHAPES \
            and parts[2].isdigit():
        index = int(parts[2])
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        spec = _random_object(int(seed), index, tuple(map(tuple, np.log(_table_sizes()))))
        if spec.id == object_id:
            return spec
        raise ValueError(f"catalogue object {object_id!r}: procedural object {index} of seed "
                         f"{seed} is {spec.id!r}, not a {parts[1]}")
    raise ValueError(f"unknown catalogue object {object_id!r}: expected a CBF id "
                     f"({', '.join(cbf)}) or proc_<shape>_<index> with shape in "
                     f"{PROCEDURAL_SHAPES}")
