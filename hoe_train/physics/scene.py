"""The simulated hand-object scene: one description that every physics backend is built from.

Frame: the scene frame has the camera's axes (x right, y down, z forward, so gravity is +y) and
its origin at the estimated palm centre; metres, kilograms, radians. The hand is the personalised
16-link tree of :func:`~hoe_train.hand.tree.hand_tree`, its palm a kinematic root placed by the
root rotation (vartheta[:3], intrinsic XYZ) and a translation t; the object is a free rigid body
whose collision shape is its mesh's convex hull, a given convex decomposition, or its ellipsoid.
The hand links collide with their ellipsoids, or (``Scene.link_vertices``, the paper's Table 3
ablation "w/o Ellipsoids") with the convex hulls of mesh segments: see ``link_meshes.py``.

Nothing here imports an engine: see ``mjcf.py`` for the MuJoCo model and ``backend_*.py`` for
the simulators.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from ..hand.dof import clamp_vartheta, theta_to_vartheta, vartheta_dim
from ..hand.model import HandModel
from ..hand.template import default_template
from ..hand.tree import HandTree, hand_tree
from .config import BOUNDS
from .link_meshes import LINK_MODES, check_link_vertices, with_link_meshes

__all__ = ["ObjectBody", "Scene", "object_from_mesh", "object_from_ellipsoid",
           "scene_from_state", "check_hand", "DEFAULT_DENSITY"]

DEFAULT_DENSITY = 500.0  # kg/m^3 for objects without a measured mass (paper Sec. 3.2)
_MIN_VOLUME = 1e-9  # m^3 (1 mm^3): below this a mesh has "no volume" (flat or open)


def _finite(name: str, value, shape) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


def _rotation(name: str, value) -> np.ndarray:
    rot = _finite(name, value, (3, 3))
    if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-4 or np.linalg.det(rot) < 0:
        raise ValueError(f"{name} must be a rotation matrix (orthonormal, det +1), got "
                         f"{rot.tolist()}")
    return rot


def _length(x: float) -> str:
    return f"{x * 1e3:.3g} mm" if x < 0.1 else f"{x:.3g} m"


def _span(bounds: tuple[float, float], unit: str = "") -> str:
    """A closed interval as the errors print it: "[1 mm, 0.2 m]" (unit "m") or "[0.001, 2]"."""
    if unit == "m":
        return f"[{_length(bounds[0])}, {_length(bounds[1])}]"
    return f"[{bounds[0]:g}, {bounds[1]:g}]" + (f" {unit}" if unit else "")


def _outside(values, bounds: tuple[float, float]) -> np.ndarray:
    """Boolean mask of the entries of ``values`` outside the closed ``bounds`` (NaN included)."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return ~((v >= bounds[0]) & (v <= bounds[1]))


def check_hand(tree: HandTree, where: str, beta=None) -> None:
    """Raise ValueError unless every semi-axis of every link of ``tree`` lies within
    ``BOUNDS.hand_radius``: the message names ``where``, the first such link, the axis and the
    radius, and with ``beta`` (16, 3) (the tree's, on the default template) the offset that gave
    it and the range of beta the bounds admit there."""
    radii = np.stack([link.radii for link in tree.links])  # (16, 3) [m]
    bad = _outside(radii, BOUNDS.hand_radius)
    if not bad.any():
        return
    k, a = (int(i) for i in np.argwhere(bad)[0])
    msg = (f"{where}: hand link {k} ({tree.links[k].name}) radius {radii[k, a]:.3g} m along axis "
           f"{a} is outside {_span(BOUNDS.hand_radius, 'm')}")
    if beta is not None:
        r_bar = float(default_template().radii[k, a])
        lo, hi = (math.log(b / r_bar) for b in BOUNDS.hand_radius)
        msg += (f"; beta[{k}, {a}] = {float(np.asarray(beta)[k, a]):.3g} (r = {_length(r_bar)} x "
                f"exp(beta)), where the bounds admit beta in [{lo:.2f}, {hi:.2f}]")
    if bad.sum() > 1:
        msg += f" ({int(bad.sum())} link radii out of range in all)"
    raise ValueError(msg)


