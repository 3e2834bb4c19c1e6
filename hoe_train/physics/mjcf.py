"""The MuJoCo model (MJCF) of a :class:`~hoe_train.physics.scene.Scene`, and per-world states.

One MJCF string drives MuJoCo C and mujoco-warp alike. Layout of the generated model:

- the palm is a mocap body (kinematic, infinite mass): its pose per world is the sampled root
  rotation and translation; the finger links hang below it as nested bodies, one hinge per
  DoF of ``tree.dof`` in the order of :func:`~hoe_train.hand.dof.hinges` (so qpos[:n] is
  vartheta[3:]), each held at its target by a position actuator (PD: kp, kv);
- the object is a free body after the hand: qpos[n:n + 7] (position, quaternion w x y z),
  qvel[n:n + 6] (linear velocity, world frame; angular velocity, local frame);
- each hand link has one collision geom, ``<link>_geom``: its ellipsoid, or, for a scene with
  ``link_vertices`` (the paper's Table 3 ablation "w/o Ellipsoids"), a mesh geom on the asset
  ``<link>_mesh`` whose vertices are in the link body's frame (MuJoCo collides with its convex
  hull). The links' inertials are the ellipsoids' in both cases (the palm, a mocap body, gets
  the inertial MuJoCo infers from its ellipsoid geom, written out for the mesh geom);
- hand geoms collide with the object only (contype/conaffinity), never with each other;
- two contact sensors, read as one block of :data:`SENSOR_DIM` values per step: the net
  hand-on-object wrench (``hand_on_object``, ``reduce="netforce"``) [m, f (3), tau_P (3), P (3)]:
  the number of contacts, the force and the torque about the force-weighted contact centroid
  P, in the scene frame; then the signed distance [m] of the deepest hand-object contact
  (``hand_depth``, ``reduce="mindist"``; negative inside, 0 without contact).

Everything is in the scene frame of ``scene.py`` (camera axes, palm at the origin, metres).
"""

from __future__ import annotations

import functools
import hashlib
import re
import xml.etree.ElementTree as ET
from collections import OrderedDict
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import torch

from ..geometry.rotations import euler_to_matrix, matrix_to_quaternion
from ..hand.dof import ROOT_ORDER
from ..hand.tree import HandTree
from .config import PhysicsConfig
from .scene import Scene

__all__ = ["scene_mjcf", "mesh_assets", "compile_error", "Layout", "layout", "world_states",
           "SENSOR_DIM", "root_pose", "quat_from_matrix", "geom_roles", "object_key",
           "write_scene_values"]

SENSOR_DIM = 11  # found, force (3), torque (3), pos (3); the deepest contact's distance
_HAND_BITS = dict(contype="0", conaffinity="1")
_OBJECT_BITS = dict(contype="1", conaffinity="0")
_MJCF_DENSITY = 1000.0  # kg/m^3: MuJoCo's default geom density (the mocap palm's inertial)


class Layout(NamedTuple):
    """Where things sit in the compiled model's vectors (see the module docstring)."""

    n_hinge: int
    nq: int
    nv: int
    obj_qpos: int
    obj_qvel: int


