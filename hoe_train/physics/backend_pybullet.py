"""PyBullet backend: the seed paper's engine (Bullet 3, paper Sec. 3.2) behind the same contract.

The scene of ``scene.py`` becomes two bodies in one DIRECT client:

- the hand, a Featherstone multibody with a fixed base (the palm, placed per world at the
  sampled root pose) and one revolute joint per hinge of ``tree.dof``; a link with several
  hinges is a chain of massless links at its joint frame, one hinge each, as MuJoCo composes
  the joints of one body. Each link collides with the convex hull of
  :func:`ellipsoid_hull_points` (Bullet has no ellipsoid; within 0.19 % of it along every ray)
  or of its ``link_vertices``; mass and inertia are its ellipsoid's;
- the object, a free body framed at its centre of mass and principal axes (Bullet's
  convention) with the scene's mass and inertia, colliding with its parts' convex hulls (an
  ellipsoid object: as a link). The hand collides with the object only.

Settings: timestep, gravity and ``iterations`` (solver iterations) as given; friction is the
object's (else the config's) coefficient, the hand's being 1 (Bullet multiplies them); no
spinning or rolling friction, so ``condim`` must be 3 (Bullet's spinning and rolling torques
are missing from ``getContactPoints``: the wrench would be wrong; a ValueError says so).
Friction is Bullet's implicit cone (PyBullet's default, as the paper ran it), whatever
``cone`` says: Bullet's pyramid mode zeroes the warm-start impulse it has already applied
(``btMultiBodyConstraintSolver``), so its reported contact forces no longer match the
object's momentum. Bullet has no counterpart of ``solref`` (rigid contacts with Baumgarte
correction), ``impratio`` and ``noslip_iterations`` (friction is a rigid velocity constraint),
``ls_iterations`` or ``integrator`` (semi-implicit Euler): these, and ``cone``, are
:attr:`PybulletBackend.ignored_settings` and change nothing. Restitution 0 (the paper's 1.0
ejected PD-held objects in a quarter of perturbed rollouts, physics.md; MuJoCo has none);
collision margins 0 (Bullet's default 1 mm inflates every hull); no damping, no sleeping.

The PD drive: each hinge gets the torque ``kp (target - q) - kv dq/dt`` from the state at the
start of the step (TORQUE_CONTROL), MuJoCo's position actuator. Bullet has no joint armature and
explicit PD on gram-weight links is unstable at 240 Hz (physics.md), so each hinge's
``armature`` is added to its link's inertia about the hinge axis: the same reflected inertia
(50 rad/s, damping ratio 0.25 at the defaults), also felt by ancestor hinges with parallel
axes. Bullet's POSITION_CONTROL motor is stable without it but is a velocity constraint capped
by a force, rigid below the cap: it has no stiffness kp, so it would not be the configured hand.

Each world starts from the state saved when the scene was built (``restoreState``: a world's
result does not depend on the worlds before it) with the palm, hinges and object reset to its
start; the bodies are rebuilt (``resetSimulation``) when the batch moves to another scene. Steps
run one at a time, so the reset rule of paper Sec. 3.2 is applied after each step (the object
back at rest in its start pose; Bullet keeps its contact warm start, MuJoCo's restart clears
it). Step t's wrench is read from ``getContactPoints`` after the step: Bullet finds the contacts
on the pre-step pose and reports that step's impulses / dt at the points on the object, so it
acts on the pre-step pose, as MuJoCo's; a contact point counts when it touches (distance <= 0)
or carries force. One world at a time on one thread (``threaded`` False); double precision,
bit-identical repeats. ``pybullet`` is imported on first use (``pip install -e .[hasson]``).
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch

from ..geometry.rotations import quaternion_to_matrix
from .backend import Backend
from .config import PhysicsConfig
from .mjcf import compile_error, quat_from_matrix, root_pose, scene_mjcf
from .rollout import (
    EXPLODED_SPEED,
    ContactRecord,
    RolloutResult,
    check_batch,
    recorded_worlds,
    strayed,
)
from .scene import Scene

__all__ = ["PybulletBackend", "ELLIPSOID_POINTS", "ellipsoid_hull_points", "contact_wrench"]

_FAR = 1e3  # [m]: out of reach of every hand (a scene spans at most 2 m)
ELLIPSOID_POINTS = 1000  # points whose hull stands in for an ellipsoid (within 0.19 % of it)


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2: pybullet prints its build time there on import."""
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _pybullet():
    """The pybullet module (imported quietly)."""
    import sys

    if sys.modules.get("pybullet") is not None:
        return sys.modules["pybullet"]
    try:
        with _quiet_stderr():
            import pybullet
    except ImportError as exc:
        raise ImportError(f"the 'pybullet' physics backend needs pybullet ({exc}): pip install "
                          "-e .[hasson]") from exc
    return pybullet


