"""Validation scenes for the physics backends, and the held-or-dropped verdict.

Each scene has a known outcome: grasps of the built-in generator held palm up, sideways and
palm down; the same hand opened, palm down, which must drop the object; a thumb-index pinch of a
sphere; a thin disk resting on the open palm. They are built from grasps the synthetic grasp
sampler made with fixed seeds (its version 2, stored in ``validation_grasps.json`` so that the
scenes do not move with the generator), in the scene frame (camera axes, +Y down, palm centre
at the origin).

Every scene starts with the hand at most :data:`MAX_START_DEPTH` inside the object (MuJoCo's
contact distances at the start pose): that sampler's fingers closed on the object's ellipsoid,
not its mesh, so the hinges of each link deeper than that are backed off (:func:`backed_off`).
A held verdict is then the hand carrying the load, not the contact solver pushing the solids
apart (tests/test_physics.py drops each held object without its hand).
"""

from __future__ import annotations

import functools
import json
from typing import NamedTuple

import numpy as np
import torch

from ..geometry.rotations import quaternion_to_matrix
from ..hand.tree import hand_tree
from .mjcf import root_pose
from .rollout import HELD_DISPLACEMENT, RolloutResult, held
from .scene import Scene, object_from_mesh

__all__ = ["ValidationScene", "validation_scenes", "verdict", "backed_off", "start_depths",
           "MAX_START_DEPTH", "PALM_UP", "PALM_DOWN", "SIDEWAYS"]

MAX_START_DEPTH = 5e-4  # [m]: the deepest a hand link may start inside the object
_GRASPS = "validation_grasps.json"  # the grasps, as the synthetic generator's version 2 made them

# Root rotations (intrinsic XYZ Euler [rad]): the palm's volar side (-z of the palm frame) up
# (-Y), down (+Y), or facing the camera's -z (sideways: gravity along the palm plane).
PALM_UP = (-np.pi / 2, 0.0, 0.0)
PALM_DOWN = (np.pi / 2, 0.0, 0.0)
SIDEWAYS = (0.0, 0.0, 0.0)
_FINGERS_BUT_THUMB_INDEX = np.arange(4, 16)  # hinge slots of the middle, pinky and ring fingers


class ValidationScene(NamedTuple):
    scene: Scene
    held: bool  # the expected verdict


@functools.lru_cache(maxsize=1)
def _stored_grasps() -> dict:
    from importlib import resources

    text = resources.files(__package__).joinpath(_GRASPS).read_text(encoding="utf-8")
    return json.loads(text)["grasps"]


def _grasp_scene(object_id: str, seed: int, root, open_hinges=None, name: str = "") -> Scene:
    from ..data.objects import object_mesh, spec_by_id

    spec = spec_by_id(object_id)
    mesh = object_mesh(spec)
    g = {k: np.asarray(v, dtype=np.float64)
         for k, v in _stored_grasps()[f"{object_id}_seed{seed}"].items()}
    v = g["vartheta"].copy()
    v[:3] = root
    if open_hinges is not None:
        v[3:][open_hinges] = 0.0
    tree = hand_tree(torch.as_tensor(g["beta"]), dof=20)
    _, quat = root_pose_of(tree, v)
    palm = quaternion_to_matrix(torch.as_tensor(quat)).numpy()
    obj = object_from_mesh(mesh, palm @ g["object_rotation"], palm @ g["object_centre"],
                           mass=spec.mass, friction=spec.friction, name=object_id)
    return backed_off(Scene(tree, v, np.zeros(3), obj, name or f"{object_id}_seed{seed}"))


def root_pose_of(tree, vartheta) -> tuple[np.ndarray, np.ndarray]:
    """The palm position (3,) and quaternion (4,) of one pose vartheta (3 + dof,)."""
    pos, quat = root_pose(tree, np.asarray(vartheta)[None], np.zeros((1, 3)))
    return pos[0], quat[0]


def _disk_on_palm() -> Scene:
    from ..data.objects import object_mesh, spec_by_id

    spec = spec_by_id("E0")  # 152 mm disk, 20 mm thick, 95.8 g
    mesh = object_mesh(spec)
    tree = hand_tree(None, dof=20)
    v = np.zeros(23)
    v[:3] = PALM_UP
    _, quat = root_pose_of(tree, v)
    palm = quaternion_to_matrix(torch.as_tensor(quat)).numpy()
    # The disk's axis along the palm normal, resting 0.5 mm above the palm's volar pole.
    gap = tree.links[0].radii[2] + spec.size[2] / 2 + 5e-4
    obj = object_from_mesh(mesh, palm, palm @ np.array([0.0, 0.0, -gap]), mass=spec.mass,
                           friction=spec.friction, name="E0")
    return backed_off(Scene(tree, v, np.zeros(3), obj, "disk_on_palm"))