def layout(scene: Scene) -> Layout:
    n = scene.dof
    return Layout(n, n + 7, n + 6, n, n)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4), w x y z, w >= 0."""
    return matrix_to_quaternion(torch.as_tensor(np.asarray(rot, dtype=np.float64))).numpy()


class _Memo:
    """A bounded map from the bytes of float64 arrays to a value computed from them: the same
    function of the same numbers, so a hit returns exactly what a miss computes (arrays are
    returned as copies)."""

    def __init__(self, fn, size: int) -> None:
        self.fn, self.size, self.items = fn, size, OrderedDict()

    def __call__(self, *arrays: np.ndarray):
        arrays = tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrays)
        h = hashlib.sha1()
        for a in arrays:
            h.update(a.tobytes())
        key = (tuple(a.shape for a in arrays), h.digest())
        if key in self.items:
            self.items.move_to_end(key)
        else:
            self.items[key] = self.fn(*arrays)
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        value = self.items[key]
        if isinstance(value, tuple):
            return tuple(v.copy() if isinstance(v, np.ndarray) else v for v in value)
        return value.copy() if isinstance(value, np.ndarray) else value


def _root(rest: np.ndarray, euler: np.ndarray, translation: np.ndarray):
    rot = torch.as_tensor(rest) @ euler_to_matrix(torch.as_tensor(euler), ROOT_ORDER)
    return translation, quat_from_matrix(rot.numpy())


# Every scene of a hand repeats its links' rest rotations (the template's, whatever beta) and
# its object's mesh parts: their quaternions and their vertex text are computed once. A scene's
# object quaternion and palm pose are asked for by its MJCF, its start states and its written
# values (``write_scene_values``): computed once too.
_link_quat_value = _Memo(quat_from_matrix, 256)
_link_quat = _Memo(lambda rot: _fmt(_link_quat_value(rot)), 256)
_vertex_text = _Memo(_fmt, 512)
_object_quat = _Memo(quat_from_matrix, 4096)
_root_pose = _Memo(_root, 4096)


def root_pose(hand: Scene | HandTree, vartheta: np.ndarray, translation: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Palm poses for N samples of a scene's (or a tree's) hand: vartheta (N, 3 + dof),
    translation (N, 3) [m] -> positions (N, 3) and quaternions (N, 4) w x y z, with
    R_palm = rest_0 @ R_xyz(vartheta[:3]) as in :class:`~hoe_train.hand.model.HandModel`."""
    tree = hand.tree if isinstance(hand, Scene) else hand
    return _root_pose(tree.links[0].joint_rotation, np.asarray(vartheta)[:, :3], translation)


def _ellipsoid_mass(radii: np.ndarray, density: float) -> tuple[float, np.ndarray]:
    """A solid ellipsoid's mass [kg] and principal inertia (3,) [kg m^2]."""
    a, b, c = radii
    mass = density * 4.0 / 3.0 * np.pi * a * b * c
    return mass, mass / 5.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


def _ellipsoid_inertial(radii: np.ndarray, density: float) -> dict[str, str]:
    """A solid ellipsoid's mass [kg] and principal inertia [kg m^2] as MJCF attributes."""
    mass, inertia = _ellipsoid_mass(radii, density)
    return dict(mass=f"{mass:.9g}", diaginertia=_fmt(inertia))


def mesh_assets(scene: Scene) -> dict[str, np.ndarray]:
    """The scene's mesh assets by MJCF name, (V, 3) [m] vertices each: ``object_part<i>``
    (object part i, object frame), then ``<link>_mesh`` (``link_vertices``, link frames)."""
    meshes = {f"object_part{i}": part for i, part in enumerate(scene.obj.parts)}
    if scene.link_vertices is not None:
        for link, verts in zip(scene.tree.links, scene.link_vertices, strict=True):
            meshes[f"{link.name}_mesh"] = verts
    return meshes


def compile_error(scene: Scene, exc: Exception) -> ValueError:
    """MuJoCo's compile error for ``scene`` as a ValueError naming the scene, the element
    (object part / hand link, its geom and mesh) and MuJoCo's cause."""
    cause = str(exc).strip()
    found = re.search(r"Element name '([^']+)'", cause)
    name = found.group(1) if found else ""
    part = re.fullmatch(r"object_(?:part|geom)(\d+)", name)
    link = re.fullmatch(r"(.+)_(?:mesh|geom)", name)
    if part:
        what = (f"object part {part.group(1)} (geom 'object_geom{part.group(1)}', mesh "
                f"'object_part{part.group(1)}')")
    elif link and any(li.name == link.group(1) for li in scene.tree.links):
        what = f"hand link {link.group(1)} (geom '{link.group(1)}_geom', mesh '{name}')"
    else:
        what = f"element {name!r}" if name else "the model"
    first = cause.splitlines()[0] if cause else type(exc).__name__
    return ValueError(f"scene {scene.name!r}: MuJoCo could not compile {what}: "
                      f"{first.removeprefix('Error: ')}")