def _check_object(where: str, radii, mass, friction, position, *, mesh: bool,
                  mass_source: str = "") -> None:
    """Raise ValueError unless the object's radii (3,) [m] (a mesh's bounding-box half-extents),
    mass [kg], friction (None: the default) and position (3,) [m] lie within :data:`BOUNDS`;
    the message names ``where``, the quantity and its value (``mass_source``: how the mass was
    derived)."""
    bad = _outside(radii, BOUNDS.object_radius)
    if bad.any():
        a = int(np.argmax(bad))
        what = "bounding-box half-extent" if mesh else "radius"
        raise ValueError(f"{where}: {what} {float(np.asarray(radii)[a]):.3g} m along axis {a} "
                         f"is outside {_span(BOUNDS.object_radius, 'm')}")
    if _outside(mass, BOUNDS.object_mass):
        raise ValueError(f"{where}: mass {mass:.3g} kg{mass_source} is outside "
                         f"{_span(BOUNDS.object_mass, 'kg')}")
    if friction is not None and _outside(friction, BOUNDS.friction):
        raise ValueError(f"{where}: friction {friction:.3g} is outside "
                         f"{_span(BOUNDS.friction)}")
    with np.errstate(over="ignore"):
        distance = float(np.linalg.norm(position))
    if not distance <= BOUNDS.object_distance:
        raise ValueError(f"{where}: position {np.asarray(position).tolist()} is {distance:.3g} m "
                         f"from the palm centre, beyond {BOUNDS.object_distance:g} m")


@dataclasses.dataclass(frozen=True)
class ObjectBody:
    """The object: collision shape and mass properties in its local frame, and its pose.

    parts: convex pieces, each a (V_i, 3) [m] vertex array in the local frame (the engine takes
    each piece's convex hull); empty for an ellipsoid object. radii (3,) [m]: the ellipsoid's
    semi-axes along the local axes (also the size used to normalise the torque term).
    rotation (3, 3) local-to-scene and position (3,) [m]: the local frame's pose in the scene.
    mass [kg]; com (3,) [m] local; inertia (3, 3) [kg m^2] about the centre of mass, local axes.
    friction: hand-object Coulomb coefficient, or None for the physics configuration's default.
    radii, mass and friction must lie within :data:`~hoe_train.physics.config.BOUNDS`.
    """

    parts: tuple[np.ndarray, ...]
    radii: np.ndarray
    rotation: np.ndarray
    position: np.ndarray
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    friction: float | None = None
    name: str = "object"

    def __post_init__(self):
        _check_object(f"object {self.name!r}", self.radii, self.mass, self.friction,
                      self.position, mesh=bool(self.parts))

    @property
    def half_extent(self) -> float:
        """Mean half-extent [m] of the object's local bounding box (ellipsoid: mean radius)."""
        if not self.parts:
            return float(np.mean(self.radii))
        pts = np.concatenate(self.parts)
        return float(np.mean((pts.max(0) - pts.min(0)) / 2))


def _number(value, key: str, where: str, unit: str = "") -> float:
    """A given mass or friction as a positive finite float, else ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{where}: {key} must be a positive finite number{unit}, got {value!r}")
    return float(value)


def _mass(mass, density: float, volume: float, where: str) -> tuple[float, str]:
    """(the body's mass [kg], how it was derived) from a given ``mass`` or density x volume."""
    if mass is not None:
        return _number(mass, "mass", where, " [kg]"), ""
    density = _number(density, "density", where, " [kg/m^3]")
    return density * volume, f" (density {density:g} kg/m^3 x volume {volume:.3g} m^3)"


def object_from_mesh(mesh, rotation, position, *, mass: float | None = None,
                     friction: float | None = None, density: float = DEFAULT_DENSITY,
                     parts=None, collision: str = "auto", name: str = "object") -> ObjectBody:
    """An object from a watertight mesh (trimesh.Trimesh) in its local frame [m].

    Mass properties come from the solid mesh: ``mass`` [kg] if given (the measured value), else
    ``density`` [kg/m^3] times the volume. ``parts``: a given convex decomposition (sequence of
    (V_i, 3) vertex arrays, local frame); without one, ``collision`` picks the collision shapes
    (:func:`hoe_train.physics.decompose.collision_parts`): "auto" (the convex hull of a convex
    mesh, a V-HACD decomposition of a concave one), "hull" or "decompose". Raises ValueError for
    a mesh without volume.
    """
    import trimesh  # the mass properties; kept out of module import

    where = f"object {name!r}"
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{where}: mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) < 4 or not mesh.is_watertight or not mesh.volume > _MIN_VOLUME:
        raise ValueError(f"{where}: the mesh has no volume (watertight={mesh.is_watertight}, "
                         f"volume={float(mesh.volume):.3g} m^3, {len(mesh.faces)} faces); a "
                         "physics body needs a closed solid of at least 1 mm^3")
    verts = _finite(f"{where} vertices", mesh.vertices, mesh.vertices.shape)
    ext = (verts.max(0) - verts.min(0)) / 2
    mass, source = _mass(mass, density, float(mesh.volume), where)
    friction = None if friction is None else _number(friction, "friction", where)
    rotation = _rotation(f"{where} rotation", rotation)
    position = _finite(f"{where} position", position, (3,))
    _check_object(where, ext, mass, friction, position, mesh=True,
                  mass_source=source)  # before any V-HACD decomposition
    inertia = np.asarray(mesh.moment_inertia, dtype=np.float64) * (mass / float(mesh.mass))
    if parts is None:
        from .decompose import collision_parts

        parts = collision_parts(mesh, collision, name=name)
    else:
        parts = tuple(_finite(f"{where} part {i}", p, np.shape(p)) for i, p in enumerate(parts))
        if not parts or any(p.ndim != 2 or p.shape[1] != 3 or len(p) < 4 for p in parts):
            raise ValueError(f"{where}: parts must be (V_i, 3) vertex arrays with V_i >= 4")
    return ObjectBody(parts, ext, rotation, position, mass,
                      np.asarray(mesh.center_mass, dtype=np.float64), inertia, friction, name)