def start_depths(scene: Scene) -> np.ndarray:
    """(n_links,) [m]: how deep each hand link starts inside the object (0 where it does not
    touch it), from MuJoCo's contacts of the scene's start pose."""
    import mujoco

    from .mjcf import scene_mjcf

    model = mujoco.MjModel.from_xml_string(scene_mjcf(scene))
    return _depths(model, mujoco.MjData(model), scene, scene.vartheta)


def _depths(model, data, scene: Scene, vartheta: np.ndarray) -> np.ndarray:
    import mujoco

    from .mjcf import world_states

    ws = world_states(scene, vartheta[None], scene.translation[None])
    data.qpos[:], data.qvel[:] = ws.qpos[0], 0.0
    data.mocap_pos[:], data.mocap_quat[:] = ws.mocap_pos[0], ws.mocap_quat[0]
    mujoco.mj_forward(model, data)
    obj = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
    depth = np.zeros(len(scene.tree.links))
    for c in data.contact[:data.ncon]:
        g = c.geom1 if model.geom_bodyid[c.geom1] != obj else c.geom2
        link = int(model.geom_bodyid[g]) - 1  # body 0 is the world, then the links in order
        depth[link] = max(depth[link], -float(c.dist))
    return depth


def backed_off(scene: Scene, max_depth: float = MAX_START_DEPTH, step: float = 0.02,
               max_rounds: int = 400) -> Scene:
    """``scene`` with the hinges of every link deeper than ``max_depth`` [m] in the object
    turned, ``step`` [rad] a round, whichever way (within the joint limits) makes that link
    shallower, until none is; raises RuntimeError if ``max_rounds`` do not get there."""
    import dataclasses

    import mujoco

    from ..hand.dof import hinges
    from .mjcf import scene_mjcf

    model = mujoco.MjModel.from_xml_string(scene_mjcf(scene))
    data = mujoco.MjData(model)
    table = hinges(scene.dof)
    slots = {k: [i for i, h in enumerate(table) if h.link == k]
             for k in range(len(scene.tree.links))}
    v = scene.vartheta.copy()
    for _ in range(max_rounds):
        depth = _depths(model, data, scene, v)
        deep = np.flatnonzero(depth > max_depth)
        if not len(deep):
            return dataclasses.replace(scene, vartheta=v)
        for link in deep:
            _turn_one_hinge(model, data, scene, v, int(link), depth[link], table, slots, step)
    raise RuntimeError(f"validation scene {scene.name!r}: links {deep.tolist()} still start "
                       f"deeper than {max_depth * 1e3:.1f} mm in the object after {max_rounds} "
                       "rounds")


def _turn_one_hinge(model, data, scene, v, link, depth, table, slots, step) -> None:
    """Turn, by ``step``, the first hinge (the link's own, then its ancestors') whose turn
    makes ``link`` shallower; v (3 + dof,) is updated in place."""
    k = link
    while k > 0:
        for i in slots[k]:
            h = table[i]
            for d in (step, -step):
                a = float(np.clip(v[3 + i] + d, h.lower, h.upper))
                trial = v.copy()
                trial[3 + i] = a
                if _depths(model, data, scene, trial)[link] < depth:
                    v[3 + i] = a
                    return
        k = scene.tree.links[k].parent


def validation_scenes() -> dict[str, ValidationScene]:
    """name -> (scene, expected held verdict); built once per process (backing the fingers
    off takes seconds), a new dict each call."""
    return dict(_validation_scenes())


@functools.lru_cache(maxsize=1)
def _validation_scenes() -> dict[str, ValidationScene]:
    return {
        "palm_up": ValidationScene(_grasp_scene("C1", 3, PALM_UP, name="palm_up"), True),
        "sideways": ValidationScene(_grasp_scene("C1", 3, SIDEWAYS, name="sideways"), True),
        "palm_down": ValidationScene(_grasp_scene("C1", 3, PALM_DOWN, name="palm_down"), True),
        "open_hand": ValidationScene(_grasp_scene("C1", 3, PALM_DOWN, np.arange(20),
                                                 name="open_hand"), False),
        "pinch": ValidationScene(_grasp_scene("D2", 3, SIDEWAYS, _FINGERS_BUT_THUMB_INDEX,
                                             name="pinch"), True),
        "disk_on_palm": ValidationScene(_disk_on_palm(), True),
    }


def verdict(result: RolloutResult, scene: Scene, *, max_displacement: float = HELD_DISPLACEMENT
            ) -> np.ndarray:
    """Held (True) per rollout of ``scene`` (W rollouts): :func:`~hoe_train.physics.rollout.held`
    against the scene's object start."""
    return held(result, scene.obj.position, max_displacement)
