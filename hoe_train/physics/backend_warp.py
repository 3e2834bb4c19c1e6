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
hand links ellipsoid or mesh: mujoco-warp can hide only mesh geoms per world). That Model (a
*union*) is compiled from a union MjModel holding the meshes of every scene it has served
(object parts, ``link_vertices``; :meth:`WarpBackend.prepare` gives it a set up front); its
batched fields hold each world's scene values (``put_model``'s ``batch_sizes``, rows for up to
``capacity`` worlds, written before each rollout): ``geom_dataid`` picks the world's meshes, -1
hiding the padding geoms that give every object the kind's most parts, and geom sizes, bounds
and poses, body masses and inertias, friction are the scene's own. The contact slots of all
worlds form one pool (each world's share: the most of the union's scenes); constraint rows are
per world.

A scene's rows come from MuJoCo's compiler once per object: the first scene of an object
(``mjcf.object_key``: its collision parts, mass properties, friction; the DoF form) is compiled,
and every scene of that object, the first included, is written into that compiled model
(``mjcf.write_scene_values``: the hand's links, the palm's and the object's pose) and completed
by ``mj_setConst`` (a few tens of microseconds, where MJCF, compile and the host ``put_model``
took some 10-40 ms a scene). The rows are those MuJoCo compiles from the scene's own MJCF up to
that text's 9-digit rounding, checked for each object's first scene; so a world's result does
not depend on which scenes came before. Other scenes (mesh links, ellipsoid objects) are
compiled, cached by their MJCF text.

Data, the history buffers and the captured graph of the whole T-step loop (a *run*) are cached
per (union, worlds, steps), so any later rollout of that many worlds of the union's scenes (the
sampler's K iterations; the generator's rounds of new candidate grasps) only writes the rows,
resets the Data, copies the new initial states and replays the graph. On CUDA the worlds are
rounded up to a bucket (four an octave; the padding worlds hold the last world's scene with the
hand moved away, and are dropped), so rollouts of varying size replay a few graphs. Warp 1.19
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

