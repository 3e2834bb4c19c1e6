"""What a physics backend returns for a batch of rollouts, and the pieces every backend shares.

Conventions (both backends): step t runs MuJoCo's forward pass on the state at the start of the
step (contacts, forces, the contact sensor) and then integrates. So the wrench of step t acts on
the pre-step pose, and the recorded object pose of step t is the post-step one, *before* the
reset rule of paper Sec. 3.2 looks at it: if that pose strays beyond the reset distance or
angle, the object is put back at rest in its start pose and ``reset[w, t]`` is set; step t + 1
then starts from the start pose.

Per-contact data (``rollout(..., record_contacts=...)``, :class:`ContactRecord`) follows the
same rule: step t's contacts are those of its forward pass, on the pre-step pose, so they sum
to step t's wrench. For a user analysing a grasp:

    r = backend.rollout([scene], scene.vartheta[None], np.zeros((1, 3)), 120,
                        record_contacts=True)
    for c in contact_table(r.contact_records, step=119):  # the last step's contacts
        print(c["link"], c["part"], c["position"], c["force"], c["distance"])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from ..geometry.rotations import quaternion_to_matrix
from ..hand.topology import LINK_NAMES
from .mjcf import SENSOR_DIM, Layout, layout
from .scene import Scene

__all__ = ["RolloutResult", "ContactRecord", "RolloutBatch", "check_batch", "recorded_worlds",
           "contact_table", "sample_contacts", "contact_points", "hand_wrench", "hand_depth",
           "pre_step_pose", "quat_angle", "strayed", "held", "EXPLODED_SPEED",
           "HELD_DISPLACEMENT"]

# A rollout whose object moves faster than this [m/s], or whose state turns non-finite, failed:
# nothing in a hand-held scene moves at 30 m/s (a dropped object reaches 5 m/s in 0.5 s).
EXPLODED_SPEED = 30.0
# A held object ends within this distance [m] of its start (and was never reset, and is still
# touched): a grasp that lets the object slide 2 cm in half a second does not hold it.
HELD_DISPLACEMENT = 0.02


class ContactRecord(NamedTuple):
    """The hand-object contacts of the recorded worlds of a rollout: one row per contact per
    step (numpy, scene frame, SI units), sorted by world, then step, then the engine's contact
    order; K rows.

    world (K,) int: the world (its row in the rollout's batch). step (K,) int: the step t whose
    forward pass found the contact, on the pre-step pose (the module's convention), so the rows
    of (w, t) number ``contacts[w, t]`` and their forces sum to ``force[w, t]``. link (K,) int:
    the hand link, 0-15 in MANO order (``hand.topology.LINK_NAMES``). part (K,) int: the
    object's convex part (``Scene.obj.parts``; 0 for an ellipsoid object). position (K, 3) [m]:
    the contact point (MuJoCo's: midway between the two surfaces). normal (K, 3): unit, from
    the hand into the object. force (K, 3) [N]: the hand's force on the object, normal plus
    friction (force . normal >= 0: the hand only pushes). distance (K,) [m]: the surfaces'
    signed distance, negative where they interpenetrate.
    """

    world: np.ndarray
    step: np.ndarray
    link: np.ndarray
    part: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    force: np.ndarray
    distance: np.ndarray

    @classmethod
    def concat(cls, records: Sequence[ContactRecord]) -> ContactRecord:
        """The rows of ``records`` (possibly none) in one record, in the given order."""
        records = [r for r in records if r is not None]
        ints = (np.zeros(0, np.int64),) * 4
        floats = (np.zeros((0, 3)),) * 3 + (np.zeros(0),)
        if not records:
            return cls(*ints, *floats)
        return cls(*(np.concatenate([np.asarray(r[i]) for r in records]).astype(e.dtype)
                     for i, e in enumerate(ints + floats)))

    def take(self, rows) -> ContactRecord:
        """The rows ``rows`` (an index array or a (K,) mask)."""
        return ContactRecord(*(f[rows] for f in self))

    def of_worlds(self, worlds) -> ContactRecord:
        """The rows of the worlds ``worlds`` (old indices, in their new order, repeats allowed),
        world renumbered to the position in ``worlds``: what ``RolloutResult[index]`` keeps."""
        worlds = np.atleast_1d(np.asarray(worlds, dtype=np.int64))
        order = np.argsort(self.world, kind="stable")
        w = self.world[order]
        lo, hi = np.searchsorted(w, worlds, "left"), np.searchsorted(w, worlds, "right")
        rows = order[np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)]
                                    or [np.zeros(0, np.int64)])]
        out = self.take(rows)
        return out._replace(world=np.repeat(np.arange(len(worlds), dtype=np.int64), hi - lo))


class RolloutResult(NamedTuple):
    """W rollouts of T steps (numpy, scene frame: camera axes, palm at the origin, SI units).

    contacts (W, T) int: hand-object contact points m(t). depth (W, T) [m]: the deepest
    hand-object interpenetration of each step's collision pass (0 without one; step 0's is the
    start state's). force (W, T, 3) [N] and torque
    (W, T, 3) [N m]: the resultant wrench of the hand's contacts on the object, the torque about
    the object's centre of mass. obj_pos (W, T, 3) [m] and obj_quat (W, T, 4) (w x y z): the
    object's frame after each step (before any reset). reset (W, T) bool. hand_qpos (W, n)
    [rad]: the hinges after the last step. failed (W,) bool: the state turned non-finite or the
    object exceeded :data:`EXPLODED_SPEED`; such a rollout's other fields are meaningless.
    contact_records: the :class:`ContactRecord` of the worlds ``rollout(record_contacts=...)``
    named, or None where none were asked for.
    """

    contacts: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    obj_pos: np.ndarray
    obj_quat: np.ndarray
    reset: np.ndarray
    hand_qpos: np.ndarray
    failed: np.ndarray
    depth: np.ndarray
    contact_records: ContactRecord | None = None

    def __getitem__(self, index):  # rows of every field: result[mask] or result[a:b]
        if isinstance(index, int) and not isinstance(index, bool):
            return tuple.__getitem__(self, index)
        *arrays, records = tuple(self)
        if records is not None:
            records = records.of_worlds(np.arange(len(self.failed))[index])
        return RolloutResult(*(f[index] for f in arrays), records)


def recorded_worlds(record_contacts, n_world: int) -> np.ndarray | None:
    """A backend's ``record_contacts`` argument -> the sorted distinct world indices (m,) int to
    record (True: all ``n_world``), or None for False; raises ValueError naming it."""
    if isinstance(record_contacts, (bool, np.bool_)):
        return np.arange(n_world, dtype=np.int64) if record_contacts else None
    try:
        worlds = np.asarray(record_contacts)
    except (TypeError, ValueError):
        worlds = np.zeros(0, dtype=object)
    good = worlds.ndim == 1 and (len(worlds) == 0 or (
        np.issubdtype(worlds.dtype, np.integer) and worlds.min() >= 0
        and worlds.max() < n_world))
    if not good:
        raise ValueError(f"record_contacts must be True, False or a sequence of world indices "
                         f"in [0, {n_world}), got {record_contacts!r}")
    return np.unique(worlds.astype(np.int64))


def contact_table(records: ContactRecord, *, world: int | None = None,
                  step: int | None = None) -> list[dict]:
    """The rows of ``records`` (of one ``world`` and / or ``step`` where given) as dicts, in
    order: ``world``, ``step``, ``link`` (the hand link's name, MANO order), ``part``,
    ``position`` (3,) [m], ``normal`` (3,) (hand into object), ``force`` (3,) [N] (the hand's on
    the object) and ``distance`` [m] (negative: interpenetrating); see :class:`ContactRecord`.
    """
    keep = np.ones(len(records.world), dtype=bool)
    if world is not None:
        keep &= records.world == world
    if step is not None:
        keep &= records.step == step
    r = records.take(keep)
    return [dict(world=int(r.world[i]), step=int(r.step[i]), link=LINK_NAMES[int(r.link[i])],
                 part=int(r.part[i]), position=r.position[i], normal=r.normal[i],
                 force=r.force[i], distance=float(r.distance[i]))
            for i in range(len(r.world))]


def sample_contacts(backend, scene: Scene, vartheta: np.ndarray, translation: np.ndarray,
                    steps: int, *, reset_distance: float = 0.1,
                    reset_angle: float = 0.3 * np.pi) -> tuple[list[dict], ContactRecord]:
    """One sample's rollout with its contacts recorded: ``backend`` (a
    :class:`~hoe_train.physics.backend.Backend`) runs ``scene`` from vartheta (3 + dof,) [rad]
    and translation (3,) [m] for ``steps`` steps. Returns (the last step's contacts, as many as
    the rollout's ``contacts[0, -1]``: :func:`contact_table`'s dicts without ``world`` and
    ``step``; the :class:`ContactRecord` of every step, world 0)."""
    r = backend.rollout([scene], np.asarray(vartheta)[None], np.asarray(translation)[None],
                        steps, reset_distance=reset_distance, reset_angle=reset_angle,
                        record_contacts=True)
    rows = contact_table(r.contact_records, step=steps - 1)
    for row in rows:
        del row["world"], row["step"]
    return rows, r.contact_records


def contact_points(backend, scene: Scene, vartheta: np.ndarray, translation: np.ndarray,
                   steps: int, *, reset_distance: float = 0.1, reset_angle: float = 0.3 * np.pi
                   ) -> list[dict]:
    """The hand-object contacts of one sample's rollout at its last step (paper: the result's
    "contact point and contact force"): the first item of :func:`sample_contacts`."""
    return sample_contacts(backend, scene, vartheta, translation, steps,
                           reset_distance=reset_distance, reset_angle=reset_angle)[0]


def quat_angle(q: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] of q0^-1 q for unit quaternions (..., 4) w x y z, in [0, pi]."""
    dot = np.abs((np.asarray(q) * np.asarray(q0)).sum(-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def strayed(pos: np.ndarray, quat: np.ndarray, pos0: np.ndarray, quat0: np.ndarray,
            distance: float, angle: float) -> np.ndarray:
    """The paper's reset rule: ||p - p0|| > distance [m] or angle(q0^-1 q) > angle [rad]."""
    return (np.linalg.norm(pos - pos0, axis=-1) > distance) | (quat_angle(quat, quat0) > angle)


def held(result: RolloutResult, start_pos: np.ndarray,
         max_displacement: float = HELD_DISPLACEMENT) -> np.ndarray:
    """The held-or-dropped verdict (W,) bool of W rollouts: not failed, never reset, in contact
    at the last step, and the object's final position within ``max_displacement`` [m] of
    ``start_pos`` ((W, 3) or (3,), scene frame)."""
    disp = np.linalg.norm(result.obj_pos[:, -1] - start_pos, axis=-1)
    return (~result.failed & ~result.reset.any(1) & (result.contacts[:, -1] > 0)
            & (disp < max_displacement))


def hand_wrench(sensordata: np.ndarray, pre_pos: np.ndarray, pre_quat: np.ndarray,
                com_local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact sensor rows -> (m, f, tau) of the hand on the object.

    sensordata (..., SENSOR_DIM): [found, F, tau_P, P, ...] of MuJoCo's netforce contact sensor
    with body1 the object; F and tau_P are the wrench on the hand (body 2), so the object
    receives their negatives. pre_pos (..., 3), pre_quat (..., 4): the object's frame at the
    start of the step; com_local (..., 3) [m] (broadcast against them): the centre of mass in
    the object frame.
    Returns m (...) int, f (..., 3) [N], tau (..., 3) [N m] about the centre of mass:
    tau = -(tau_P + (P - com) x F).
    """
    if sensordata.shape[-1] != SENSOR_DIM:
        raise ValueError(f"sensordata must end in {SENSOR_DIM} values, got {sensordata.shape}")
    found = np.rint(sensordata[..., 0]).astype(np.int64)
    force, tau_p, point = sensordata[..., 1:4], sensordata[..., 4:7], sensordata[..., 7:10]
    rot = quaternion_to_matrix(torch.as_tensor(pre_quat, dtype=torch.float64)).numpy()
    com_local = np.asarray(com_local, dtype=np.float64)
    com = pre_pos + np.einsum("...ij,...j->...i", rot, com_local)
    # No contact: the sensor writes zeros (P = 0); the arm is then irrelevant (F = 0).
    torque = -(tau_p + np.cross(point - com, force))
    return found, -force, torque


def hand_depth(sensordata: np.ndarray) -> np.ndarray:
    """Contact sensor rows (..., SENSOR_DIM) -> the deepest hand-object interpenetration (...)
    [m]: minus the ``hand_depth`` sensor's distance, 0 where there is no contact or none
    penetrates."""
    if sensordata.shape[-1] != SENSOR_DIM:
        raise ValueError(f"sensordata must end in {SENSOR_DIM} values, got {sensordata.shape}")
    return np.maximum(-sensordata[..., 10], 0.0)


def pre_step_pose(obj_pos: np.ndarray, obj_quat: np.ndarray, start_pos: np.ndarray,
                  start_quat: np.ndarray, reset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The object pose each step started from: the previous step's recorded pose, or the start
    pose at t = 0 and right after a reset. obj_pos (W, T, 3), obj_quat (W, T, 4), start_pos
    (W, 3), start_quat (W, 4), reset (W, T) -> (W, T, 3), (W, T, 4)."""
    pre_pos = np.concatenate((start_pos[:, None], obj_pos[:, :-1]), 1)
    pre_quat = np.concatenate((start_quat[:, None], obj_quat[:, :-1]), 1)
    after = np.concatenate((np.zeros((len(reset), 1), bool), reset[:, :-1]), 1)
    pre_pos[after] = np.broadcast_to(start_pos[:, None], pre_pos.shape)[after]
    pre_quat[after] = np.broadcast_to(start_quat[:, None], pre_quat.shape)[after]
    return pre_pos, pre_quat


class RolloutBatch(NamedTuple):
    """A backend's checked arguments: scenes, vartheta (W, 3 + dof) and translation (W, 3)
    float64, scene_index (W,) int64, steps, and the shared model layout."""

    scenes: list
    vartheta: np.ndarray
    translation: np.ndarray
    scene_index: np.ndarray
    steps: int
    layout: Layout


def check_batch(scenes: Sequence[Scene], vartheta, translation, steps, scene_index,
                reset_distance, reset_angle) -> RolloutBatch:
    """Validate a backend's ``rollout`` arguments (every backend takes the same); raises
    ValueError naming the argument and what was expected."""
    scenes = list(scenes)
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise ValueError("scenes must be a non-empty sequence of Scene")
    if len({s.dof for s in scenes}) > 1:
        raise ValueError("rollout: all scenes of one batch must share one DoF form, got "
                         f"{sorted({s.dof for s in scenes})}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    for key, v in (("reset_distance", reset_distance), ("reset_angle", reset_angle)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{key} must be a positive finite number, got {v!r}")
    lay = layout(scenes[0])
    vartheta = np.asarray(vartheta, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    if vartheta.ndim != 2 or vartheta.shape[1] != 3 + lay.n_hinge:
        raise ValueError(f"vartheta must be (W, {3 + lay.n_hinge}), got {vartheta.shape}")
    n_world = len(vartheta)
    if translation.shape != (n_world, 3):
        raise ValueError(f"translation must be (W, 3) = ({n_world}, 3), got "
                         f"{translation.shape}")
    if not (np.isfinite(vartheta).all() and np.isfinite(translation).all()):
        raise ValueError("vartheta and translation must be finite")
    idx = (np.zeros(n_world, dtype=np.int64) if scene_index is None
           else np.asarray(scene_index))
    if (idx.shape != (n_world,) or (n_world and not np.issubdtype(idx.dtype, np.integer))
            or (n_world and (idx.min() < 0 or idx.max() >= len(scenes)))):
        raise ValueError(f"scene_index must be (W,) = ({n_world},) indices into the "
                         f"{len(scenes)} scenes, got shape {idx.shape}")
    return RolloutBatch(scenes, vartheta, translation, idx.astype(np.int64), int(steps), lay)