def scene_mjcf(scene: Scene, cfg: PhysicsConfig | None = None, *, pad_parts: int = 0,
               extra_meshes: Mapping[str, np.ndarray] | None = None) -> str:
    """The MJCF of ``scene`` under ``cfg`` (defaults: :class:`PhysicsConfig`).

    For mujoco-warp's per-world meshes (``backend_warp``) only: ``pad_parts`` adds object mesh
    geoms up to that many (on the mesh of part 0; the object's explicit inertial keeps its mass
    and inertia), which the backend hides per world; ``extra_meshes`` (name -> (V, 3) [m])
    adds unreferenced mesh assets.
    """
    cfg = cfg or PhysicsConfig()
    n_parts = len(scene.obj.parts)
    if pad_parts and (not n_parts or pad_parts < n_parts):
        raise ValueError(f"scene {scene.name!r}: pad_parts={pad_parts} needs a mesh object of at "
                         f"most that many parts, it has {n_parts}")
    friction = scene.obj.friction if scene.obj.friction is not None else cfg.friction
    contact = dict(friction=f"{friction:.6g} 0.005 0.0001", solref=_fmt(cfg.solref),
                   condim=str(cfg.condim))
    root = ET.Element("mujoco", model=scene.name)
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=f"{cfg.timestep:.9g}", gravity=_fmt(cfg.gravity),
                  integrator=cfg.integrator, iterations=str(cfg.iterations),
                  ls_iterations=str(cfg.ls_iterations), cone=cfg.cone,
                  impratio=f"{cfg.impratio:.9g}",
                  noslip_iterations=str(cfg.noslip_iterations))
    asset = ET.SubElement(root, "asset")
    # The vertex lists go in after serialising (ElementTree would scan the long number lists
    # for characters to escape, which they never hold): a placeholder per mesh until then.
    vertex_text = {}
    for i, (name, verts) in enumerate({**mesh_assets(scene), **(extra_meshes or {})}.items()):
        vertex_text[f'vertex="@mesh{i}@"'] = f'vertex="{_vertex_text(verts)}"'
        ET.SubElement(asset, "mesh", name=name, vertex=f"@mesh{i}@")
    meshes = scene.link_vertices is not None
    world = ET.SubElement(root, "worldbody")

    tree = scene.tree
    bodies: dict[int, ET.Element] = {}
    actuators = []
    for k, link in enumerate(tree.links):
        if link.parent < 0:
            pos, quat = root_pose(scene, scene.vartheta[None], scene.translation[None])
            body = ET.SubElement(world, "body", name=link.name, mocap="true", pos=_fmt(pos[0]),
                                 quat=_fmt(quat[0]))
            if meshes:  # what MuJoCo infers from the ellipsoid geom (kinematic: unused)
                ET.SubElement(body, "inertial", pos=_fmt(link.ellipsoid_offset),
                              **_ellipsoid_inertial(link.radii, _MJCF_DENSITY))
        else:
            body = ET.SubElement(bodies[link.parent], "body", name=link.name,
                                 pos=_fmt(link.joint_xyz), quat=_link_quat(link.joint_rotation))
            for h in link.hinges:
                ET.SubElement(body, "joint", name=h.name, type="hinge",
                              axis=_fmt(np.eye(3)[h.axis]), range=_fmt((h.lower, h.upper)),
                              armature=f"{cfg.armature:.6g}")
                actuators.append(h)
            ET.SubElement(body, "inertial", pos=_fmt(link.ellipsoid_offset),
                          mass=f"{link.mass:.9g}", diaginertia=_fmt(link.inertia))
        if meshes:
            ET.SubElement(body, "geom", name=f"{link.name}_geom", type="mesh",
                          mesh=f"{link.name}_mesh", **contact, **_HAND_BITS)
        else:
            ET.SubElement(body, "geom", name=f"{link.name}_geom", type="ellipsoid",
                          size=_fmt(link.radii), pos=_fmt(link.ellipsoid_offset), **contact,
                          **_HAND_BITS)
        bodies[k] = body

    obj = scene.obj
    body = ET.SubElement(world, "body", name="object", pos=_fmt(obj.position),
                         quat=_fmt(_object_quat(obj.rotation)))
    ET.SubElement(body, "freejoint", name="object_free")
    i_ = obj.inertia
    ET.SubElement(body, "inertial", pos=_fmt(obj.com), mass=f"{obj.mass:.9g}",
                  fullinertia=_fmt((i_[0, 0], i_[1, 1], i_[2, 2], i_[0, 1], i_[0, 2], i_[1, 2])))
    if obj.parts:
        for i in range(max(n_parts, pad_parts)):
            ET.SubElement(body, "geom", name=f"object_geom{i}", type="mesh",
                          mesh=f"object_part{i if i < n_parts else 0}", **contact,
                          **_OBJECT_BITS)
    else:
        ET.SubElement(body, "geom", name="object_geom0", type="ellipsoid", size=_fmt(obj.radii),
                      **contact, **_OBJECT_BITS)

    act = ET.SubElement(root, "actuator")
    for h in actuators:
        ET.SubElement(act, "position", name=f"pd_{h.name}", joint=h.name, kp=f"{cfg.kp:.6g}",
                      kv=f"{cfg.kv:.6g}", ctrlrange=_fmt((h.lower, h.upper)))
    sensor = ET.SubElement(root, "sensor")
    ET.SubElement(sensor, "contact", name="hand_on_object", body1="object",
                  subtree2=tree.links[0].name, data="found force torque pos", reduce="netforce",
                  num="1")
    ET.SubElement(sensor, "contact", name="hand_depth", body1="object",
                  subtree2=tree.links[0].name, data="dist", reduce="mindist", num="1")
    text = ET.tostring(root, encoding="unicode")
    return re.sub(r'vertex="@mesh\d+@"', lambda m: vertex_text[m.group(0)], text)