def _xyzw(q_wxyz) -> list[float]:
    q = np.asarray(q_wxyz, dtype=np.float64)
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


class _Built:
    """One scene's bodies in the client: ids, joint indices per hinge, the object's frame."""

    def __init__(self, scene, hand, obj, joints, state, rot_p, com, links=None):
        self.scene = scene
        self.links = links or {}  # pybullet link index of the hand (-1: base) -> tree link
        self.hand = hand
        self.obj = obj
        self.joints = joints  # (n,) pybullet joint index of each hinge, hinges() order
        self.state = state  # saveState id right after building
        self.rot_p = rot_p  # (3, 3) principal axes of the object in its local frame
        self.com = com  # (3,) centre of mass in the object's local frame


class PybulletBackend(Backend):
    """Rollouts of scenes in PyBullet (DIRECT, one client per backend), one world after another
    on one CPU thread; float64, bit-identical repeats (see the module docstring for how the
    scene and the settings map onto Bullet).

    ``rollout(scenes, vartheta, translation, steps, ...)`` simulates world w of scene
    ``scenes[scene_index[w]]`` from the sampled pose vartheta[w] (3 + dof,) [rad] and root
    translation translation[w] (3,) [m], with the fields and reset rule of
    :class:`~hoe_train.physics.rollout.RolloutResult`.
    """

    name = "pybullet"
    device = "cpu"
    # PhysicsConfig fields Bullet has no counterpart for: they do not change its results.
    ignored_settings: ClassVar[tuple[str, ...]] = (
        "cone", "impratio", "noslip_iterations", "solref", "ls_iterations", "integrator")

    def __init__(self, config: PhysicsConfig | None = None):
        self.config = config or PhysicsConfig()
        if self.config.condim != 3:
            raise ValueError(f"PhysicsConfig.condim={self.config.condim}: the 'pybullet' backend "
                             "simulates sliding friction only (condim 3); Bullet does not report "
                             "its spinning and rolling friction torques")
        self._pb = _pybullet()
        self._client = self._pb.connect(self._pb.DIRECT)
        self._built: _Built | None = None

    @property
    def deterministic(self) -> bool:
        return True

    def close(self) -> None:
        if self._client is not None:
            with contextlib.suppress(Exception):  # already gone (interpreter shutdown)
                self._pb.disconnect(physicsClientId=self._client)
            self._client = None
            self._built = None

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    # -- building ---------------------------------------------------------------------------

    def _call(self, fn, *args, **kwargs):
        return fn(*args, physicsClientId=self._client, **kwargs)

    def _build(self, scene: Scene) -> _Built:
        """``scene``'s bodies in a freshly reset client (the previous scene's are removed)."""
        if self._client is None:
            raise RuntimeError("PybulletBackend: used after close()")
        if self._built is not None and self._built.scene is scene:
            return self._built
        import mujoco

        try:  # the one check of the scene's meshes: a mesh MuJoCo cannot hull is refused here
            mujoco.MjModel.from_xml_string(scene_mjcf(scene, self.config))
        except ValueError as exc:
            raise compile_error(scene, exc) from exc
        pb, cfg, call = self._pb, self.config, self._call
        self._built = None
        call(pb.resetSimulation)
        call(pb.setPhysicsEngineParameter, fixedTimeStep=cfg.timestep, numSubSteps=0,
             numSolverIterations=cfg.iterations, enableConeFriction=1,
             deterministicOverlappingPairs=1)
        call(pb.setGravity, *map(float, cfg.gravity))
        friction = scene.obj.friction if scene.obj.friction is not None else cfg.friction

        hand, joints, links = self._hand(scene)
        obj, rot_p = self._object(scene)
        # Bullet combines sliding friction as mu_a mu_b and spinning (rolling) friction as
        # s_a mu_b + s_b mu_a: the hand's 1 and 0 leave the object's mu and no torsion.
        for body, mu in ((hand, 1.0), (obj, friction)):
            # Body-wide settings in a call of their own: PyBullet applies them to the base
            # and sends every other setting of the same call there too.
            call(pb.changeDynamics, body, -1, linearDamping=0.0, angularDamping=0.0,
                 activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING)
            for link in range(-1, call(pb.getNumJoints, body)):
                call(pb.changeDynamics, body, link, lateralFriction=mu, spinningFriction=0.0,
                     rollingFriction=0.0, restitution=0.0)
                if link >= 0:
                    call(pb.changeDynamics, body, link, jointDamping=0.0)
        # Joints free (Bullet enables a velocity motor on each by default): torques drive them.
        call(pb.setJointMotorControlArray, hand, joints, pb.VELOCITY_CONTROL,
             forces=[0.0] * len(joints))
        state = call(pb.saveState)
        self._built = _Built(scene, hand, obj, joints, state, rot_p, scene.obj.com.copy(), links)
        return self._built

    def _hull(self, *parts: np.ndarray) -> int:
        """A collision shape of the convex hulls of ``parts`` ((V_i, 3) [m] each), margin 0.

        PyBullet sets a margin only on a body's base (``changeDynamics(collisionMargin=...)``
        ignores the link index), and a link's collider wraps its shape in a compound; so the
        shape is first made the base of a static holder body that collides with nothing, whose
        margin (the shape's own, shared with the link) is set to 0 there."""
        pb, call = self._pb, self._call
        verts = [np.asarray(p, dtype=np.float64).tolist() for p in parts]
        if len(verts) == 1:
            shape = call(pb.createCollisionShape, pb.GEOM_MESH, vertices=verts[0])
        else:
            shape = call(pb.createCollisionShapeArray, shapeTypes=[pb.GEOM_MESH] * len(verts),
                         vertices=verts)
        holder = call(pb.createMultiBody, baseMass=0.0, baseCollisionShapeIndex=shape)
        call(pb.setCollisionFilterGroupMask, holder, -1, 0, 0)
        call(pb.changeDynamics, holder, -1, collisionMargin=0.0)
        return shape

    def _hand(self, scene: Scene) -> tuple[int, list[int], dict[int, int]]:
        pb, cfg, call = self._pb, self.config, self._call
        tree = scene.tree
        shapes = [self._hull(scene.link_vertices[k] if scene.link_vertices is not None
                             else ellipsoid_hull_points(tree.links[k].radii,
                                                        tree.links[k].ellipsoid_offset))
                  for k in range(len(tree.links))]
        masses, cols, pos, orn, ipos, parents, types, axes, inertia = ([] for _ in range(9))
        index = {}  # tree link -> pybullet link index (-1: the base)
        hinge_link = []
        for k, link in enumerate(tree.links):
            if link.parent < 0:
                index[k] = -1
                continue
            parent = index[link.parent]
            chain = link.hinges or (None,)
            for j, h in enumerate(chain):
                last = j == len(chain) - 1
                masses.append(link.mass if last else 0.0)
                cols.append(shapes[k] if last else -1)
                pos.append(link.joint_xyz.tolist() if j == 0 else [0.0, 0.0, 0.0])
                orn.append(_xyzw(quat_from_matrix(link.joint_rotation)) if j == 0
                           else [0.0, 0.0, 0.0, 1.0])
                ipos.append(link.ellipsoid_offset.tolist() if last else [0.0, 0.0, 0.0])
                parents.append(parent + 1)  # pybullet: 0 is the base, i + 1 is link i
                diag = np.array(link.inertia if last else np.zeros(3), dtype=np.float64)
                if h is None:
                    types.append(pb.JOINT_FIXED)
                    axes.append([0.0, 0.0, 1.0])
                else:
                    types.append(pb.JOINT_REVOLUTE)
                    axes.append(np.eye(3)[h.axis].tolist())
                    diag[h.axis] += cfg.armature  # the hinge's reflected inertia
                    hinge_link.append((len(masses) - 1, h))
                inertia.append(diag)
                parent = len(masses) - 1
            index[k] = parent
        pal, paq = root_pose(scene, scene.vartheta[None], scene.translation[None])
        hand = call(pb.createMultiBody, baseMass=0.0, baseCollisionShapeIndex=shapes[0],
                    basePosition=pal[0].tolist(), baseOrientation=_xyzw(paq[0]),
                    linkMasses=masses, linkCollisionShapeIndices=cols,
                    linkVisualShapeIndices=[-1] * len(masses), linkPositions=pos,
                    linkOrientations=orn, linkInertialFramePositions=ipos,
                    linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * len(masses),
                    linkParentIndices=parents, linkJointTypes=types, linkJointAxis=axes)
        for i, diag in enumerate(inertia):
            call(pb.changeDynamics, hand, i, localInertiaDiagonal=diag.tolist())
        for i, h in hinge_link:
            call(pb.changeDynamics, hand, i, jointLowerLimit=h.lower, jointUpperLimit=h.upper)
        return hand, [i for i, _ in hinge_link], {i: k for k, i in index.items()}

    def _object(self, scene: Scene) -> tuple[int, np.ndarray]:
        pb, call, obj = self._pb, self._call, scene.obj
        moments, rot_p = np.linalg.eigh(obj.inertia)
        if np.linalg.det(rot_p) < 0:
            rot_p[:, 2] = -rot_p[:, 2]
        parts = obj.parts or (ellipsoid_hull_points(obj.radii),)
        local = [(np.asarray(p, dtype=np.float64) - obj.com) @ rot_p for p in parts]
        shape = self._hull(*local)
        body = call(pb.createMultiBody, baseMass=float(obj.mass), baseCollisionShapeIndex=shape)
        call(pb.changeDynamics, body, -1, localInertiaDiagonal=moments.tolist())
        return body, rot_p

    # -- rolling out ------------------------------------------------------------------------

    def rollout(self, scenes: Sequence[Scene], vartheta: np.ndarray, translation: np.ndarray,
                steps: int, *, scene_index: np.ndarray | None = None,
                reset_distance: float = 0.1, reset_angle: float = 0.3 * np.pi,
                record_contacts: Sequence[int] | bool = False) -> RolloutResult:
        """W rollouts of ``steps`` steps; see :class:`RolloutResult` for the fields.

        vartheta (W, 3 + dof), translation (W, 3); scene_index (W,) int into ``scenes``
        (default: all worlds of ``scenes[0]``). All scenes must share one DoF form.
        record_contacts: the worlds whose every contact to record (True: all), as
        :class:`~hoe_train.physics.rollout.ContactRecord` rows; Bullet's contact point is the
        one on the object's surface (where it applies the impulses, and the torque is taken),
        and its part the object part whose hull surface is nearest that point (Bullet names
        no child shape of a compound).
        """
        scenes, vartheta, translation, idx, steps, lay = check_batch(
            scenes, vartheta, translation, steps, scene_index, reset_distance, reset_angle)
        recorded = recorded_worlds(record_contacts, len(vartheta))
        pieces = []
        w_, n = len(vartheta), lay.n_hinge
        contacts = np.zeros((w_, steps), dtype=np.int64)
        depth = np.zeros((w_, steps))
        force = np.zeros((w_, steps, 3))
        torque = np.zeros((w_, steps, 3))
        com_pos = np.zeros((w_, steps, 3))  # Bullet's frame: centre of mass, principal axes
        com_quat = np.zeros((w_, steps, 4))  # x y z w
        reset = np.zeros((w_, steps), dtype=bool)
        hand_qpos = np.zeros((w_, n))
        failed = np.zeros(w_, dtype=bool)
        rot_p = np.zeros((w_, 3, 3))
        com = np.zeros((w_, 3))
        for s, scene in enumerate(scenes):
            rows = np.flatnonzero(idx == s)
            if len(rows) == 0:
                continue
            built = self._build(scene)
            rot_p[rows], com[rows] = built.rot_p, built.com
            pal, paq = root_pose(scene, vartheta[rows], translation[rows])
            for r, w in enumerate(rows):
                keep = [] if recorded is not None and w in recorded else None
                out = self._world(built, pal[r], paq[r], vartheta[w, 3:], steps,
                                  reset_distance, reset_angle, keep)
                (contacts[w], force[w], torque[w], com_pos[w], com_quat[w], reset[w],
                 hand_qpos[w], failed[w], depth[w]) = out
                if keep is not None:
                    pieces.append(_records(built, keep, w))
        # Back to the object's own frame: R_o = R_b R_p^T, p_o = p_b - R_o com.
        rot_b = quaternion_to_matrix(torch.as_tensor(com_quat[..., [3, 0, 1, 2]])).numpy()
        rot_o = rot_b @ np.swapaxes(rot_p, -1, -2)[:, None]
        obj_pos = com_pos - np.einsum("wtij,wj->wti", rot_o, com)
        obj_quat = quat_from_matrix(rot_o)
        failed |= ~(np.isfinite(obj_pos).all((1, 2)) & np.isfinite(obj_quat).all((1, 2)))
        records = None
        if recorded is not None:
            records = ContactRecord.concat(pieces)
            records = records.take(np.argsort(records.world, kind="stable"))
        return RolloutResult(contacts, force, torque, obj_pos, obj_quat, reset, hand_qpos,
                             failed, depth, records)

    def _start(self, built: _Built, palm_pos, palm_quat, target) -> tuple[np.ndarray, list]:
        """Put the client in one world's start state: the saved state, the palm at palm_pos
        (3,) [m] and palm_quat (4,) w x y z, the hinges at rest at ``target`` (n,) [rad], the
        object at rest in its start pose. Returns that pose in Bullet's frame: the centre of
        mass (3,) and the quaternion x y z w."""
        pb, call, scene = self._pb, self._call, built.scene
        # restoreState does not drop the contact manifolds of the world before (their warm
        # start would leak into this one): take the object out of reach and let the collision
        # pass release them first.
        call(pb.resetBasePositionAndOrientation, built.obj, [_FAR, _FAR, _FAR], [0, 0, 0, 1])
        call(pb.performCollisionDetection)
        call(pb.restoreState, built.state)
        call(pb.resetBasePositionAndOrientation, built.hand, np.asarray(palm_pos).tolist(),
             _xyzw(palm_quat))
        for j, q in zip(built.joints, target, strict=True):
            call(pb.resetJointState, built.hand, j, float(q), 0.0)
        start_c = scene.obj.position + scene.obj.rotation @ built.com
        start_q = _xyzw(quat_from_matrix(scene.obj.rotation @ built.rot_p))
        call(pb.resetBasePositionAndOrientation, built.obj, start_c.tolist(), start_q)
        call(pb.resetBaseVelocity, built.obj, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        return start_c, start_q

    def _world(self, built: _Built, palm_pos, palm_quat, target, steps, reset_distance,
               reset_angle, keep: list | None = None):
        """One rollout of ``steps`` steps: per-step contacts (T,), force and torque (T, 3),
        the object's Bullet frame (T, 3) and (T, 4) x y z w, reset (T,), the final hinges
        (n,), failed, and the deepest interpenetration (T,) [m] of each step's contact points.
        ``keep``: a list that gets (step, contact points, the object's Bullet
        pose after the step) of every step."""
        pb, cfg, call = self._pb, self.config, self._call
        hand, obj, joints = built.hand, built.obj, built.joints
        start_c, start_q = self._start(built, palm_pos, palm_quat, target)
        start_o = built.scene.obj.position
        # The object frame's origin in Bullet's frame: p_o = p_b - R_b c.
        c_local = -(built.rot_p.T @ built.com)

        kp, kv = cfg.kp, cfg.kv
        tgt = np.asarray(target)
        contacts = np.zeros(steps, dtype=np.int64)
        depth = np.zeros(steps)
        force = np.zeros((steps, 3))
        torque = np.zeros((steps, 3))
        pos = np.full((steps, 3), np.nan)
        quat = np.full((steps, 4), np.nan)
        reset = np.zeros(steps, dtype=bool)
        failed = False
        pre = start_c
        q0 = np.array([start_q[3], *start_q[:3]])
        for t in range(steps):
            js = call(pb.getJointStates, hand, joints)
            q = np.array([x[0] for x in js])
            dq = np.array([x[1] for x in js])
            call(pb.setJointMotorControlArray, hand, joints, pb.TORQUE_CONTROL,
                 forces=(kp * (tgt - q) - kv * dq).tolist())
            if keep is not None:  # the pre-step pose, that the step's contacts were found at
                before = call(pb.getBasePositionAndOrientation, obj)
            call(pb.stepSimulation)
            points = call(pb.getContactPoints, bodyA=obj, bodyB=hand)
            contacts[t], force[t], torque[t] = contact_wrench(points, pre)
            if points:  # contactDistance: negative inside
                depth[t] = max(0.0, -min(p[8] for p in points))
            p_b, q_b = call(pb.getBasePositionAndOrientation, obj)
            if keep is not None:
                keep.append((t, points, np.asarray(before[0]), np.asarray(before[1])))
            lin, _ = call(pb.getBaseVelocity, obj)
            p_b = np.asarray(p_b)
            pos[t], quat[t] = p_b, q_b
            speed = float(np.linalg.norm(lin))
            if not (np.isfinite(p_b).all() and np.isfinite(q_b).all() and speed <= EXPLODED_SPEED):
                failed = True
                break
            rot = np.asarray(call(pb.getMatrixFromQuaternion, q_b)).reshape(3, 3)
            p_o = p_b + rot @ c_local
            qw = np.array([q_b[3], *q_b[:3]])
            if strayed(p_o, qw, start_o, q0, reset_distance, reset_angle):
                reset[t] = True
                call(pb.resetBasePositionAndOrientation, obj, start_c.tolist(), start_q)
                call(pb.resetBaseVelocity, obj, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
                pre = start_c
            else:
                pre = p_b
        js = call(pb.getJointStates, hand, joints)
        hand_qpos = np.array([x[0] for x in js])
        return contacts, force, torque, pos, quat, reset, hand_qpos, failed, depth


def contact_wrench(points: Sequence[tuple], centre: np.ndarray
                   ) -> tuple[int, np.ndarray, np.ndarray]:
    """(m, f (3,) [N], tau (3,) [N m]) on body A of ``points`` (``getContactPoints(bodyA, ...)``
    rows, after a step): the contacts that touch (distance <= 0) or carry force, and the
    resultant force and torque about ``centre`` (3,) [m] (:func:`contact_forces`)."""
    touching, point, f, _, _ = contact_forces(points)
    if not touching.any():
        return 0, np.zeros(3), np.zeros(3)
    return int(touching.sum()), f[touching].sum(0), np.cross(point[touching] - centre,
                                                            f[touching]).sum(0)


def contact_forces(points: Sequence[tuple]):
    """Per row of ``points`` (``getContactPoints(bodyA, ...)``, after a step): touching (K,)
    bool (distance <= 0 or carrying force), the point on A (K, 3) [m], the force on A (K, 3)
    [N], the normal on B (K, 3) (from B into A) and the distance (K,) [m].

    The normal force acts along the normal on B (from B to A). The friction impulses act along
    d1, d2 on the manifold's first body, and getContactPoints swaps bodies and normal, not d1
    and d2, when A is the second; Bullet makes d2 = n x d1 with the manifold's normal n, so the
    sign of (normal x d1) . d2 says which body the reported friction pushes. Forces act at the
    points on A, where Bullet applies the impulses."""
    if not points:
        z = np.zeros((0, 3))
        return np.zeros(0, bool), z, z, z, np.zeros(0)
    a = np.array([(*p[5], *p[7], p[8], p[9], p[10], *p[11], p[12], *p[13]) for p in points])
    point, normal, dist, fn = a[:, 0:3], a[:, 3:6], a[:, 6], a[:, 7:8]
    f1, d1, f2, d2 = a[:, 8:9], a[:, 9:12], a[:, 12:13], a[:, 13:16]
    side = np.sign(np.einsum("ij,ij->i", np.cross(normal, d1), d2))[:, None]
    f = fn * normal + side * (f1 * d1 + f2 * d2)
    return (dist <= 0.0) | (fn[:, 0] > 0.0), point, f, normal, dist


def _records(built: _Built, keep: list, world: int) -> ContactRecord:
    """The :class:`ContactRecord` rows of one world from ``_world``'s ``keep`` list."""
    scene = built.scene
    parts = scene.obj.parts or ()
    from scipy.spatial import ConvexHull

    hulls = [ConvexHull(np.asarray(p, dtype=np.float64)).equations for p in parts]
    out = []
    for t, points, p_b, q_b in keep:
        touching, point, f, normal, dist = contact_forces(points)
        if not touching.any():
            continue
        rows = [p for p, k in zip(points, touching, strict=True) if k]
        link = np.array([built.links[int(p[4])] for p in rows], dtype=np.int64)
        part = np.zeros(len(rows), np.int64)
        if len(hulls) > 1:  # the part whose hull surface is nearest the point, object frame
            rot = quaternion_to_matrix(torch.as_tensor(q_b[[3, 0, 1, 2]])).numpy()
            rot_o = rot @ built.rot_p.T
            p_o = p_b - rot_o @ built.com
            local = (point[touching] - p_o) @ rot_o
            gap = np.stack([np.abs((local @ e[:, :3].T + e[:, 3]).max(1)) for e in hulls], 1)
            part = gap.argmin(1).astype(np.int64)
        n = len(rows)
        out.append(ContactRecord(np.full(n, world, np.int64), np.full(n, t, np.int64), link,
                                 part, point[touching], normal[touching], f[touching],
                                 dist[touching]))
    return ContactRecord.concat(out)


@functools.lru_cache(maxsize=1)
def _sphere_points() -> np.ndarray:
    """(ELLIPSOID_POINTS, 3) points whose convex hull straddles the unit sphere: Fibonacci
    directions (``sphere_directions``) pushed out by half the hull's deepest sag s, 2 / (2 - s),
    so that along every ray the hull lies within s / (2 - s) (0.19 % for 1000 points) of the
    sphere; scaled by an ellipsoid's radii, of the ellipsoid (a linear map keeps the ratio)."""
    from scipy.spatial import ConvexHull

    from ..geometry.sphere import sphere_directions

    d = sphere_directions(ELLIPSOID_POINTS, dtype=torch.float64).numpy()
    sag = 1.0 + float(ConvexHull(d).equations[:, 3].max())  # facet planes: n . x + c = 0
    out = d * (2.0 / (2.0 - sag))
    out.setflags(write=False)
    return out


def ellipsoid_hull_points(radii: np.ndarray, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(ELLIPSOID_POINTS, 3) [m]: the points whose hull stands in for the ellipsoid of semi-axes
    ``radii`` (3,) [m] along the local axes, centred at ``centre`` (3,) [m]."""
    return np.asarray(centre, dtype=np.float64) + np.asarray(radii) * _sphere_points()