def object_from_ellipsoid(radii, rotation, position, *, mass: float | None = None,
                          friction: float | None = None, density: float = DEFAULT_DENSITY,
                          name: str = "object") -> ObjectBody:
    """An ellipsoid object: semi-axes ``radii`` (3,) [m] along its local axes, solid; mass
    ``mass`` [kg], else ``density`` [kg/m^3] x volume. Raises ValueError for radii, mass or
    friction outside :data:`~hoe_train.physics.config.BOUNDS`."""
    where = f"object {name!r}"
    r = _finite(f"{where} radii", radii, (3,))
    mass, source = _mass(mass, density, 4.0 / 3.0 * math.pi * float(np.prod(r)), where)
    friction = None if friction is None else _number(friction, "friction", where)
    rotation = _rotation(f"{where} rotation", rotation)
    position = _finite(f"{where} position", position, (3,))
    _check_object(where, r, mass, friction, position, mesh=False, mass_source=source)
    a, b, c = r
    inertia = np.diag(mass / 5.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b]))
    return ObjectBody((), r, rotation, position, mass, np.zeros(3), inertia, friction, name)


@dataclasses.dataclass(frozen=True)
class Scene:
    """One hand-object scene to simulate.

    tree: the personalised hand; vartheta (3 + dof,) [rad]: the estimated pose (root XYZ Euler,
    then the local hinges of ``tree.dof``); translation (3,) [m]: the estimated root
    translation (zero: the palm at the scene origin); obj: the object.

    link_vertices: the hand links' collision shapes. None (default): each link collides with
    its ellipsoid. Else 16 (V_i, 3) [m] vertex arrays, MANO link order, each in its link body's
    frame (:func:`~hoe_train.physics.link_meshes.link_frames`): link i collides with their
    convex hull instead (paper Table 3, "w/o Ellipsoids"; build them with
    :func:`~hoe_train.physics.link_meshes.with_link_meshes`). Mass and inertia of the links are
    their ellipsoids' either way. Being link-local, they move with the links:
    ``dataclasses.replace(scene, vartheta=...)`` keeps them (as the sampler does); a new
    ``tree`` needs new ones.

    Every link's radii must lie within :data:`~hoe_train.physics.config.BOUNDS` (see
    :func:`check_hand`), as the object's must (:class:`ObjectBody`).
    """

    tree: HandTree
    vartheta: np.ndarray
    translation: np.ndarray
    obj: ObjectBody
    name: str = "scene"
    link_vertices: tuple[np.ndarray, ...] | None = None

    def __post_init__(self):
        n = vartheta_dim(self.tree.dof)
        _finite(f"scene {self.name!r} vartheta", self.vartheta, (n,))
        _finite(f"scene {self.name!r} translation", self.translation, (3,))
        check_hand(self.tree, f"scene {self.name!r}")
        if self.link_vertices is not None:
            object.__setattr__(self, "link_vertices", check_link_vertices(
                self.link_vertices, f"scene {self.name!r} link_vertices"))

    @property
    def dof(self) -> int:
        return self.tree.dof

    @property
    def links(self) -> str:
        """The hand links' collision shapes: "ellipsoid" or "mesh" (see ``link_vertices``)."""
        return "ellipsoid" if self.link_vertices is None else "mesh"