def object_key(scene: Scene, pad_parts: int = 0) -> bytes:
    """A digest of what :func:`scene_mjcf` (under one config, at ``pad_parts``) takes from a
    scene with ellipsoid links besides what :func:`write_scene_values` writes: the DoF form,
    the links' names, parents and hinges, and the object's collision parts, mass properties
    and friction. Scenes of one key compile to models that differ only in those values."""
    obj = scene.obj
    h = hashlib.sha1(repr((scene.dof, max(pad_parts, len(obj.parts)), obj.mass, obj.friction,
                           [(li.name, li.parent, [(x.name, x.axis, x.lower, x.upper)
                                                  for x in li.hinges])
                            for li in scene.tree.links])).encode())
    for a in (*obj.parts, obj.com, obj.inertia, obj.radii):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(repr(a.shape).encode() + a.tobytes())
    return h.digest()


def write_scene_values(model, scene: Scene) -> None:
    """Write into ``model`` (an MjModel compiled from :func:`scene_mjcf` of a scene of the same
    :func:`object_key`, ellipsoid links) what ``scene``'s MJCF says differently: each link's
    joint frame, ellipsoid (geom size, offset, bounds), mass and inertia, the palm's pose (and
    the inertial MuJoCo infers for it from its ellipsoid), the object's pose (its body and
    ``qpos0``). ``mujoco.mj_setConst`` then derives the rest (subtree masses, inverse weights,
    actuator accelerations): the model is ``scene``'s, but for the MJCF's 9-digit rounding of
    these values."""
    import mujoco

    body = functools.partial(mujoco.mj_name2id, model, mujoco.mjtObj.mjOBJ_BODY)
    geom = functools.partial(mujoco.mj_name2id, model, mujoco.mjtObj.mjOBJ_GEOM)
    for link in scene.tree.links:
        b, g = body(link.name), geom(f"{link.name}_geom")
        if link.parent < 0:
            pos, quat = root_pose(scene, scene.vartheta[None], scene.translation[None])
            model.body_pos[b], model.body_quat[b] = pos[0], quat[0]
            mass, inertia = _ellipsoid_mass(link.radii, _MJCF_DENSITY)  # inferred from the geom
        else:
            model.body_pos[b] = link.joint_xyz
            model.body_quat[b] = _link_quat_value(link.joint_rotation)
            mass, inertia = link.mass, link.inertia
        model.body_ipos[b], model.body_mass[b], model.body_inertia[b] = (
            link.ellipsoid_offset, mass, inertia)
        model.geom_size[g], model.geom_pos[g] = link.radii, link.ellipsoid_offset
        model.geom_rbound[g] = np.max(link.radii)
        model.geom_aabb[g] = np.concatenate((np.zeros(3), link.radii))
    b = body("object")
    quat = _object_quat(scene.obj.rotation)
    model.body_pos[b], model.body_quat[b] = scene.obj.position, quat
    lay = layout(scene)
    for q in (model.qpos0, model.qpos_spring):
        q[lay.obj_qpos:lay.obj_qpos + 3], q[lay.obj_qpos + 3:lay.obj_qpos + 7] = (
            scene.obj.position, quat)


