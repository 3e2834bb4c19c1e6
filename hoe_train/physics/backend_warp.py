"""mujoco-warp backend: many worlds of many scenes stepped together on a GPU (or Warp's CPU device).

The same MJCF as the MuJoCo C backend (``mjcf.py``) is compiled by MuJoCo and put on the Warp
device; the worlds of a group of scenes share that Model and one batched Data (nworld = the
number of their worlds). Each of the T steps is ``mujoco_warp.step`` followed by one small kernel of
this module, one thread per world, that

- turns the contact sensor's values (computed in that step's forward pass, on the pre-step pose,
  which the kernel keeps per world) into the hand's wrench on the object, as
  ``rollout.hand_wrench`` does on the host for MuJoCo C (m, f, tau about the centre of mass:
  7 floats a step instead of 10, and no host pass over W x T rows), and records it with the
  object's post-step qpos (7) and linear velocity (3) at the world's step counter (a device
  array, so the loop can be replayed as a graph), and flags non-finite states;
- applies the reset rule of paper Sec. 3.2 exactly, after every step: an object farther than the
  reset distance from its start, or turned more than the reset angle, is put back at rest in its
  start pose (its 7 qpos and 6 qvel slots; the world's solver warm start is cleared, as the
  MuJoCo backend's restart does) and ``reset[w, t]`` is set.

With ``record_contacts``, a second kernel after ``mujoco_warp.step``, one thread per contact slot
of the pool, copies each hand-object contact of a recorded world (point, normal, distance, the
link and part of its geoms, and its force from that step's constraint forces, mujoco-warp's
``contact_force_fn`` in the scene frame) into per-step rows (an atomic counter per step) on the
device; the step loop with it is a second captured graph, so recording costs one small launch a
step and device memory of T x (the recorded worlds' most contacts) rows, 56 bytes each.

Scenes share one Model and one launch unless their structure differs (DoF form; object and
hand links ellipsoid or mesh: mujoco-warp can hide only mesh geoms per world). The Model is
compiled from a union MjModel holding every scene's meshes (object parts, ``link_vertices``);
its batched fields hold each world's scene values (``put_model``'s ``batch_sizes``):
``geom_dataid`` picks the world's meshes, -1 hiding the padding geoms that give every object
the group's most parts, and geom sizes, bounds and poses, body masses and inertias, friction
are the scene's own. The contact slots of all worlds form one pool (sum of their scenes'
shares); constraint rows are per world.

Model, Data, the history buffers and the captured graph of the whole T-step loop are cached per
(group of scenes, worlds per scene, steps), so repeated calls of one shape (the sampler's K
iterations) only reset the Data, copy the new initial states and replay the graph. Warp 1.19
captures graphs on CUDA and on CPU alike (on CPU the replay avoids Python's per-launch cost,
about 25x faster).

Why mujoco-warp itself and not Newton's SolverMuJoCo (../shared/reference/physics.md): that
solver runs the same mujoco-warp underneath, behind a conversion from Newton's own model, and
was slower there (0.26 s per 300-world iteration on an H200 against 0.17 s on an H100); the
scenes here are already one MJCF, which MuJoCo compiles directly, and worlds that differ are
batched per world as above. Newton's other solvers report wrong contact forces (XPBD 1.8x, VBD
3x m g) and its own ellipsoid contacts returned zero normals, so nothing in it serves this
sampler better.

mujoco-warp computes in float32; the results are returned as float64 numpy arrays. Conventions
and fields are those of :mod:`hoe_train.physics.rollout` (shared with :class:`MujocoBackend`).

``warp``, ``mujoco_warp`` and ``mujoco`` are imported lazily: importing this module is cheap.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from .backend import Backend, CapacityError
from .config import PhysicsConfig
from .mjcf import (
    SENSOR_DIM,
    Layout,
    compile_error,
    geom_roles,
    layout,
    mesh_assets,
    scene_mjcf,
    world_states,
)
from .rollout import EXPLODED_SPEED, ContactRecord, RolloutResult, check_batch, recorded_worlds
from .scene import Scene

__all__ = ["WarpBackend", "CapacityError"]

_OBJ_DIM = 10  # per step: object qpos (position 3, quaternion w x y z 4), linear velocity (3)
# per step: contacts m, force f (3) [N], torque tau (3) [N m] on the object, depth [m]
_WRENCH_DIM = 8


def _wp():
    from ..warp_runtime import warp

    return warp()


def _mjw():
    _wp()
    import mujoco_warp

    return mujoco_warp


def _capacity_flags():
    """The mujoco-warp overflow bits that mean dropped contacts or constraints, by name."""
    o = _mjw().OverflowType
    return {f.name: int(f) for f in (o.NEFC, o.NJMAX_NNZ, o.BROADPHASE, o.NARROWPHASE, o.CCD,
                                     o.CONTACT_MATCH, o.NVMAX, o.HFIELD)}


@functools.lru_cache(maxsize=1)
def _record_kernel():
    """The per-step record-and-reset kernel, one thread per world (built on first use)."""
    wp = _wp()

    @wp.kernel(enable_backward=False, module="unique")
    def record_and_reset(
        qpos: wp.array2d(dtype=wp.float32),  # (nworld, nq)
        qvel: wp.array2d(dtype=wp.float32),  # (nworld, nv)
        qacc_warmstart: wp.array2d(dtype=wp.float32),  # (nworld, nv)
        sensordata: wp.array2d(dtype=wp.float32),  # (nworld, nsensordata)
        sensor_adr: int,
        qadr: int,
        vadr: int,
        start: wp.array2d(dtype=wp.float32),  # (nworld, 7): start position, quaternion
        com: wp.array2d(dtype=wp.float32),  # (nworld, 3): centre of mass, object frame [m]
        pre: wp.array2d(dtype=wp.float32),  # (nworld, 7): the object's pose before the step
        limits: wp.array(dtype=wp.float32),  # (2,): reset distance [m], reset angle [rad]
        step: wp.array(dtype=wp.int32),  # (nworld,): next step index of each world
        obj_hist: wp.array3d(dtype=wp.float32),  # (nworld, T, 10)
        wrench_hist: wp.array3d(dtype=wp.float32),  # (nworld, T, 8): m, f, tau, depth
        reset_hist: wp.array2d(dtype=wp.int32),  # (nworld, T)
        bad: wp.array(dtype=wp.int32),  # (nworld,): 1 once the state turned non-finite
    ):
        w = wp.tid()
        t = step[w]
        if t >= reset_hist.shape[1]:
            return
        step[w] = t + 1
        # The contact sensor [m, F, tau_P, P] (the wrench on the hand, about the contacts'
        # centroid P) of this step's forward pass, on the pre-step pose -> the object's
        # (m, f, tau about its centre of mass): rollout.hand_wrench's rule.
        a = sensor_adr
        f = wp.vec3(sensordata[w, a + 1], sensordata[w, a + 2], sensordata[w, a + 3])
        tau_p = wp.vec3(sensordata[w, a + 4], sensordata[w, a + 5], sensordata[w, a + 6])
        point = wp.vec3(sensordata[w, a + 7], sensordata[w, a + 8], sensordata[w, a + 9])
        q = wp.quat(pre[w, 4], pre[w, 5], pre[w, 6], pre[w, 3])  # x y z w from w x y z
        centre = wp.vec3(pre[w, 0], pre[w, 1], pre[w, 2]) + wp.quat_rotate(
            q, wp.vec3(com[w, 0], com[w, 1], com[w, 2]))
        tau = -(tau_p + wp.cross(point - centre, f))
        wrench_hist[w, t, 0] = sensordata[w, a]
        wrench_hist[w, t, 7] = wp.max(-sensordata[w, a + 10], 0.0)  # rollout.hand_depth
        for i in range(3):
            wrench_hist[w, t, 1 + i] = -f[i]
            wrench_hist[w, t, 4 + i] = tau[i]
        finite = wp.int32(1)
        for i in range(qpos.shape[1]):
            if not wp.isfinite(qpos[w, i]):
                finite = 0
        for i in range(qvel.shape[1]):
            if not wp.isfinite(qvel[w, i]):
                finite = 0
        for i in range(7):
            obj_hist[w, t, i] = qpos[w, qadr + i]
        for i in range(3):
            obj_hist[w, t, 7 + i] = qvel[w, vadr + i]
        reset_hist[w, t] = 0
        if finite == 0:
            bad[w] = 1
            return
        dp = wp.vec3(qpos[w, qadr] - start[w, 0], qpos[w, qadr + 1] - start[w, 1],
                     qpos[w, qadr + 2] - start[w, 2])
        dot = wp.float32(0.0)
        for i in range(4):
            dot += qpos[w, qadr + 3 + i] * start[w, 3 + i]
        angle = 2.0 * wp.acos(wp.min(wp.abs(dot), 1.0))
        if wp.length(dp) > limits[0] or angle > limits[1]:
            for i in range(7):
                qpos[w, qadr + i] = start[w, i]
            for i in range(6):
                qvel[w, vadr + i] = 0.0
            for i in range(qacc_warmstart.shape[1]):
                qacc_warmstart[w, i] = 0.0
            reset_hist[w, t] = 1
        for i in range(7):  # the next step starts from here
            pre[w, i] = qpos[w, qadr + i]

    return record_and_reset


@functools.lru_cache(maxsize=1)
def _contact_kernel():
    """The per-step contact-record kernel, one thread per contact slot (built on first use)."""
    wp = _wp()
    from mujoco_warp._src.support import contact_force_fn

    @wp.kernel(enable_backward=False, module="unique")
    def record_contacts(
        opt_cone: int,
        contact_frame: wp.array(dtype=wp.mat33),  # (naconmax,): rows normal, tangents
        contact_friction: wp.array(dtype=wp.types.vector(length=5, dtype=float)),
        contact_dim: wp.array(dtype=int),
        contact_efc_address: wp.array2d(dtype=int),
        contact_adhesion: wp.array(dtype=float),
        efc_force: wp.array2d(dtype=float),  # (nworld, njmax)
        njmax: int,
        nacon: wp.array(dtype=int),  # (1,): the pool's contacts this step
        contact_worldid: wp.array(dtype=int),
        contact_geom: wp.array(dtype=wp.vec2i),
        contact_pos: wp.array(dtype=wp.vec3),
        contact_dist: wp.array(dtype=float),
        geom_link: wp.array(dtype=wp.int32),  # (ngeom,): hand link or -1
        geom_part: wp.array(dtype=wp.int32),  # (ngeom,): object part or -1
        recorded: wp.array(dtype=wp.int32),  # (nworld,): 1 for a recorded world
        step: wp.array(dtype=wp.int32),  # (nworld,): this step's index (before the record)
        count: wp.array(dtype=wp.int32),  # (T,): rows written per step (may exceed capacity)
        out_world: wp.array2d(dtype=wp.int32),  # (T, capacity)
        out_slot: wp.array2d(dtype=wp.int32),
        out_link: wp.array2d(dtype=wp.int32),
        out_part: wp.array2d(dtype=wp.int32),
        out_pos: wp.array2d(dtype=wp.vec3),
        out_normal: wp.array2d(dtype=wp.vec3),  # hand into object
        out_force: wp.array2d(dtype=wp.vec3),  # the hand's force on the object
        out_dist: wp.array2d(dtype=wp.float32),
    ):
        c = wp.tid()
        if c >= nacon[0]:
            return
        w = contact_worldid[c]
        if recorded[w] == 0:
            return
        t = step[w]
        if t >= count.shape[0]:
            return
        g = contact_geom[c]
        sign = wp.float32(1.0)
        link = geom_link[g[0]]
        part = geom_part[g[1]]
        if link < 0 or part < 0:  # the object is geom 1: its force is minus geom 2's
            sign = -1.0
            link = geom_link[g[1]]
            part = geom_part[g[0]]
        if link < 0 or part < 0:
            return
        k = wp.atomic_add(count, t, 1)
        if k >= out_world.shape[1]:
            return
        # In the scene frame: geom 1's force on geom 2 (the normal points from 1 to 2).
        f = contact_force_fn(opt_cone, contact_frame, contact_friction, contact_dim,
                             contact_efc_address, contact_adhesion, efc_force, njmax, nacon, w,
                             c, True)
        out_world[t, k] = w
        out_slot[t, k] = c
        out_link[t, k] = link
        out_part[t, k] = part
        out_pos[t, k] = contact_pos[c]
        out_normal[t, k] = sign * contact_frame[c][0]
        out_force[t, k] = sign * wp.spatial_top(f)
        out_dist[t, k] = contact_dist[c]

    return record_contacts


@dataclasses.dataclass
class _SceneModel:
    """One scene compiled on the host for a group whose objects have ``pad`` mesh geoms."""

    scene: Scene  # kept alive so that its id() stays unique while cached
    mjm: Any  # its MjModel, object padded to ``pad`` mesh geoms
    arrays: dict  # mujoco-warp's batchable Model arrays of this scene (one world's row each)
    meshes: dict  # mesh name -> content key (digest of its vertices)
    pads: frozenset  # geom ids of the padding geoms (absent from this scene's worlds)
    sensor_adr: int
    nconmax: int
    njmax: int
    fixed: str  # _fixed_digest of its Model
    most: int  # the most hand-object contacts one world of it can have (_sizes)

    @property
    def signature(self) -> str:
        """Equal for scenes that can share one Model at this padding."""
        return repr(_kind(self.scene)) + self.fixed


@dataclasses.dataclass
class _Group:
    """Scenes that share one mujoco-warp Model: world w of scene members[i] for counts[i]
    consecutive worlds, each taking its batched fields (meshes included) from its scene."""

    members: tuple  # the _SceneModel of each member (keeps the scenes alive)
    counts: tuple
    mjm: Any  # the union MjModel: the first member's, plus every member's meshes
    model: Any
    sensor_adr: int
    njmax: int  # per world
    naconmax: int  # the contact pool of all worlds: sum of each world's scene nconmax
    roles: tuple  # geom_roles of the union model: (link, part) (ngeom,) int


# Model arrays that may differ within a batched group although mujoco-warp does not batch them:
# dof_length only weights the velocity norm of the sleep feature, which these scenes leave off.
_UNBATCHED_OK = frozenset({"dof_length"})
# Fixed (unbatched) arrays that hold mesh data: the union Model holds every scene's meshes there,
# which the batched geom_dataid selects per world.
_MESH_PREFIXES = ("mesh_", "oct_")
_SCENE_CACHE = 256  # compiled scenes kept on the host (MjModel and a few arrays each)


@functools.lru_cache(maxsize=1)
def _model_array_fields() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(batchable, fixed) names of mujoco-warp's Model array fields."""
    from mujoco_warp._src import types, warp_util

    batchable, fixed = [], []
    for f in dataclasses.fields(types.Model):
        if warp_util.is_array_spec(f.type):
            (batchable if f.type.shape and f.type.shape[0] == "*" else fixed).append(f.name)
    return tuple(batchable), tuple(fixed)