def scene_from_state(beta, theta, phi=None, *, obj: ObjectBody | None = None, mesh=None,
                     mass: float | None = None, friction: float | None = None, dof: int = 20,
                     name: str = "scene", links: str = "ellipsoid", link_points=None,
                     collision: str = "auto") -> Scene:
    """The scene of one estimated state S(beta, theta, phi) (paper "Scene initialization").

    beta (16, 3), theta (16, 3) [rad], phi (9,): one state as in :class:`HandModel`; the palm
    centre is the scene origin. The object is ``obj`` if given (its pose in the scene frame),
    else ``mesh`` (a trimesh in the object ellipsoid's local frame, as the object catalogue
    builds them) placed at the pose phi gives (collision shapes: ``collision``, see
    :func:`object_from_mesh`), else the ellipsoid phi describes. theta becomes
    the Euler form vartheta of ``dof`` (20: projected onto the anatomical hinges and clipped to
    their limits).

    links: the hand's collision shapes, "ellipsoid" (the paper's model) or "mesh" (its Table 3
    ablation "w/o Ellipsoids": each link collides with the convex hull of its surface segment,
    see :mod:`~hoe_train.physics.link_meshes`). link_points (only with "mesh"): 16 (V_i, 3)
    [m] point sets in the scene frame at the scene's initial pose (vartheta, the palm centre at
    the origin), MANO link order; None: the smoothed ellipsoid-hand mesh at that pose, split by
    nearest ellipsoid. Raises ValueError for NaN or wrongly shaped input (for link_points,
    naming the link), and for radii, mass or friction outside
    :data:`~hoe_train.physics.config.BOUNDS`: the hand's first (naming the link, its radius and
    beta), then the object's.
    """
    if links not in LINK_MODES:
        raise ValueError(f"scene {name!r}: links must be one of {LINK_MODES}, got {links!r}")
    if link_points is not None and links != "mesh":
        raise ValueError(f"scene {name!r}: link_points given but links={links!r}; pass "
                         "links='mesh' to collide with them")
    where = f"scene {name!r}"
    b = torch.as_tensor(_finite(f"{where} beta", beta, (16, 3)))[None]
    th = torch.as_tensor(_finite(f"{where} theta", theta, (16, 3)))[None]
    with np.errstate(over="ignore", invalid="ignore"):  # exp(beta) overflows: check_hand says
        tree = hand_tree(b[0], dof=dof)
    check_hand(tree, where, beta=b[0].numpy())  # the hand first: the object's size builds on it
    vartheta = theta_to_vartheta(th, dof)[0].numpy()
    if not np.isfinite(vartheta).all():
        raise ValueError(f"{where}: theta (max |theta| {float(th.abs().max()):.3g} rad) gives a "
                         "non-finite pose: its angles are too large")
    if obj is None:
        if phi is None:
            raise ValueError(f"{where}: give phi (the object's state), obj or both")
        ph = torch.as_tensor(_finite(f"{where} phi", phi, (9,)))[None]
        state = HandModel().double()(b, th, ph)
        rot, pos = state.rotations[0, 0].numpy(), state.centres[0, 0].numpy()
        if not (np.isfinite(rot).all() and np.isfinite(pos).all()):
            raise ValueError(f"{where}: phi {ph[0].tolist()} gives a non-finite object pose: "
                             "its rotation phi[3:6] or offset phi[6:9] is too large")
        if mesh is not None:
            obj = object_from_mesh(mesh, rot, pos, mass=mass, friction=friction,
                                   collision=collision, name=name)
        else:
            radii = state.radii[0, 0].numpy()
            try:
                obj = object_from_ellipsoid(radii, rot, pos, mass=mass, friction=friction,
                                            name=name)
            except ValueError as exc:
                if not _outside(radii, BOUNDS.object_radius).any():
                    raise
                raise ValueError(f"{exc} (the object ellipsoid of phi: radii = palm radii x "
                                 f"exp(phi[0:3]), phi[0:3] = {ph[0, :3].tolist()})") from None
    scene = Scene(tree, vartheta, np.zeros(3), obj, name)
    return with_link_meshes(scene, link_points) if links == "mesh" else scene


def clamp_pose(vartheta: np.ndarray, dof: int) -> np.ndarray:
    """vartheta (N, 3 + dof) clipped to the joint limits (numpy in, numpy out)."""
    return clamp_vartheta(torch.as_tensor(vartheta), dof).numpy()


def vartheta_to_theta_np(vartheta: np.ndarray, dof: int) -> np.ndarray:
    """One pose vartheta (3 + dof,) [rad] -> theta (16, 3) axis-angle [rad] (numpy)."""
    from ..hand.dof import vartheta_to_theta

    return vartheta_to_theta(torch.as_tensor(np.asarray(vartheta, dtype=np.float64))[None],
                             dof)[0].numpy()