def geom_roles(scene: Scene, names) -> tuple[np.ndarray, np.ndarray]:
    """What each geom of a model compiled from :func:`scene_mjcf` is, from ``names`` (geom g's
    name, ``names[g]``): (link, part) (ngeom,) int, link k (MANO order) for ``<link k>_geom``,
    object part i for ``object_geom<i>``, -1 for neither."""
    links = {f"{li.name}_geom": k for k, li in enumerate(scene.tree.links)}
    link = np.array([links.get(n, -1) for n in names], dtype=np.int64)
    part = np.array([int(m.group(1)) if (m := re.fullmatch(r"object_geom(\d+)", n or ""))
                     else -1 for n in names], dtype=np.int64)
    return link, part


class WorldStates(NamedTuple):
    """Initial per-world arrays for N samples (float64): qpos (N, nq), qvel (N, nv), ctrl
    (N, n), mocap_pos (N, 3), mocap_quat (N, 4)."""

    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray


def world_states(scene: Scene, vartheta: np.ndarray, translation: np.ndarray) -> WorldStates:
    """Start states of N rollouts: the hand at its sampled pose (joints at their targets, at
    rest), the object at rest in its estimated pose.

    vartheta (N, 3 + dof) [rad], translation (N, 3) [m].
    """
    vartheta = np.asarray(vartheta, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    n = len(vartheta)
    lay = layout(scene)
    if vartheta.shape != (n, 3 + lay.n_hinge) or translation.shape != (n, 3):
        raise ValueError(f"world_states: vartheta must be (N, {3 + lay.n_hinge}) and translation "
                         f"(N, 3), got {vartheta.shape} and {translation.shape}")
    qpos = np.zeros((n, lay.nq))
    qpos[:, :lay.n_hinge] = vartheta[:, 3:]
    qpos[:, lay.obj_qpos:lay.obj_qpos + 3] = scene.obj.position
    qpos[:, lay.obj_qpos + 3:lay.obj_qpos + 7] = _object_quat(scene.obj.rotation)
    pos, quat = root_pose(scene, vartheta, translation)
    return WorldStates(qpos, np.zeros((n, lay.nv)), vartheta[:, 3:].copy(), pos, quat)