def _kind(scene: Scene) -> tuple:
    """What mujoco-warp cannot batch, as the Scene shows it: the DoF form and the geom types
    (object ellipsoid or mesh, links ellipsoid or mesh: only mesh geoms can be absent per world,
    so object parts are padded to the group's most)."""
    return scene.dof, bool(scene.obj.parts), scene.link_vertices is not None


def _fixed_digest(model, mjm) -> str:
    """A digest of the sizes and unbatched arrays other than mesh data (which a group's union
    Model holds for all its scenes)."""
    h = hashlib.sha1()
    h.update(repr((mjm.nq, mjm.nv, mjm.nu, mjm.nbody, mjm.ngeom, mjm.nsensordata)).encode())
    for name in _model_array_fields()[1]:
        arr = getattr(model, name, None)
        if arr is None or name in _UNBATCHED_OK or name.startswith(_MESH_PREFIXES):
            continue
        a = arr.numpy()
        h.update(name.encode() + repr(a.shape).encode() + np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _pair_contacts(mjm, g1: int, g2: int) -> int:
    """The most contacts mujoco-warp's narrow phase writes for one geom pair: 4 where its
    multi-contact clipping applies (box-box, or two flat-faced geoms, box / mesh / cylinder,
    with multiccd on: e.g. mesh-segment hand links against a mesh object), else 1 (the
    ellipsoid hand's pairs)."""
    import mujoco

    t = mujoco.mjtGeom
    faced = (int(t.mjGEOM_BOX), int(t.mjGEOM_MESH), int(t.mjGEOM_CYLINDER))
    a, b = int(mjm.geom_type[g1]), int(mjm.geom_type[g2])
    multiccd = not (int(mjm.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_MULTICCD))
    box = int(t.mjGEOM_BOX)
    return 4 if (a == b == box) or (multiccd and a in faced and b in faced) else 1


# Union mesh data checked against each scene's own compile (same vertices, same processing).
_MESH_CHECK = ("mesh_vertnum", "mesh_pos", "mesh_quat", "mesh_polynum", "mesh_facenum")


@dataclasses.dataclass
class _Recorder:
    """Device rows of recorded contacts, ``capacity`` per step, and the graph that fills them."""

    capacity: int
    recorded: Any  # (n,) int32: 1 for a recorded world
    count: Any  # (T,) int32
    rows: tuple  # out_world, out_slot, out_link, out_part (T, capacity) int32; out_pos,
    # out_normal, out_force (T, capacity) vec3; out_dist (T, capacity) float32
    roles: tuple  # geom_link, geom_part (ngeom,) int32
    warm: bool = False
    graph: Any = None


@dataclasses.dataclass
class _Run:
    """Device state for rollouts of one (group, steps): Data, histories, graph."""

    data: Any
    start: Any  # (n, 7) float32
    com: Any  # (n, 3) float32
    pre: Any  # (n, 7) float32
    limits: Any  # (2,) float32
    step: Any  # (n,) int32
    bad: Any  # (n,) int32
    obj_hist: Any  # (n, T, 10) float32
    wrench_hist: Any  # (n, T, 7) float32
    reset_hist: Any  # (n, T) int32
    warm: bool = False
    graph: Any = None
    recorder: _Recorder | None = None


class WarpBackend(Backend):
    """Rollouts of scenes with mujoco-warp on ``device`` ("cuda", "cuda:N" or "cpu"; default
    the first GPU if Warp sees one, else the CPU).

    ``rollout(scenes, vartheta, translation, steps, ...)`` simulates world w of scene
    ``scenes[scene_index[w]]`` from the sampled pose vartheta[w] (3 + dof,) [rad] and root
    translation translation[w] (3,) [m], exactly as :class:`MujocoBackend` does (same fields,
    frames and reset rule; float32 physics).

    graph: replay a captured graph of the T-step loop (default True; Warp captures on CPU too).
    nconmax / njmax: contacts / constraint rows allocated per world (default: sized from the
    scene's hand-object geom pairs; the contact slots of all worlds form one pool); a rollout
    that exceeds them raises :class:`CapacityError` naming the scenes. cache_size: how many
    (group of scenes, worlds per scene, steps) device states to keep. On a GPU, contacts are
    gathered with atomics, so a repeated call matches the last one to float32 rounding only.
    """

    name = "warp"
    uses_devices = True

    def __init__(self, config: PhysicsConfig | None = None, *, device: str | None = None,
                 graph: bool = True, nconmax: int | None = None, njmax: int | None = None,
                 cache_size: int = 4):
        for key, v in (("nconmax", nconmax), ("njmax", njmax)):
            if v is not None and not (isinstance(v, int) and v >= 1):
                raise ValueError(f"WarpBackend: {key} must be a positive integer, got {v!r}")
        if not (isinstance(cache_size, int) and cache_size >= 1):
            raise ValueError(f"WarpBackend: cache_size must be a positive integer, got "
                             f"{cache_size!r}")
        self.config = config or PhysicsConfig()
        wp = _wp()
        if device is None:
            device = "cuda" if wp.is_cuda_available() else "cpu"
        try:
            self._device = wp.get_device(device)
        except (RuntimeError, ValueError) as exc:
            raise ValueError(f"WarpBackend: unknown Warp device {device!r}: {exc}") from exc
        self.device = str(self._device)
        self.graph = bool(graph)
        self._nconmax, self._njmax = nconmax, njmax
        self.cache_size = cache_size
        self._models: OrderedDict[tuple, _SceneModel] = OrderedDict()
        self._groups: OrderedDict[tuple, _Group] = OrderedDict()
        self._runs: OrderedDict[tuple, _Run] = OrderedDict()

    @property
    def deterministic(self) -> bool:
        """On the CPU device; on a GPU contacts are gathered with atomics (float32 rounding)."""
        return not self._device.is_cuda

    # -- compiled scenes --------------------------------------------------------------------

    def _compiled(self, scene: Scene, pad: int = 0) -> _SceneModel:
        """``scene`` compiled with its object padded to ``pad`` mesh geoms (0: its own)."""
        key = (id(scene), max(pad, len(scene.obj.parts)))
        if key in self._models:
            self._models.move_to_end(key)
            return self._models[key]
        import mujoco

        mjw = _mjw()
        pad = key[1]
        try:
            mjm = mujoco.MjModel.from_xml_string(scene_mjcf(scene, self.config, pad_parts=pad))
        except ValueError as exc:
            raise compile_error(scene, exc) from exc
        lay = layout(scene)
        jnt = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_JOINT, "object_free")
        sensor = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_SENSOR, "hand_on_object")
        depth = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_SENSOR, "hand_depth")
        found = (mjm.nq, mjm.nv, mjm.nu, int(mjm.jnt_qposadr[jnt]) if jnt >= 0 else None,
                 int(mjm.jnt_dofadr[jnt]) if jnt >= 0 else None, mjm.nsensordata,
                 int(mjm.sensor_adr[depth] - mjm.sensor_adr[sensor])
                 if min(sensor, depth) >= 0 else None)
        wanted = (lay.nq, lay.nv, lay.n_hinge, lay.obj_qpos, lay.obj_qvel, SENSOR_DIM, 10)
        if found != wanted:
            raise ValueError(f"scene {scene.name!r}: compiled model (nq, nv, nu, object qpos "
                             f"and dof address, sensor data, depth sensor offset) = {found}, "
                             f"layout() says {wanted}")
        pads = frozenset(mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, f"object_geom{i}")
                         for i in range(len(scene.obj.parts), pad))
        with _wp().ScopedDevice("cpu"):  # host copies: only its arrays are kept
            model = mjw.put_model(mjm)
        arrays = {name: getattr(model, name).numpy()[0] for name in _model_array_fields()[0]
                  if getattr(model, name, None) is not None}
        meshes = {name: hashlib.sha1(np.ascontiguousarray(v, dtype=np.float64).tobytes())
                  .hexdigest() for name, v in mesh_assets(scene).items()}
        nconmax, njmax, most = self._sizes(mjm, pads)
        while len(self._models) >= _SCENE_CACHE:
            self._models.popitem(last=False)
        comp = _SceneModel(scene, mjm, arrays, meshes, pads, int(mjm.sensor_adr[sensor]),
                           nconmax, njmax, _fixed_digest(model, mjm), most)
        self._models[key] = comp
        return comp

    def _batched(self, members: list[Scene], counts: list[int]) -> _Group:
        """The cached Model of a group: members share a signature (at the group's padding)."""
        key = (tuple(id(s) for s in members), tuple(counts))
        if key in self._groups:
            self._groups.move_to_end(key)
            return self._groups[key]
        group = self._build(members, counts)
        while len(self._groups) >= self.cache_size:
            self._groups.popitem(last=False)
        self._groups[key] = group
        return group

    def _build(self, members: list[Scene], counts: list[int]) -> _Group:
        """One Model for the worlds of ``members`` (counts[i] worlds each, scene by scene): the
        union MjModel holds every member's meshes; batched fields (geom_dataid selecting each
        world's meshes, -1 for padding; geom sizes, bounds, poses, masses...) hold each world's
        scene's values."""
        import mujoco

        mjw = _mjw()
        pad = max(len(s.obj.parts) for s in members)
        comps = [self._compiled(s, pad) for s in members]
        base = comps[0]
        # The union: the first member's MJCF plus the other members' distinct meshes.
        extra, names = {}, {}  # union mesh name -> vertices; content key -> union mesh name
        for c in comps:
            assets = None
            for name, content in c.meshes.items():
                if content in names:
                    continue
                if c is base:
                    names[content] = name
                    continue
                if assets is None:
                    assets = mesh_assets(c.scene)
                names[content] = f"union_mesh{len(extra)}"
                extra[names[content]] = assets[name]
        if extra:
            try:
                mjm = mujoco.MjModel.from_xml_string(scene_mjcf(
                    base.scene, self.config, pad_parts=pad, extra_meshes=extra))
            except ValueError as exc:
                raise ValueError(f"scenes {[s.name for s in members]}: MuJoCo could not compile "
                                 f"their shared model: {exc}") from exc
        else:
            mjm = base.mjm
        union_id = {name: mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_MESH, name)
                    for name in names.values()}
        n_world = int(sum(counts))
        dataid = []
        for c in comps:
            row = c.arrays["geom_dataid"].copy()
            for g in np.flatnonzero(row >= 0):
                own = mujoco.mj_id2name(c.mjm, mujoco.mjtObj.mjOBJ_MESH, int(row[g]))
                row[g] = -1 if g in c.pads else union_id[names[c.meshes[own]]]
                self._check_mesh(c, int(c.arrays["geom_dataid"][g]), mjm, int(row[g]))
            dataid.append(row)
        rows = {name: [c.arrays[name] for c in comps] for name in base.arrays}
        rows["geom_dataid"] = dataid
        differing = [name for name, r in rows.items()
                     if any(not np.array_equal(x, r[0]) for x in r[1:])]
        with self._scoped_device():
            model = mjw.put_model(mjm, batch_sizes={k: n_world for k in differing})
            for name, r in rows.items():
                arr = getattr(model, name)
                if name in differing:
                    arr.assign(np.concatenate([np.repeat(x[None], n, axis=0)
                                               for x, n in zip(r, counts, strict=True)]))
                elif not np.array_equal(arr.numpy()[0], r[0]):  # the union's own differs
                    arr.assign(r[0][None])
        if _fixed_digest(model, mjm) != base.fixed:
            raise RuntimeError(f"scenes {[s.name for s in members]}: their union model's "
                               "unbatched arrays differ from the first scene's")
        model.opt.warn_overflow = 0  # overflows are checked after the rollout and raised
        if self._device.is_cuda and not _wp().is_conditional_graph_supported():
            model.opt.graph_conditional = False
        names = [mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(mjm.ngeom)]
        return _Group(tuple(comps), tuple(counts), mjm, model, base.sensor_adr,
                      max(c.njmax for c in comps),
                      int(sum(c.nconmax * n for c, n in zip(comps, counts, strict=True))),
                      geom_roles(base.scene, names))

    @staticmethod
    def _check_mesh(comp: _SceneModel, own: int, union, uid: int) -> None:
        """The union's mesh ``uid`` is exactly ``comp``'s mesh ``own`` (same MuJoCo
        processing of the same vertices), else RuntimeError."""
        if uid < 0:
            return
        m = comp.mjm
        same = all(np.array_equal(getattr(m, f)[own], getattr(union, f)[uid]) for f in _MESH_CHECK)
        a, n = int(m.mesh_vertadr[own]), int(m.mesh_vertnum[own])
        b = int(union.mesh_vertadr[uid])
        if not (same and np.array_equal(m.mesh_vert[a:a + n], union.mesh_vert[b:b + n])):
            raise RuntimeError(f"scene {comp.scene.name!r}: mesh {own} compiled differently in "
                               "the batch's union model")

    def _sizes(self, mjm, pads=frozenset()) -> tuple[int, int, int]:
        """(nconmax, njmax, most) per world: every hand-object geom pair in contact with its
        most contacts (:func:`_pair_contacts`; their sum is ``most``), twice over (the pool is
        shared by all worlds), capped at 4 contacts per hand geom; rows per contact for the
        model's cone and largest condim, plus one per limited hinge. Padding geoms (``pads``)
        don't count."""
        hand = np.flatnonzero(mjm.geom_conaffinity & ~mjm.geom_contype & 1)
        obj = [g for g in np.flatnonzero(mjm.geom_contype & ~mjm.geom_conaffinity & 1)
               if g not in pads]
        pairs = sum(_pair_contacts(mjm, h, o) for h in hand for o in obj)
        contacts = max(8, min(2 * pairs, 4 * len(hand)))
        condim = int(mjm.geom_condim.max())
        rows = condim if int(mjm.opt.cone) == 1 else max(1, 2 * (condim - 1))  # 1: elliptic
        nconmax = self._nconmax or contacts
        njmax = self._njmax or (nconmax * rows + int(mjm.jnt_limited.sum()))
        return nconmax, njmax, pairs

    def _scoped_device(self):
        return _wp().ScopedDevice(self._device)

    def close(self) -> None:
        """Drop the cached graphs, device states and models (frees device memory)."""
        self._runs.clear()
        self._groups.clear()
        self._models.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- device states ----------------------------------------------------------------------

    def _new_run(self, group: _Group, steps: int) -> _Run:
        wp, mjw = _wp(), _mjw()
        n = int(sum(group.counts))
        with self._scoped_device():
            data = mjw.make_data(group.mjm, nworld=n, naconmax=group.naconmax,
                                 njmax=group.njmax)
            return _Run(data=data,
                        start=wp.zeros((n, 7), dtype=wp.float32),
                        com=wp.zeros((n, 3), dtype=wp.float32),
                        pre=wp.zeros((n, 7), dtype=wp.float32),
                        limits=wp.zeros(2, dtype=wp.float32),
                        step=wp.zeros(n, dtype=wp.int32),
                        bad=wp.zeros(n, dtype=wp.int32),
                        obj_hist=wp.zeros((n, steps, _OBJ_DIM), dtype=wp.float32),
                        wrench_hist=wp.zeros((n, steps, _WRENCH_DIM), dtype=wp.float32),
                        reset_hist=wp.zeros((n, steps), dtype=wp.int32))

    def _run(self, group: _Group, steps: int) -> _Run:
        key = (tuple(id(c.scene) for c in group.members), group.counts, steps)
        if key in self._runs:
            self._runs.move_to_end(key)
            return self._runs[key]
        while len(self._runs) >= self.cache_size:
            self._runs.popitem(last=False)
        self._runs[key] = self._new_run(group, steps)
        return self._runs[key]

    def _step(self, group: _Group, run: _Run, lay: Layout, rec: _Recorder | None = None
              ) -> None:
        """One physics step of every world, then (recording) the contact-record kernel, then
        the record-and-reset kernel."""
        wp, mjw = _wp(), _mjw()
        d = run.data
        mjw.step(group.model, d)
        if rec is not None:
            c = d.contact
            wp.launch(_contact_kernel(), dim=d.naconmax,
                      inputs=[int(group.model.opt.cone), c.frame, c.friction, c.dim,
                              c.efc_address, c.adhesion, d.efc.force, d.njmax, d.nacon,
                              c.worldid, c.geom, c.pos, c.dist, *rec.roles, rec.recorded,
                              run.step, rec.count, *rec.rows])
        wp.launch(_record_kernel(), dim=d.nworld,
                  inputs=[d.qpos, d.qvel, d.qacc_warmstart, d.sensordata, group.sensor_adr,
                          lay.obj_qpos, lay.obj_qvel, run.start, run.com, run.pre, run.limits,
                          run.step, run.obj_hist, run.wrench_hist, run.reset_hist, run.bad])

    def _start(self, group: _Group, run: _Run, init: tuple[np.ndarray, ...],
               rec: _Recorder | None = None) -> None:
        """Reset the Data (time, warm start, contacts, overflow flags...) and write the initial
        states and reset limits (and zero the recorder's counters)."""
        mjw = _mjw()
        qpos, ctrl, mocap_pos, mocap_quat, start, com, limits = init
        d = run.data
        mjw.reset_data(group.model, d)
        d.qpos.assign(qpos)
        d.ctrl.assign(ctrl)
        d.mocap_pos.assign(mocap_pos[:, None])
        d.mocap_quat.assign(mocap_quat[:, None])
        run.start.assign(start)
        run.pre.assign(start)
        run.com.assign(com)
        run.limits.assign(limits)
        run.step.zero_()
        run.bad.zero_()
        if rec is not None:
            rec.count.zero_()

    def _simulate(self, group: _Group, run: _Run, lay: Layout, steps: int,
                  init: tuple[np.ndarray, ...], graph: bool, rec: _Recorder | None = None
                  ) -> None:
        """Run the T steps from ``init``; with ``rec`` (``run.recorder``), recording contacts
        (its own graph: the plain one stays as it was)."""
        wp = _wp()
        owner = run if rec is None else rec  # whose warm-up and graph
        with self._scoped_device():
            if not (run.warm and owner.warm):  # build every kernel outside any capture
                self._start(group, run, init, rec)
                self._step(group, run, lay, rec)
                run.warm = owner.warm = True
            self._start(group, run, init, rec)
            if not graph:
                for _ in range(steps):
                    self._step(group, run, lay, rec)
                return
            if owner.graph is None:
                # Every module was loaded by the warm-up step: capture without loading all of
                # Warp's registered modules (mujoco-warp registers many this never uses).
                with wp.ScopedCapture(device=self._device, force_module_load=False) as capture:
                    for _ in range(steps):
                        self._step(group, run, lay, rec)
                owner.graph = capture.graph
            wp.capture_launch(owner.graph)

    # -- the rollout ------------------------------------------------------------------------

    def _groups_of(self, scenes: Sequence[Scene], idx: np.ndarray) -> list[list[int]]:
        """The used scenes' indices, grouped by what one Model can hold (see _kind), each
        group compiled at its largest object's part count."""
        kinds: dict[tuple, list[int]] = {}
        for s in range(len(scenes)):
            if (idx == s).any():
                kinds.setdefault(_kind(scenes[s]), []).append(s)
        groups: dict[tuple, list[int]] = {}
        for k, members in kinds.items():
            pad = max(len(scenes[s].obj.parts) for s in members)
            for s in members:
                groups.setdefault((k, self._compiled(scenes[s], pad).signature), []).append(s)
        return list(groups.values())

    def rollout(self, scenes: Sequence[Scene], vartheta: np.ndarray, translation: np.ndarray,
                steps: int, *, scene_index: np.ndarray | None = None,
                reset_distance: float = 0.1, reset_angle: float = 0.3 * np.pi,
                record_contacts: Sequence[int] | bool = False) -> RolloutResult:
        """W rollouts of ``steps`` steps; see :class:`RolloutResult` for the fields.

        vartheta (W, 3 + dof) [rad], translation (W, 3) [m]; scene_index (W,) int into
        ``scenes`` (default: all worlds of ``scenes[0]``). All scenes must share one DoF form.
        reset_distance [m], reset_angle [rad]: the reset rule. record_contacts: the worlds
        whose contacts ``contact_records`` holds (see the module docstring). Raises ValueError
        for bad arguments or a scene MuJoCo cannot compile, and :class:`CapacityError` if
        contacts or constraints overflowed.
        """
        scenes, vartheta, translation, idx, steps, lay = check_batch(
            scenes, vartheta, translation, steps, scene_index, reset_distance, reset_angle)
        n_world = len(vartheta)
        recorded = recorded_worlds(record_contacts, n_world)
        pieces = []

        obj = np.zeros((n_world, steps, _OBJ_DIM))
        wrench = np.zeros((n_world, steps, _WRENCH_DIM))
        reset = np.zeros((n_world, steps), dtype=bool)
        bad = np.zeros(n_world, dtype=bool)
        hand_qpos = np.zeros((n_world, lay.n_hinge))
        limits = np.array([reset_distance, reset_angle], dtype=np.float32)
        for members in self._groups_of(scenes, idx):  # one Model, one launch per group
            per = [np.flatnonzero(idx == s) for s in members]
            rows = np.concatenate(per)
            group = self._batched([scenes[s] for s in members], [len(r) for r in per])
            init = self._init(lay, [scenes[s] for s in members], vartheta, translation, per,
                              limits)
            run = self._run(group, steps)
            flags = None if recorded is None else np.isin(rows, recorded)
            rec = None if flags is None or not flags.any() else self._recorder(group, run,
                                                                               steps, flags)
            self._simulate(group, run, lay, steps, init, self.graph, rec)
            overflow = run.data.overflow.numpy()
            if overflow.any():
                self._check_overflow(group, overflow, members, lay, steps, init)
            if rec is not None:
                pieces.append(self._records(group, rec, rows, members))
            obj[rows] = run.obj_hist.numpy()
            wrench[rows] = run.wrench_hist.numpy()
            reset[rows] = run.reset_hist.numpy() != 0
            bad[rows] = run.bad.numpy() != 0
            hand_qpos[rows] = run.data.qpos.numpy()[:, :lay.n_hinge]

        obj_pos, obj_quat, obj_vel = obj[..., :3], obj[..., 3:7], obj[..., 7:10]
        contacts = np.rint(wrench[..., 0]).astype(np.int64)
        force, torque, depth = wrench[..., 1:4], wrench[..., 4:7], wrench[..., 7]
        speed = np.linalg.norm(obj_vel, axis=-1)
        failed = bad | ~np.isfinite(obj).all((1, 2)) | ~np.isfinite(wrench).all((1, 2))
        failed |= np.nan_to_num(speed, nan=np.inf).max(1, initial=0.0) > EXPLODED_SPEED
        records = None if recorded is None else ContactRecord.concat(pieces)
        if records is not None and len(records.world):
            records = records.take(np.lexsort((records.step, records.world)))  # stable
        return RolloutResult(contacts, force, torque, obj_pos.copy(), obj_quat.copy(), reset,
                             hand_qpos, failed, depth.copy(), records)

    def _recorder(self, group: _Group, run: _Run, steps: int, flags: np.ndarray) -> _Recorder:
        """``run``'s recorder, (re)allocated if it has fewer rows a step than the flagged worlds
        can have contacts (at most the pool), its world flags set to ``flags`` (n,) bool."""
        wp = _wp()
        most = np.repeat([c.most for c in group.members], group.counts)
        need = int(min(group.naconmax, most[flags].sum()))
        rec = run.recorder
        if rec is None or rec.capacity < need:
            with self._scoped_device():
                shape = (steps, need)
                rows = (*(wp.zeros(shape, dtype=wp.int32) for _ in range(4)),
                        *(wp.zeros(shape, dtype=wp.vec3) for _ in range(3)),
                        wp.zeros(shape, dtype=wp.float32))
                roles = tuple(wp.array(r.astype(np.int32), dtype=wp.int32)
                              for r in group.roles)
                rec = run.recorder = _Recorder(need, wp.zeros(len(flags), dtype=wp.int32),
                                               wp.zeros(steps, dtype=wp.int32), rows, roles)
        rec.recorded.assign(flags.astype(np.int32))
        return rec

    @staticmethod
    def _records(group: _Group, rec: _Recorder, rows: np.ndarray, members: list[int]
                 ) -> ContactRecord:
        """The recorder's rows after a rollout as a :class:`ContactRecord` (worlds renumbered
        to the batch's, ``rows``), in step then contact-slot order; CapacityError if a step
        had more rows than the recorder holds."""
        count = rec.count.numpy()
        if (count > rec.capacity).any():
            raise CapacityError(
                f"mujoco-warp recorded more contacts in a step ({int(count.max())}) than the "
                f"{rec.capacity} its recorded worlds can have (scenes "
                f"{[c.scene.name for c in group.members]})",
                [(m, c.scene.name) for m, c in zip(members, group.members, strict=True)])
        world, slot, link, part, pos, normal, force, dist = (a.numpy() for a in rec.rows)
        keep = np.arange(rec.capacity)[None] < count[:, None]  # (T, capacity)
        step = np.nonzero(keep)[0]
        order = np.lexsort((slot[keep], step))
        out = ContactRecord(rows[world[keep]], step, link[keep], part[keep], pos[keep],
                            normal[keep], force[keep], dist[keep])
        return ContactRecord.concat([out]).take(order)  # int64 and float64

    @staticmethod
    def _init(lay: Layout, members: list[Scene], vartheta: np.ndarray, translation: np.ndarray,
              per: list[np.ndarray], limits: np.ndarray) -> tuple[np.ndarray, ...]:
        """float32 (qpos, ctrl, mocap_pos, mocap_quat, start pose (n, 7), centre of mass (n, 3),
        limits) of a group's worlds (members[i]'s at rows per[i] of vartheta / translation);
        every entry but limits is per world."""
        f32 = functools.partial(np.ascontiguousarray, dtype=np.float32)
        states = [world_states(s, vartheta[r], translation[r])
                  for s, r in zip(members, per, strict=True)]
        qpos = np.concatenate([w.qpos for w in states])
        return (f32(qpos), f32(np.concatenate([w.ctrl for w in states])),
                f32(np.concatenate([w.mocap_pos for w in states])),
                f32(np.concatenate([w.mocap_quat for w in states])),
                f32(qpos[:, lay.obj_qpos:lay.obj_qpos + 7]),
                f32(np.concatenate([np.broadcast_to(s.obj.com, (len(r), 3))
                                    for s, r in zip(members, per, strict=True)])), limits)

    def _check_overflow(self, group: _Group, overflow: np.ndarray, members: list[int],
                        lay: Layout, steps: int, init: tuple[np.ndarray, ...]) -> None:
        """Raise CapacityError naming the scenes (and their index in ``scenes``) whose worlds
        overflowed. Per-world overflows (constraint rows) name their worlds; the shared contact
        pool's (broad / narrow phase: mujoco-warp flags every world) are traced by rerunning
        each scene's worlds alone against its own share of the pool."""
        flags = _capacity_flags()
        hit = np.zeros(len(overflow), dtype=np.int64)
        for bit in flags.values():
            hit |= overflow & bit
        if not hit.any():
            return
        owner = np.repeat(np.arange(len(members)), group.counts)
        pool = flags["BROADPHASE"] | flags["NARROWPHASE"]
        culprits: dict[int, np.ndarray] = {}  # member position -> its worlds' flags
        if (hit & pool).any() and len(members) > 1:
            start = np.cumsum((0, *group.counts))
            for i, comp in enumerate(group.members):
                alone = self._build([comp.scene], [group.counts[i]])
                run = self._new_run(alone, steps)
                self._simulate(alone, run, lay, steps,
                               tuple(a[start[i]:start[i + 1]] for a in init[:6]) + init[6:],
                               graph=False)
                own = run.data.overflow.numpy() & sum(flags.values())
                if own.any():
                    culprits[i] = own
        for i in range(len(members)):
            if i not in culprits and hit[owner == i].any() and not (hit & pool).any():
                culprits[i] = hit[owner == i]
        if not culprits:  # the pool ran out with no scene over its own share alone
            culprits = {i: hit[owner == i] for i in range(len(members))}
        parts = []
        for i, h in culprits.items():
            comp = group.members[i]
            names = ", ".join(f"{k} in {int(((h & b) != 0).sum())} of {len(h)} worlds"
                              for k, b in flags.items() if (h & b).any())
            parts.append(f"scenes[{members[i]}] {comp.scene.name!r} ({names}; nconmax="
                         f"{comp.nconmax}, njmax={comp.njmax} per world)")
        raise CapacityError("mujoco-warp overflowed its preallocated contacts or constraint "
                            "rows, so some were dropped, in " + "; ".join(parts)
                            + ". Pass larger nconmax / njmax to WarpBackend.",
                            [(members[i], group.members[i].scene.name) for i in culprits])
