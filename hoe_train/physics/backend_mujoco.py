"""MuJoCo C backend: many worlds on CPU threads through ``mujoco.rollout``.

Each scene's MJCF (``mjcf.py``) is compiled once: the models are cached by their MJCF text (so
scenes with different link meshes, ``Scene.link_vertices``, never share a model, and a copy of a
scene, e.g. the stability cost's clipped one, reuses its original's), the most recent
``cache_size`` of them; a batch of rollouts may mix scenes of the same DoF form (``rollout``
takes a model per world). The paper's reset rule
needs a decision after every step, which ``mujoco.rollout`` cannot make, so it is applied
exactly by re-running: all worlds run T steps; a world whose object strayed at step s is
restarted from its state after step s with the object put back at rest in its start pose, for
the remaining steps, and so on until no world strays. Only the restarted worlds' remaining
steps are simulated again. (The restart begins with a cold constraint-solver warm start, which
changes results within the solver's tolerance only.)

``mujoco.rollout`` returns no per-contact data, so the worlds of ``record_contacts`` are stepped
here instead, one ``mj_step`` at a time from Python with the calls ``mujoco.rollout`` makes (the
same state, controls, warm start and warning rule; a reset restarts at once where the batch
path re-runs), and each step's ``d.contact`` / ``mj_contactForce`` are read after it: they are
that step's forward pass, on the pre-step pose. Their other fields are bit-identical to an
unrecorded call's; the cost is one Python-driven world at a time instead of the thread pool
(0.3 ms a world-step against 0.09 ms on one thread, palm_up's cube, about 6 contacts).

``mujoco`` is imported lazily: the CLI and the converters must not pay for it at start-up.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np

from ..stages import stage
from .backend import Backend
from .config import PhysicsConfig
from .mjcf import SENSOR_DIM, Layout, compile_error, geom_roles, scene_mjcf, world_states
from .rollout import (
    EXPLODED_SPEED,
    ContactRecord,
    RolloutResult,
    check_batch,
    hand_depth,
    hand_wrench,
    pre_step_pose,
    recorded_worlds,
    strayed,
)
from .scene import Scene

__all__ = ["MujocoBackend"]


def _mujoco():
    import mujoco
    import mujoco.rollout

    return mujoco


class MujocoBackend(Backend):
    """Rollouts of scenes on ``threads`` CPU threads (default: all cores); float64, worlds
    independent, bit-identical repeats (the :class:`~hoe_train.physics.backend.Backend`
    contract's ``deterministic``).

    ``rollout(scenes, vartheta, translation, steps, ...)`` simulates world w of scene
    ``scenes[scene_index[w]]`` from the sampled pose vartheta[w] (3 + dof,) [rad] and root
    translation translation[w] (3,) [m].
    """

    name = "mujoco"
    threaded = True
    device = "cpu"

    def __init__(self, config: PhysicsConfig | None = None, *, threads: int | None = None,
                 cache_size: int = 1024):
        if not (isinstance(cache_size, int) and cache_size >= 1):
            raise ValueError(f"MujocoBackend: cache_size must be a positive integer, got "
                             f"{cache_size!r}")
        self.config = config or PhysicsConfig()
        self.threads = threads or os.cpu_count() or 1
        self.cache_size = cache_size
        # MJCF digest -> [MjModel, geom roles or None]; id(scene) -> (scene, digest), the scene
        # kept alive so that its id stays unique while it is listed
        self._models: OrderedDict[bytes, list] = OrderedDict()
        self._digests: OrderedDict[int, tuple[Scene, bytes]] = OrderedDict()
        self._pool = None

    @property
    def deterministic(self) -> bool:
        return True

    def _entry(self, scene: Scene) -> list:
        """[MjModel, geom roles or None] of ``scene``, compiled on first use of its MJCF."""
        hit = self._digests.get(id(scene))
        if hit is not None and hit[1] in self._models:
            self._digests.move_to_end(id(scene))
            self._models.move_to_end(hit[1])
            return self._models[hit[1]]
        text = scene_mjcf(scene, self.config)
        digest = hashlib.sha1(text.encode()).digest()
        entry = self._models.get(digest)
        if entry is None:
            mj = _mujoco()
            try:
                with stage("physics.compile"):
                    model = mj.MjModel.from_xml_string(text)
            except ValueError as exc:  # MuJoCo's compile errors name the element
                raise compile_error(scene, exc) from exc
            entry = self._models[digest] = [model, None]
        self._models.move_to_end(digest)
        self._digests[id(scene)] = (scene, digest)
        self._digests.move_to_end(id(scene))
        for cache in (self._models, self._digests):
            while len(cache) > self.cache_size:
                cache.popitem(last=False)
        return entry

    def model(self, scene: Scene):
        """The compiled MjModel of ``scene`` (cached by its MJCF text)."""
        return self._entry(scene)[0]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.__exit__(None, None, None)
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def _rollout_pool(self):
        if self._pool is None:
            mj = _mujoco()
            self._pool = mj.rollout.Rollout(nthread=self.threads)
            self._pool.__enter__()
        return self._pool

    def rollout(self, scenes: Sequence[Scene], vartheta: np.ndarray, translation: np.ndarray,
                steps: int, *, scene_index: np.ndarray | None = None,
                reset_distance: float = 0.1, reset_angle: float = 0.3 * np.pi,
                record_contacts: Sequence[int] | bool = False) -> RolloutResult:
        """W rollouts of ``steps`` steps; see :class:`RolloutResult` for the fields.

        vartheta (W, 3 + dof), translation (W, 3); scene_index (W,) int into ``scenes``
        (default: all worlds of ``scenes[0]``). All scenes must share one DoF form.
        record_contacts: worlds whose contacts to record (see the module docstring).
        """
        mj = _mujoco()
        scenes, vartheta, translation, idx, steps, lay = check_batch(
            scenes, vartheta, translation, steps, scene_index, reset_distance, reset_angle)
        n_world = len(vartheta)
        recorded = recorded_worlds(record_contacts, n_world)
        models = [self.model(s) for s in scenes]
        spec = int(mj.mjtState.mjSTATE_FULLPHYSICS)
        cspec = int(mj.mjtState.mjSTATE_CTRL | mj.mjtState.mjSTATE_MOCAP_POS
                    | mj.mjtState.mjSTATE_MOCAP_QUAT)
        nstate = mj.mj_stateSize(models[0], spec)
        q0 = 1  # state layout: time, qpos, qvel, act...
        v0 = 1 + lay.nq

        state0 = np.zeros((n_world, nstate))
        control = np.zeros((n_world, lay.n_hinge + 7))
        start_pos = np.zeros((n_world, 3))
        start_quat = np.zeros((n_world, 4))
        com = np.zeros((n_world, 3))
        for s, scene in enumerate(scenes):
            rows = np.flatnonzero(idx == s)
            if len(rows) == 0:
                continue
            ws = world_states(scene, vartheta[rows], translation[rows])
            state0[rows, q0:q0 + lay.nq] = ws.qpos
            control[rows] = np.concatenate((ws.ctrl, ws.mocap_pos, ws.mocap_quat), 1)
            start_pos[rows] = ws.qpos[:, lay.obj_qpos:lay.obj_qpos + 3]
            start_quat[rows] = ws.qpos[:, lay.obj_qpos + 3:lay.obj_qpos + 7]
            com[rows] = scene.obj.com

        states = np.zeros((n_world, steps, nstate))
        sensors = np.zeros((n_world, steps, SENSOR_DIM))
        reset = np.zeros((n_world, steps), dtype=bool)
        pool = self._rollout_pool()
        # One MjData per thread *per scene model*: an MjData made for one scene's model must
        # not step another's (scenes differ in meshes and mass properties; stepping scene B
        # with scene A's data gave NaN at the first step on a synthetic pair), so worlds are
        # rolled out scene by scene, each with data of its own model.
        datas: dict[int, list] = {}

        # Pending runs: (worlds, first step, initial states).
        batch = (np.arange(n_world) if recorded is None
                 else np.setdiff1d(np.arange(n_world), recorded))
        pending = [(batch, 0, state0[batch])]
        while pending:
            worlds, first, init = pending.pop()
            n = steps - first
            if len(worlds) == 0 or n <= 0:
                continue
            ctrl = np.ascontiguousarray(np.broadcast_to(control[worlds, None], (len(worlds), n,
                                                                               control.shape[1])))
            st = np.empty((len(worlds), n, nstate))
            sd = np.empty((len(worlds), n, SENSOR_DIM))
            for s_ in np.unique(idx[worlds]):
                sel = idx[worlds] == s_
                if s_ not in datas:
                    datas[s_] = [mj.MjData(models[s_]) for _ in range(self.threads)]
                with stage("physics.run"):
                    st[sel], sd[sel] = pool.rollout([models[s_]] * int(sel.sum()), datas[s_],
                                                    np.ascontiguousarray(init[sel]),
                                                    np.ascontiguousarray(ctrl[sel]),
                                                    control_spec=cspec, nstep=n)
            states[worlds, first:] = st
            sensors[worlds, first:] = sd
            pos = st[..., q0 + lay.obj_qpos:q0 + lay.obj_qpos + 3]
            quat = st[..., q0 + lay.obj_qpos + 3:q0 + lay.obj_qpos + 7]
            bad = strayed(pos, quat, start_pos[worlds, None], start_quat[worlds, None],
                          reset_distance, reset_angle)
            bad &= np.isfinite(st).all(-1)
            hit = bad.any(1)
            if not hit.any():
                continue
            first_hit = np.argmax(bad, axis=1)
            for step in np.unique(first_hit[hit]):
                sel = hit & (first_hit == step)
                w = worlds[sel]
                reset[w, first + step] = True
                restart = st[sel, step].copy()
                restart[:, q0 + lay.obj_qpos:q0 + lay.obj_qpos + 3] = start_pos[w]
                restart[:, q0 + lay.obj_qpos + 3:q0 + lay.obj_qpos + 7] = start_quat[w]
                restart[:, v0 + lay.obj_qvel:v0 + lay.obj_qvel + 6] = 0.0
                pending.append((w, first + step + 1, restart))

        records = None
        if recorded is not None:
            pieces = []
            for w in recorded:
                s_ = idx[w]
                if s_ not in datas:
                    datas[s_] = [mj.MjData(models[s_]) for _ in range(self.threads)]
                states[w], sensors[w], reset[w], rec = _stepped(
                    mj, models[s_], datas[s_][0], self._roles(scenes[s_]), state0[w],
                    control[w], steps, lay, start_pos[w], start_quat[w], reset_distance,
                    reset_angle)
                pieces.append(rec._replace(world=np.full(len(rec.world), w, np.int64)))
            records = ContactRecord.concat(pieces)

        obj_pos = states[..., q0 + lay.obj_qpos:q0 + lay.obj_qpos + 3]
        obj_quat = states[..., q0 + lay.obj_qpos + 3:q0 + lay.obj_qpos + 7]
        pre_pos, pre_quat = pre_step_pose(obj_pos, obj_quat, start_pos, start_quat, reset)
        contacts, force, torque = hand_wrench(sensors, pre_pos, pre_quat, com[:, None])
        depth = hand_depth(sensors)
        speed = np.linalg.norm(states[..., v0 + lay.obj_qvel:v0 + lay.obj_qvel + 3], axis=-1)
        failed = ~np.isfinite(states).all((1, 2)) | ~np.isfinite(sensors).all((1, 2))
        # MuJoCo C answers a non-finite acceleration by resetting the data (time back to 0)
        # with a warning; inside a rollout that shows only as a clock that jumped.
        dt = self.config.timestep
        clock = (np.arange(steps) + 1) * dt
        failed |= (np.abs(states[..., 0] - clock) > 0.5 * dt).any(1)
        failed |= np.nan_to_num(speed, nan=np.inf).max(1) > EXPLODED_SPEED
        hand_qpos = states[:, -1, q0:q0 + lay.n_hinge]
        return RolloutResult(contacts, force, torque, obj_pos, obj_quat, reset, hand_qpos,
                             failed, depth, records)

    def _roles(self, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~hoe_train.physics.mjcf.geom_roles` of the scene's compiled model."""
        mj = _mujoco()
        entry = self._entry(scene)
        if entry[1] is None:
            model = entry[0]
            names = [mj.mj_id2name(model, mj.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)]
            entry[1] = geom_roles(scene, names)
        return entry[1]


def _stepped(mj, model, data, roles, state0: np.ndarray, control: np.ndarray, steps: int,
             lay: Layout, start_pos: np.ndarray, start_quat: np.ndarray, reset_distance: float,
             reset_angle: float):
    """One world stepped from Python exactly as the batch path steps it (``mujoco.rollout``'s
    calls: the FULLPHYSICS state set, a zero warm start and cleared warnings at every start;
    per step the controls set, then ``mj_step``, unless a warning stopped the rollout, which
    then repeats its state), restarted at once where the reset rule fires. Returns states
    (T, nstate), sensordata (T, SENSOR_DIM), reset (T,) and the :class:`ContactRecord` of its
    steps (world 0)."""
    spec = int(mj.mjtState.mjSTATE_FULLPHYSICS)
    cspec = int(mj.mjtState.mjSTATE_CTRL | mj.mjtState.mjSTATE_MOCAP_POS
                | mj.mjtState.mjSTATE_MOCAP_QUAT)
    q, v = 1 + lay.obj_qpos, 1 + lay.nq + lay.obj_qvel  # state layout: time, qpos, qvel...
    states = np.zeros((steps, len(state0)))
    sensors = np.zeros((steps, SENSOR_DIM))
    reset = np.zeros(steps, dtype=bool)
    control = np.ascontiguousarray(control)

    def begin(state):
        mj.mj_setState(model, data, np.ascontiguousarray(state), spec)
        data.qacc_warmstart[:] = 0.0
        data.warning.number[:] = 0

    begin(state0)
    pieces = []
    for t in range(steps):
        if not data.warning.number.any():
            mj.mj_setState(model, data, control, cspec)
            mj.mj_step(model, data)
        mj.mj_getState(model, data, states[t], spec)
        sensors[t] = data.sensordata
        pieces.append(_contacts(mj, model, data, roles, t))
        s = states[t]
        if np.isfinite(s).all() and strayed(s[q:q + 3], s[q + 3:q + 7], start_pos, start_quat,
                                            reset_distance, reset_angle):
            reset[t] = True
            restart = s.copy()
            restart[q:q + 3], restart[q + 3:q + 7], restart[v:v + 6] = start_pos, start_quat, 0.0
            begin(restart)
    return states, sensors, reset, ContactRecord.concat(pieces)


def _contacts(mj, model, data, roles, step: int) -> ContactRecord:
    """The hand-object contacts in ``data`` after a step (its forward pass's), world 0."""
    n = data.ncon
    if n == 0:
        return ContactRecord.concat([])
    link_of, part_of = roles
    con = data.contact
    geom = np.asarray(con.geom).reshape(n, 2)
    link, part = link_of[geom], part_of[geom]
    first = (link[:, 0] >= 0) & (part[:, 1] >= 0)  # the hand is geom1, the object geom2
    keep = first | ((link[:, 1] >= 0) & (part[:, 0] >= 0))
    wrench = np.zeros((n, 6))
    buf = np.zeros(6)
    for i in range(n):
        mj.mj_contactForce(model, data, i, buf)
        wrench[i] = buf
    frame = np.asarray(con.frame).reshape(n, 3, 3)  # rows: normal (geom1 -> geom2), tangents
    sign = np.where(first, 1.0, -1.0)[:, None]
    # mj_contactForce: geom1's force on geom2 in the contact frame; frame^T turns it to world.
    force = sign * np.einsum("nji,nj->ni", frame, wrench[:, :3])
    rec = ContactRecord(np.zeros(n, np.int64), np.full(n, step, np.int64),
                        np.where(first, link[:, 0], link[:, 1]),
                        np.where(first, part[:, 1], part[:, 0]),
                        np.array(con.pos, dtype=np.float64).reshape(n, 3),
                        sign * frame[:, 0], force,
                        np.array(con.dist, dtype=np.float64).reshape(n))
    return rec.take(keep)