from ..stages import stage
from .backend import Backend, CapacityError
from .config import PhysicsConfig
from .mjcf import (
    SENSOR_DIM,
    Layout,
    compile_error,
    geom_roles,
    layout,
    mesh_assets,
    object_key,
    scene_mjcf,
    world_states,
    write_scene_values,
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
    """One scene compiled on the host for a group whose objects have ``pad`` mesh geoms: what a
    batched Model takes of it (the MjModel itself is not kept)."""

    scene: Scene  # the first scene of this MJCF (its meshes); kept alive while cached
    key: bytes  # digest of its MJCF text or of its per-scene rows: equal rows, equal key
    fit_key: bytes  # equal for entries of equal unbatched arrays and meshes (_Union.dataid)
    pad: int
    arrays: dict  # mujoco-warp's batchable Model arrays of this scene (one world's row each)
    meshes: dict  # mesh name -> content key (digest of its vertices)
    geom_mesh: dict  # mesh geom id (padding geoms left out) -> its mesh's content key
    mesh_check: dict  # content key -> digest of MuJoCo's processing of that mesh
    pads: frozenset  # geom ids of the padding geoms (absent from this scene's worlds)
    sensor_adr: int
    nconmax: int
    njmax: int
    fixed: str  # _fixed_digest of its MjModel
    most: int  # the most hand-object contacts one world of it can have (_sizes)

    @property
    def signature(self) -> str:
        """Equal for scenes that can share one Model at this padding."""
        return repr(_kind(self.scene)) + self.fixed


@dataclasses.dataclass
class _Union:
    """One mujoco-warp Model that worlds of many scenes of one signature share: the MjModel of
    its first scene (``base``) plus every mesh of a library of scenes, its batched arrays
    (``batched``, ``capacity`` rows) holding each world's scene values, ``geom_dataid``
    selecting the world's meshes (-1 hides a padding geom). A rollout writes its worlds' rows
    (``placed``: of which scenes, how many worlds each) and replays the graphs of its runs."""

    signature: str
    pad: int
    mjm: Any
    model: Any
    capacity: int
    batched: frozenset
    base_rows: dict  # name -> the base scene's row of every batchable array
    mesh_ids: dict  # content key -> mesh id in the union
    mesh_check: dict  # content key -> digest of the union's processing of that mesh
    vertices: dict  # content key -> (V, 3) [m] vertices (a grown union takes them over)
    sensor_adr: int
    roles: tuple  # geom_roles of the union model: (link, part) (ngeom,) int
    dataid: dict = dataclasses.field(default_factory=dict)  # _SceneModel.fit_key -> row/None
    nconmax: int = 0  # the most contacts and constraint rows of one world of the scenes it
    njmax: int = 0  # has held so far (they size new runs)
    placed: tuple | None = None


# Model arrays that may differ within a batched group although mujoco-warp does not batch them:
# dof_length only weights the velocity norm of the sleep feature, which these scenes leave off.
_UNBATCHED_OK = frozenset({"dof_length"})
# Fixed (unbatched) arrays that hold mesh data: the union Model holds every scene's meshes there,
# which the batched geom_dataid selects per world.
_MESH_PREFIXES = ("mesh_", "oct_")
# Batched in every union: the arrays that differ between two scenes of one kind (another hand
# shape, object, object pose or friction; the compiler's derived values with them). A union
# batches the others only where its first scenes differ in them.
_PER_SCENE = frozenset({
    "actuator_acc0", "body_inertia", "body_invweight0", "body_ipos", "body_iquat", "body_mass",
    "body_pos", "body_quat", "body_subtreemass", "dof_invweight0", "geom_aabb", "geom_dataid",
    "geom_friction", "geom_pos", "geom_quat", "geom_rbound", "geom_size", "qpos0",
    "qpos_spring"})
_SCENE_CACHE = 2048  # compiled scenes kept on the host (a few batchable arrays each)
_TEMPLATES = 128  # objects whose compiled model (about 1 MB each) is kept to write scenes into
_UNION_MESHES = 1024  # meshes a union holds at most; a union that would grow past starts afresh
# A padding world (a bucket's rows beyond the rollout's worlds) holds the last world's scene
# with the hand this far [m] along x from its pose: no contacts, so no share of the pool.
_PAD_OFFSET = 1.0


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


def _fixed_digest(mjm) -> str:
    """A digest of the sizes and of the MjModel arrays that mujoco-warp's unbatched Model
    arrays copy (``put_model``; its other unbatched arrays are derived from these), but for mesh
    data (which a group's union Model holds for all its scenes)."""
    h = hashlib.sha1()
    h.update(repr((mjm.nq, mjm.nv, mjm.nu, mjm.nbody, mjm.ngeom, mjm.nsensordata)).encode())
    for name in _model_array_fields()[1]:
        if name in _UNBATCHED_OK or name.startswith(_MESH_PREFIXES):
            continue
        a = getattr(mjm, name, None)
        if isinstance(a, np.ndarray):
            h.update(name.encode() + repr(a.shape).encode() + np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _mesh_digest(mjm, mesh: int) -> str:
    """A digest of MuJoCo's processing of mesh ``mesh`` (its sizes, frame and vertices)."""
    h = hashlib.sha1()
    for f in _MESH_CHECK:
        h.update(np.ascontiguousarray(getattr(mjm, f)[mesh]).tobytes())
    a, n = int(mjm.mesh_vertadr[mesh]), int(mjm.mesh_vertnum[mesh])
    h.update(np.ascontiguousarray(mjm.mesh_vert[a:a + n]).tobytes())
    return h.hexdigest()


def _bucket(n: int) -> int:
    """``n`` worlds rounded up to four steps an octave (8, 10, 12, 14, 16, 20, ...; at most 25 %
    more): the world counts a device's cached graphs are captured for."""
    step = 1 << max(0, n.bit_length() - 3)
    return -(-n // step) * step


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
class _Template:
    """The compiled model of the first scene of one object (``mjcf.object_key``): every other
    scene of that object is written into it (``mjcf.write_scene_values``, then MuJoCo's
    ``mj_setConst``) instead of compiled, its per-scene arrays read back."""

    comp: _SceneModel  # the first scene's entry: structure, meshes, object rows, sizes
    mjm: Any
    data: Any  # for mj_setConst


def _rows_agree(got: dict, want: dict) -> bool:
    """The batchable rows of a written scene against its compiled ones: equal names, dtypes,
    shapes and integers; floats within 4 float32 ulps of each array's scale (the rows are
    float32, and the compiled model took the MJCF's 9-digit values: 5e-10 relative)."""
    if got.keys() != want.keys():
        return False
    for name, b in want.items():
        a = got[name]
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        if a.dtype.kind != "f":
            if not np.array_equal(a, b):
                return False
        elif not np.allclose(a, b, rtol=0, atol=4 * np.finfo(np.float32).eps
                             * max(float(np.abs(b).max(initial=0.0)), 1e-30)):
            return False
    return True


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
    """Device state for rollouts of ``n`` worlds of one union for ``steps`` steps: Data (a
    contact pool of ``naconmax``, ``njmax`` constraint rows a world), histories, graph."""

    union: _Union  # kept alive: the run's cache key holds its id
    naconmax: int
    njmax: int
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


@dataclasses.dataclass
class _Placed:
    """One group of a rollout: its scenes (with their compiled entries) and worlds per scene,
    the union and run it went to (kept for inspection: ``WarpBackend.last_groups``)."""

    scenes: tuple
    comps: tuple
    counts: tuple
    union: _Union
    run: _Run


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
    union Models and how many (union, worlds, steps) device states to keep. world_buckets:
    round each launch's worlds up to a bucket (:func:`_bucket`; the extra worlds are simulated
    and dropped), so that rollouts of varying size replay a few captured graphs (default: on
    CUDA, where a world costs little and a capture much; on the CPU every world costs). On a
    GPU, contacts are gathered with atomics, so a repeated call matches the last one to
    float32 rounding only.
    """

    name = "warp"
    uses_devices = True

    def __init__(self, config: PhysicsConfig | None = None, *, device: str | None = None,
                 graph: bool = True, nconmax: int | None = None, njmax: int | None = None,
                 cache_size: int = 48, world_buckets: bool | None = None):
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
        self.world_buckets = self._device.is_cuda if world_buckets is None else bool(
            world_buckets)
        self._nconmax, self._njmax = nconmax, njmax
        self.cache_size = cache_size
        self._models: OrderedDict[bytes, _SceneModel] = OrderedDict()  # by MJCF digest
        self._templates: OrderedDict[bytes, _Template | None] = OrderedDict()  # object_key
        self._by_id: OrderedDict[tuple, tuple[Scene, _SceneModel]] = OrderedDict()
        self._row_specs: dict[tuple, dict | None] = {}  # (kind, pad) -> checked row layout
        self._pads: dict[tuple, int] = {}  # kind -> the object padding its scenes compile at
        self._unions: OrderedDict[int, _Union] = OrderedDict()
        self._runs: OrderedDict[tuple, _Run] = OrderedDict()
        self.last_groups: list[_Placed] = []  # the groups of the last rollout

    @property
    def deterministic(self) -> bool:
        """On the CPU device; on a GPU contacts are gathered with atomics (float32 rounding)."""
        return not self._device.is_cuda

    # -- compiled scenes --------------------------------------------------------------------

    def _compiled(self, scene: Scene, pad: int = 0) -> _SceneModel:
        """``scene`` at its object padded to ``pad`` mesh geoms (0: its own), cached per scene
        object: a mesh object with ellipsoid links is written into its object's template
        (:class:`_Template`: no MJCF, no compile), another scene compiled (cached per MJCF
        text)."""
        pad = max(pad, len(scene.obj.parts))
        key = (id(scene), pad)
        hit = self._by_id.get(key)
        if hit is not None:
            self._by_id.move_to_end(key)
            return hit[1]
        comp = None
        if scene.obj.parts and scene.link_vertices is None:
            comp = self._templated(scene, pad)
        if comp is None:
            comp = self._from_text(scene, scene_mjcf(scene, self.config, pad_parts=pad), pad)
        self._by_id[key] = (scene, comp)
        while len(self._by_id) > _SCENE_CACHE:
            self._by_id.popitem(last=False)
        return comp

    def _from_text(self, scene: Scene, text: str, pad: int, *, keep: bool = False):
        """The entry of ``scene``'s MJCF ``text`` (cached per text), with its MjModel where
        ``keep`` (then compiled afresh: a template is written into)."""
        digest = hashlib.sha1(text.encode()).digest()
        comp = None if keep else self._models.get(digest)
        mjm = None
        if comp is None:
            import mujoco

            with stage("physics.compile"):
                try:
                    mjm = mujoco.MjModel.from_xml_string(text)
                except ValueError as exc:
                    raise compile_error(scene, exc) from exc
                comp = self._compile(scene, mjm, pad, digest)
            self._models[digest] = comp
        self._models.move_to_end(digest)
        while len(self._models) > _SCENE_CACHE:
            self._models.popitem(last=False)
        return (comp, mjm) if keep else comp

    def _templated(self, scene: Scene, pad: int) -> _SceneModel | None:
        """``scene`` written into its object's template (made from this scene if there is
        none), or None where that cannot serve: a form whose rows put_model changes, or a
        template whose written rows disagreed with its compiled ones (then every scene of the
        object is compiled)."""
        import mujoco

        okey = object_key(scene, pad)
        if okey not in self._templates:
            comp, mjm = self._from_text(scene, scene_mjcf(scene, self.config, pad_parts=pad),
                                        pad, keep=True)
            tpl = _Template(comp, mjm, mujoco.MjData(mjm))
            if self._row_specs.get((_kind(scene), pad)) is None or not _rows_agree(
                    self._write(tpl, scene).arrays, comp.arrays):
                tpl = None
            self._templates[okey] = tpl
            while len(self._templates) > _TEMPLATES:
                self._templates.popitem(last=False)
        self._templates.move_to_end(okey)
        tpl = self._templates[okey]
        if tpl is None:
            return None
        with stage("physics.write"):
            return self._write(tpl, scene)

    def _write(self, tpl: _Template, scene: Scene) -> _SceneModel:
        """``scene``'s entry from its template: its values written, mj_setConst, the
        per-scene rows read back (the others are the template's)."""
        import mujoco

        write_scene_values(tpl.mjm, scene)
        mujoco.mj_setConst(tpl.mjm, tpl.data)
        spec = self._row_specs[(_kind(scene), tpl.comp.pad)]
        rows = dict(tpl.comp.arrays)
        h = hashlib.sha1(tpl.comp.key)
        for n in sorted(_PER_SCENE & set(spec)):
            dtype, shape = spec[n]
            rows[n] = np.asarray(getattr(tpl.mjm, n)).astype(dtype).reshape(shape)
            h.update(rows[n].tobytes())
        return dataclasses.replace(tpl.comp, scene=scene, key=h.digest(), arrays=rows)

    def _compile(self, scene: Scene, mjm, pad: int, digest: bytes) -> _SceneModel:
        import mujoco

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
        meshes = {name: hashlib.sha1(np.ascontiguousarray(v, dtype=np.float64).tobytes())
                  .hexdigest() for name, v in mesh_assets(scene).items()}
        mesh_id = {mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_MESH, name): content
                   for name, content in meshes.items()}
        geom_mesh = {int(g): mesh_id[int(mjm.geom_dataid[g])]
                     for g in np.flatnonzero(mjm.geom_dataid >= 0) if int(g) not in pads}
        nconmax, njmax, most = self._sizes(mjm, pads)
        return _SceneModel(scene, digest, digest, pad, self._rows_of(mjm, (_kind(scene), pad)),
                           meshes, geom_mesh,
                           {c: _mesh_digest(mjm, m) for m, c in mesh_id.items()}, pads,
                           int(mjm.sensor_adr[sensor]), nconmax, njmax, _fixed_digest(mjm), most)

    def _rows_of(self, mjm, form: tuple) -> dict:
        """mujoco-warp's batchable Model arrays of ``mjm``, one world's row each. ``put_model``
        copies them from the MjModel; that is checked (against ``put_model`` on the host) for
        the first scene of each (kind, padding) ``form``, whose rows then give the dtypes and
        shapes of the copies; a form whose arrays put_model changes takes put_model's for every
        scene (slow: tens of milliseconds each)."""
        names = _model_array_fields()[0]
        spec = self._row_specs.get(form, False)
        if spec is False or spec is None:
            mjw = _mjw()
            with _wp().ScopedDevice("cpu"):  # host copies: only its arrays are kept
                model = mjw.put_model(mjm)
            rows = {name: getattr(model, name).numpy()[0] for name in names
                    if getattr(model, name, None) is not None}
            if spec is False:
                same = all(hasattr(mjm, n) and np.asarray(getattr(mjm, n)).size == r.size
                           and np.array_equal(np.asarray(getattr(mjm, n)).astype(r.dtype)
                                              .reshape(r.shape), r) for n, r in rows.items())
                self._row_specs[form] = ({n: (r.dtype, r.shape) for n, r in rows.items()}
                                         if same else None)
            return rows
        return {n: np.asarray(getattr(mjm, n)).astype(dtype).reshape(shape)
                for n, (dtype, shape) in spec.items()}

    # -- union Models -----------------------------------------------------------------------

    def _union_for(self, comps: list[_SceneModel], n_world: int) -> _Union:
        """A cached union that holds ``comps`` (their signature, meshes and unbatched arrays)
        in at least ``n_world`` rows, else a new one: it takes over the most recent union's
        meshes of that signature (unless it would hold more than _UNION_MESHES), so that the
        unions of a process converge on one that fits every scene it simulates."""
        sig = comps[0].signature
        most = max(c.nconmax for c in comps), max(c.njmax for c in comps)
        for key in reversed(self._unions):
            u = self._unions[key]
            if u.signature == sig and u.capacity >= n_world and all(
                    self._fits(u, c) is not None for c in comps):
                self._unions.move_to_end(key)
                u.nconmax, u.njmax = max(u.nconmax, most[0]), max(u.njmax, most[1])
                return u
        prev = next((u for u in reversed(self._unions.values()) if u.signature == sig), None)
        with stage("physics.union"):
            u = self._new_union(comps, n_world, prev)
        u.nconmax, u.njmax = most
        if prev is not None:
            u.nconmax, u.njmax = max(u.nconmax, prev.nconmax), max(u.njmax, prev.njmax)
        if prev is not None and set(prev.vertices) <= set(u.vertices):  # superseded
            self._drop_union(prev)
        while len(self._unions) >= self.cache_size:
            self._drop_union(next(iter(self._unions.values())))
        self._unions[id(u)] = u
        return u

    def _drop_union(self, u: _Union) -> None:
        self._unions.pop(id(u), None)
        for key in [k for k, r in self._runs.items() if r.union is u]:
            del self._runs[key]

    @staticmethod
    def _fits(u: _Union, comp: _SceneModel):
        """``comp``'s geom_dataid row in ``u`` (padding -1), or None where ``u`` cannot hold it
        (a mesh it lacks or processed otherwise, an unbatched array that differs)."""
        if comp.fit_key in u.dataid:
            return u.dataid[comp.fit_key]
        row = None
        if all(u.mesh_check.get(c) == comp.mesh_check[c] for c in comp.geom_mesh.values()) and \
                all(np.array_equal(r, u.base_rows[n]) for n, r in comp.arrays.items()
                    if n not in u.batched):
            row = comp.arrays["geom_dataid"].copy()
            row[row >= 0] = -1
            for g, content in comp.geom_mesh.items():
                row[g] = u.mesh_ids[content]
        u.dataid[comp.fit_key] = row
        return row

    def _new_union(self, comps: list[_SceneModel], n_world: int, prev: _Union | None
                   ) -> _Union:
        """The union Model of ``comps`` (and of ``prev``'s meshes, batched arrays and capacity
        where given): the first comp's MJCF plus the other meshes as extra assets; batched
        arrays: _PER_SCENE, those the comps differ in, and prev's."""
        import mujoco

        mjw = _mjw()
        base = comps[0]
        own = set(base.meshes.values())
        vertices: dict[str, np.ndarray] = {}
        if prev is not None and len(prev.vertices) < _UNION_MESHES:
            vertices.update(prev.vertices)
        for c in comps:
            assets = None
            for name, content in c.meshes.items():
                if content not in vertices:
                    assets = assets if assets is not None else mesh_assets(c.scene)
                    vertices[content] = assets[name]
        extra = {f"union_mesh{i}": v for i, v in
                 enumerate(v for c, v in vertices.items() if c not in own)}
        try:
            mjm = mujoco.MjModel.from_xml_string(scene_mjcf(
                base.scene, self.config, pad_parts=base.pad, extra_meshes=extra))
        except ValueError as exc:
            raise ValueError(f"scenes {[c.scene.name for c in comps]}: MuJoCo could not "
                             f"compile their shared model: {exc}") from exc
        if _fixed_digest(mjm) != base.fixed:
            raise RuntimeError(f"scenes {[c.scene.name for c in comps]}: their union model's "
                               "unbatched arrays differ from the first scene's")
        names = dict(base.meshes)  # mesh name in the union -> content
        names.update({f"union_mesh{i}": c for i, c in
                      enumerate(c for c in vertices if c not in own)})
        mesh_ids = {c: mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_MESH, n)
                    for n, c in names.items()}
        batched = set(_PER_SCENE) | set(prev.batched if prev is not None else ())
        batched |= {n for n, r in base.arrays.items()
                    if any(not np.array_equal(c.arrays[n], r) for c in comps[1:])}
        batched &= set(base.arrays)
        capacity = max(_bucket(n_world) if self.world_buckets else n_world,
                       prev.capacity if prev is not None else 0)
        with self._scoped_device():
            model = mjw.put_model(mjm, batch_sizes={k: capacity for k in batched})
            for name, r in base.arrays.items():
                if name not in batched and not np.array_equal(
                        getattr(model, name).numpy()[0], r):  # the union's own differs
                    getattr(model, name).assign(r[None])
        model.opt.warn_overflow = 0  # overflows are checked after the rollout and raised
        if self._device.is_cuda and not _wp().is_conditional_graph_supported():
            model.opt.graph_conditional = False
        geoms = [mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(mjm.ngeom)]
        u = _Union(base.signature, base.pad, mjm, model, capacity, frozenset(batched),
                   base.arrays, mesh_ids, {c: _mesh_digest(mjm, m) for c, m in mesh_ids.items()},
                   vertices, base.sensor_adr, geom_roles(base.scene, geoms))
        for c in comps:
            if self._fits(u, c) is None:
                raise RuntimeError(f"scene {c.scene.name!r}: its meshes compiled differently "
                                   "in the batch's union model")
        return u

    def _place(self, u: _Union, comps: list[_SceneModel], counts: list[int], n: int) -> None:
        """Write the batched rows of ``n`` worlds into ``u``: counts[i] worlds of comps[i] in
        order, then copies of the last world's (padding worlds)."""
        placed = (tuple(c.key for c in comps), tuple(counts), n)
        if u.placed == placed:
            return
        extra = n - int(sum(counts))
        with self._scoped_device():
            for name in sorted(u.batched):
                rows = [u.dataid[c.fit_key] if name == "geom_dataid" else c.arrays[name]
                        for c in comps]
                reps = list(counts)
                reps[-1] += extra
                arr = np.concatenate([np.repeat(r[None], k, axis=0)
                                      for r, k in zip(rows, reps, strict=True)])
                getattr(u.model, name)[:n].assign(arr)
        u.placed = placed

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
        self.last_groups = []
        self._runs.clear()
        self._unions.clear()
        self._models.clear()
        self._by_id.clear()
        self._templates.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- device states ----------------------------------------------------------------------

    def _new_run(self, u: _Union, n: int, steps: int, naconmax: int, njmax: int) -> _Run:
        wp, mjw = _wp(), _mjw()
        with self._scoped_device():
            data = mjw.make_data(u.mjm, nworld=n, naconmax=naconmax, njmax=njmax)
            return _Run(union=u, naconmax=naconmax, njmax=njmax, data=data,
                        start=wp.zeros((n, 7), dtype=wp.float32),
                        com=wp.zeros((n, 3), dtype=wp.float32),
                        pre=wp.zeros((n, 7), dtype=wp.float32),
                        limits=wp.zeros(2, dtype=wp.float32),
                        step=wp.zeros(n, dtype=wp.int32),
                        bad=wp.zeros(n, dtype=wp.int32),
                        obj_hist=wp.zeros((n, steps, _OBJ_DIM), dtype=wp.float32),
                        wrench_hist=wp.zeros((n, steps, _WRENCH_DIM), dtype=wp.float32),
                        reset_hist=wp.zeros((n, steps), dtype=wp.int32))

    def _run(self, u: _Union, n: int, steps: int, naconmax: int, njmax: int) -> _Run:
        """The cached run of ``n`` worlds of ``u`` for ``steps`` steps with at least this pool
        and these rows a world; a new one (or one replacing a run that has less: a new Data
        and graph) pools the most contacts a world of the union's scenes can have
        (``u.nconmax``) for every world, and gives each their most rows (``u.njmax``), so that
        other scenes of the union fit it too."""
        key = (id(u), n, steps)
        run = self._runs.get(key)
        if run is not None and run.naconmax >= naconmax and run.njmax >= njmax:
            self._runs.move_to_end(key)
            return run
        naconmax, njmax = max(naconmax, n * u.nconmax), max(njmax, u.njmax)
        if run is not None:
            del self._runs[key]
        while len(self._runs) >= self.cache_size:
            self._runs.popitem(last=False)
        run = self._runs[key] = self._new_run(u, n, steps, naconmax, njmax)
        return run

    def _step(self, u: _Union, run: _Run, lay: Layout, rec: _Recorder | None = None) -> None:
        """One physics step of every world, then (recording) the contact-record kernel, then
        the record-and-reset kernel."""
        wp, mjw = _wp(), _mjw()
        d = run.data
        mjw.step(u.model, d)
        if rec is not None:
            c = d.contact
            wp.launch(_contact_kernel(), dim=d.naconmax,
                      inputs=[int(u.model.opt.cone), c.frame, c.friction, c.dim,
                              c.efc_address, c.adhesion, d.efc.force, d.njmax, d.nacon,
                              c.worldid, c.geom, c.pos, c.dist, *rec.roles, rec.recorded,
                              run.step, rec.count, *rec.rows])
        wp.launch(_record_kernel(), dim=d.nworld,
                  inputs=[d.qpos, d.qvel, d.qacc_warmstart, d.sensordata, u.sensor_adr,
                          lay.obj_qpos, lay.obj_qvel, run.start, run.com, run.pre, run.limits,
                          run.step, run.obj_hist, run.wrench_hist, run.reset_hist, run.bad])

    def _start(self, u: _Union, run: _Run, init: tuple[np.ndarray, ...],
               rec: _Recorder | None = None) -> None:
        """Reset the Data (time, warm start, contacts, overflow flags...) and write the initial
        states and reset limits (and zero the recorder's counters)."""
        mjw = _mjw()
        qpos, ctrl, mocap_pos, mocap_quat, start, com, limits = init
        d = run.data
        mjw.reset_data(u.model, d)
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

    def _simulate(self, u: _Union, run: _Run, lay: Layout, steps: int,
                  init: tuple[np.ndarray, ...], graph: bool, rec: _Recorder | None = None
                  ) -> None:
        """Run the T steps from ``init``; with ``rec`` (``run.recorder``), recording contacts
        (its own graph: the plain one stays as it was)."""
        wp = _wp()
        owner = run if rec is None else rec  # whose warm-up and graph
        with self._scoped_device():
            if not (run.warm and owner.warm):  # build every kernel outside any capture
                self._start(u, run, init, rec)
                self._step(u, run, lay, rec)
                run.warm = owner.warm = True
            self._start(u, run, init, rec)
            if not graph:
                for _ in range(steps):
                    self._step(u, run, lay, rec)
                return
            if owner.graph is None:
                # Every module was loaded by the warm-up step: capture without loading all of
                # Warp's registered modules (mujoco-warp registers many this never uses).
                with stage("physics.capture"), wp.ScopedCapture(
                        device=self._device, force_module_load=False) as capture:
                    for _ in range(steps):
                        self._step(u, run, lay, rec)
                owner.graph = capture.graph
            wp.capture_launch(owner.graph)

    # -- the rollout ------------------------------------------------------------------------

    def _groups_of(self, scenes: Sequence[Scene], idx: np.ndarray
                   ) -> list[tuple[list[int], int]]:
        """The used scenes' indices, grouped by what one Model can hold (see _kind), with the
        object padding they compile at: the most parts of the kind's scenes so far (so that
        later rollouts reuse the unions of earlier ones)."""
        kinds: dict[tuple, list[int]] = {}
        for s in np.unique(idx).tolist():
            kinds.setdefault(_kind(scenes[s]), []).append(s)
        groups: dict[tuple, list[int]] = {}
        pads = {}
        for k, members in kinds.items():
            pad = pads[k] = max(self._pads.get(k, 0),
                                *(len(scenes[s].obj.parts) for s in members))
            self._pads[k] = pad
            for s in members:
                groups.setdefault((k, self._compiled(scenes[s], pad).signature), []).append(s)
        return [(members, pads[k]) for (k, _), members in groups.items()]

    def prepare(self, scenes: Sequence[Scene], worlds: int = 1) -> None:
        """Build the union Model that holds every mesh of ``scenes`` in rows for ``worlds``
        worlds (and compile the scenes at their kind's padding): a later rollout of scenes of
        those objects, whatever their hands and poses, reuses it and the graphs captured on it
        instead of growing a new union (and capturing anew) each time an object appears."""
        scenes = list(scenes)
        if not scenes:
            return
        n = _bucket(int(worlds)) if self.world_buckets else int(worlds)
        for members, pad in self._groups_of(scenes, np.arange(len(scenes))):
            self._union_for([self._compiled(scenes[s], pad) for s in members], max(1, n))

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
        self.last_groups = []
        for members, pad in self._groups_of(scenes, idx):  # one Model, one launch per group
            per = [np.flatnonzero(idx == s) for s in members]
            rows = np.concatenate(per)
            n = len(rows)
            cap = _bucket(n) if self.world_buckets else n
            comps = [self._compiled(scenes[s], pad) for s in members]
            counts = [len(r) for r in per]
            u = self._union_for(comps, cap)
            run = self._run(u, cap, steps,
                            int(sum(c.nconmax * k for c, k in zip(comps, counts, strict=True))),
                            max(c.njmax for c in comps))
            self._place(u, comps, counts, cap)
            init = self._init(lay, [scenes[s] for s in members], vartheta, translation, per,
                              limits, cap)
            self.last_groups.append(_Placed(tuple(scenes[s] for s in members), tuple(comps),
                                            tuple(counts), u, run))
            flags = None if recorded is None else np.isin(rows, recorded)
            rec = None if flags is None or not flags.any() else self._recorder(
                u, run, steps, comps, counts, flags)
            with stage("physics.run"):  # the launches (or graph) and the copies back
                self._simulate(u, run, lay, steps, init, self.graph, rec)
                overflow = run.data.overflow.numpy()[:n]
                if overflow.any():
                    self._check_overflow(u, overflow, members, scenes, comps, counts, lay,
                                         steps, init)
                if rec is not None:
                    pieces.append(self._records(rec, rows, members, scenes))
                obj[rows] = run.obj_hist.numpy()[:n]
                wrench[rows] = run.wrench_hist.numpy()[:n]
                reset[rows] = run.reset_hist.numpy()[:n] != 0
                bad[rows] = run.bad.numpy()[:n] != 0
                hand_qpos[rows] = run.data.qpos.numpy()[:n, :lay.n_hinge]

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

    def _recorder(self, u: _Union, run: _Run, steps: int, comps: list[_SceneModel],
                  counts: list[int], flags: np.ndarray) -> _Recorder:
        """``run``'s recorder, (re)allocated if it has fewer rows a step than the flagged worlds
        can have contacts (at most the pool), its world flags set to ``flags`` (n,) bool (the
        padding worlds after them are not recorded)."""
        wp = _wp()
        most = np.repeat([c.most for c in comps], counts)
        need = int(min(run.naconmax, most[flags].sum()))
        rec = run.recorder
        if rec is None or rec.capacity < need:
            with self._scoped_device():
                shape = (steps, need)
                rows = (*(wp.zeros(shape, dtype=wp.int32) for _ in range(4)),
                        *(wp.zeros(shape, dtype=wp.vec3) for _ in range(3)),
                        wp.zeros(shape, dtype=wp.float32))
                roles = tuple(wp.array(r.astype(np.int32), dtype=wp.int32) for r in u.roles)
                rec = run.recorder = _Recorder(need, wp.zeros(run.data.nworld, dtype=wp.int32),
                                               wp.zeros(steps, dtype=wp.int32), rows, roles)
        padded = np.zeros(run.data.nworld, dtype=np.int32)
        padded[:len(flags)] = flags
        rec.recorded.assign(padded)
        return rec

    @staticmethod
    def _records(rec: _Recorder, rows: np.ndarray, members: list[int],
                 scenes: Sequence[Scene]) -> ContactRecord:
        """The recorder's rows after a rollout as a :class:`ContactRecord` (worlds renumbered
        to the batch's, ``rows``), in step then contact-slot order; CapacityError if a step
        had more rows than the recorder holds."""
        count = rec.count.numpy()
        if (count > rec.capacity).any():
            raise CapacityError(
                f"mujoco-warp recorded more contacts in a step ({int(count.max())}) than the "
                f"{rec.capacity} its recorded worlds can have (scenes "
                f"{[scenes[m].name for m in members]})",
                [(m, scenes[m].name) for m in members])
        world, slot, link, part, pos, normal, force, dist = (a.numpy() for a in rec.rows)
        keep = np.arange(rec.capacity)[None] < count[:, None]  # (T, capacity)
        step = np.nonzero(keep)[0]
        order = np.lexsort((slot[keep], step))
        out = ContactRecord(rows[world[keep]], step, link[keep], part[keep], pos[keep],
                            normal[keep], force[keep], dist[keep])
        return ContactRecord.concat([out]).take(order)  # int64 and float64

    @staticmethod
    def _init(lay: Layout, members: list[Scene], vartheta: np.ndarray, translation: np.ndarray,
              per: list[np.ndarray], limits: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
        """float32 (qpos, ctrl, mocap_pos, mocap_quat, start pose (n, 7), centre of mass (n, 3),
        limits) of a group's ``n`` worlds (members[i]'s at rows per[i] of vartheta /
        translation; then padding worlds: the last world's hand moved _PAD_OFFSET away); every
        entry but limits is per world."""
        f32 = functools.partial(np.ascontiguousarray, dtype=np.float32)
        states = [world_states(s, vartheta[r], translation[r])
                  for s, r in zip(members, per, strict=True)]
        com = np.concatenate([np.broadcast_to(s.obj.com, (len(r), 3))
                              for s, r in zip(members, per, strict=True)])
        qpos, ctrl, mocap_pos, mocap_quat = (
            np.concatenate([getattr(w, f) for w in states])
            for f in ("qpos", "ctrl", "mocap_pos", "mocap_quat"))
        extra = n - len(qpos)
        if extra:
            qpos, ctrl, mocap_pos, mocap_quat, com = (
                np.concatenate((a, np.repeat(a[-1:], extra, axis=0)))
                for a in (qpos, ctrl, mocap_pos, mocap_quat, com))
            mocap_pos[-extra:, 0] += _PAD_OFFSET
        return (f32(qpos), f32(ctrl), f32(mocap_pos), f32(mocap_quat),
                f32(qpos[:, lay.obj_qpos:lay.obj_qpos + 7]), f32(com), limits)

    def _check_overflow(self, u: _Union, overflow: np.ndarray, members: list[int],
                        scenes: Sequence[Scene], comps: list[_SceneModel], counts: list[int],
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
        owner = np.repeat(np.arange(len(members)), counts)
        pool = flags["BROADPHASE"] | flags["NARROWPHASE"]
        culprits: dict[int, np.ndarray] = {}  # member position -> its worlds' flags
        if (hit & pool).any() and len(members) > 1:
            start = np.cumsum((0, *counts))
            for i, comp in enumerate(comps):
                k = counts[i]
                alone = self._new_union([comp], k, None)
                run = self._new_run(alone, k, steps, comp.nconmax * k, comp.njmax)
                self._place(alone, [comp], [k], k)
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
            comp = comps[i]
            names = ", ".join(f"{k} in {int(((h & b) != 0).sum())} of {len(h)} worlds"
                              for k, b in flags.items() if (h & b).any())
            parts.append(f"scenes[{members[i]}] {scenes[members[i]].name!r} ({names}; nconmax="
                         f"{comp.nconmax}, njmax={comp.njmax} per world)")
        raise CapacityError("mujoco-warp overflowed its preallocated contacts or constraint "
                            "rows, so some were dropped, in " + "; ".join(parts)
                            + ". Pass larger nconmax / njmax to WarpBackend.",
                            [(members[i], scenes[members[i]].name) for i in culprits])
