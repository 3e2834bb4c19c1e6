"""MuJoCo C backend: many worlds on CPU threads through ``mujoco.rollout``.

Each scene's MJCF (``mjcf.py``) is compiled once (cached per Scene object, so scenes with
different link meshes, ``Scene.link_vertices``, never share a model); a batch of rollouts may
mix scenes of the same DoF form (``rollout`` takes a model per world). The paper's reset rule
needs a decision after every step, which ``mujoco.rollout`` cannot make, so it is applied
exactly by re-running: all worlds run T steps; a world whose object strayed at step s is
restarted from its state after step s with the object put back at rest in its start pose, for
the remaining steps, and so on until no world strays. Only the restarted worlds' remaining
steps are simulated again. (The restart begins with a cold constraint-solver warm start, which
changes results within the solver's tolerance only.)

``mujoco`` is imported lazily: the CLI and the converters must not pay for it at start-up.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from .backend import Backend
from .config import PhysicsConfig
from .mjcf import SENSOR_DIM, compile_error, layout, scene_mjcf, world_states
from .rollout import (
    EXPLODED_SPEED,
    RolloutResult,
    check_batch,
    hand_wrench,
    pre_step_pose,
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

    def __init__(self, config: PhysicsConfig | None = None, *, threads: int | None = None):
        self.config = config or PhysicsConfig()
        self.threads = threads or os.cpu_count() or 1
        self._models: dict[int, object] = {}
        self._pool = None

    @property
    def deterministic(self) -> bool:
        return True

    def model(self, scene: Scene):
        """The compiled MjModel of ``scene`` (cached per scene object)."""
        key = id(scene)
        if key not in self._models:
            mj = _mujoco()
            try:
                model = mj.MjModel.from_xml_string(scene_mjcf(scene, self.config))
            except ValueError as exc:  # MuJoCo's compile errors name the element
                raise compile_error(scene, exc) from exc
            self._models[key] = (scene, model)  # keep the scene alive: its id stays unique
        return self._models[key][1]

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
                reset_distance: float = 0.1, reset_angle: float = 0.3 * np.pi
                ) -> RolloutResult:
        """W rollouts of ``steps`` steps; see :class:`RolloutResult` for the fields.

        vartheta (W, 3 + dof), translation (W, 3); scene_index (W,) int into ``scenes``
        (default: all worlds of ``scenes[0]``). All scenes must share one DoF form.
        """
        mj = _mujoco()
        scenes, vartheta, translation, idx, steps, lay = check_batch(
            scenes, vartheta, translation, steps, scene_index, reset_distance, reset_angle)
        n_world = len(vartheta)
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
        pending = [(np.arange(n_world), 0, state0)]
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

        obj_pos = states[..., q0 + lay.obj_qpos:q0 + lay.obj_qpos + 3]
        obj_quat = states[..., q0 + lay.obj_qpos + 3:q0 + lay.obj_qpos + 7]
        pre_pos, pre_quat = pre_step_pose(obj_pos, obj_quat, start_pos, start_quat, reset)
        contacts, force, torque = hand_wrench(sensors, pre_pos, pre_quat, com[:, None])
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
                             failed)


def contact_points(backend: MujocoBackend, scene: Scene, vartheta: np.ndarray,
                   translation: np.ndarray, steps: int, *, reset_distance: float = 0.1,
                   reset_angle: float = 0.3 * np.pi) -> list[dict]:
    """The individual hand-object contacts after a rollout of one sample (paper: the result's
    "contact point and contact force").

    Runs the sample for ``steps`` steps on ``backend`` (MuJoCo C), then one forward pass on the
    final state. Returns one dict per contact: ``link`` (the hand link's name), ``position``
    (3,) [m], ``normal`` (3,) (unit, pointing from the hand into the object) and ``force`` (3,)
    [N], the hand's force on the object, all in the scene frame, and ``depth`` [m] (positive
    when the surfaces interpenetrate).
    """
    mj = _mujoco()
    model = backend.model(scene)
    r = backend.rollout([scene], np.asarray(vartheta)[None], np.asarray(translation)[None],
                        steps, reset_distance=reset_distance, reset_angle=reset_angle)
    lay = layout(scene)
    ws = world_states(scene, np.asarray(vartheta)[None], np.asarray(translation)[None])
    data = mj.MjData(model)
    data.qpos[:] = ws.qpos[0]
    data.qpos[:lay.n_hinge] = r.hand_qpos[0]
    data.qpos[lay.obj_qpos:lay.obj_qpos + 3] = r.obj_pos[0, -1]
    data.qpos[lay.obj_qpos + 3:lay.obj_qpos + 7] = r.obj_quat[0, -1]
    data.ctrl[:] = ws.ctrl[0]
    data.mocap_pos[:] = ws.mocap_pos[0]
    data.mocap_quat[:] = ws.mocap_quat[0]
    mj.mj_forward(model, data)
    obj_body = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, "object")
    out = []
    wrench = np.zeros(6)
    for i in range(data.ncon):
        con = data.contact[i]
        g1, g2 = int(con.geom[0]), int(con.geom[1])
        hand_geom = g1 if model.geom_bodyid[g2] == obj_body else g2
        mj.mj_contactForce(model, data, i, wrench)
        frame = con.frame.reshape(3, 3)  # rows: normal (geom1 -> geom2), two tangents
        force = frame.T @ wrench[:3]  # on geom2, from geom1
        normal = frame[0].copy()
        if hand_geom == g2:  # the object is geom1: turn both towards the object
            force, normal = -force, -normal
        out.append(dict(link=mj.mj_id2name(model, mj.mjtObj.mjOBJ_BODY,
                                           int(model.geom_bodyid[hand_geom])),
                        position=con.pos.copy(), normal=normal, force=force,
                        depth=float(-con.dist)))
    return out
