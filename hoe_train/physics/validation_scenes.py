"""Canonical validation scenes for the physics backends, and the held-or-dropped verdict.

Each scene has a known outcome: grasps of the built-in generator held palm up, sideways and
palm down; the same hand opened, palm down, which must drop the object; a thumb-index pinch of a
sphere; a thin disk resting on the open palm. They are built from the synthetic grasp sampler
with fixed seeds, in the scene frame (camera axes, +Y down, palm centre at the origin).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..geometry.rotations import quaternion_to_matrix
from ..hand.tree import hand_tree
from .mjcf import root_pose
from .rollout import RolloutResult
from .scene import Scene, object_from_mesh

__all__ = ["ValidationScene", "validation_scenes", "verdict", "PALM_UP", "PALM_DOWN", "SIDEWAYS"]

# Root rotations (intrinsic XYZ Euler [rad]): the palm's volar side (-z of the palm frame) up
# (-Y), down (+Y), or facing the camera's -z (sideways: gravity along the palm plane).
PALM_UP = (-np.pi / 2, 0.0, 0.0)
PALM_DOWN = (np.pi / 2, 0.0, 0.0)
SIDEWAYS = (0.0, 0.0, 0.0)
_FINGERS_BUT_THUMB_INDEX = np.arange(4, 16)  # hinge slots of the middle, pinky and ring fingers


class ValidationScene(NamedTuple):
    scene: Scene
    held: bool  # the expected verdict


def _grasp_scene(object_id: str, seed: int, root, open_hinges=None, name: str = "") -> Scene:
    from ..data.grasps import sample_grasps
    from ..data.objects import object_mesh, spec_by_id

    spec = spec_by_id(object_id)
    mesh = object_mesh(spec)
    g = sample_grasps(torch.tensor([spec.size], dtype=torch.float64),
                      generator=torch.Generator().manual_seed(seed))
    v = g.vartheta[0].numpy().copy()
    v[:3] = root
    if open_hinges is not None:
        v[3:][open_hinges] = 0.0
    tree = hand_tree(g.beta[0], dof=20)
    _, quat = root_pose_of(tree, v)
    palm = quaternion_to_matrix(torch.as_tensor(quat)).numpy()
    obj = object_from_mesh(mesh, palm @ g.object_rotation[0].numpy(),
                           palm @ g.object_centre[0].numpy(), mass=spec.mass,
                           friction=spec.friction, name=object_id)
    return Scene(tree, v, np.zeros(3), obj, name or f"{object_id}_seed{seed}")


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
    return Scene(tree, v, np.zeros(3), obj, "disk_on_palm")


def validation_scenes() -> dict[str, ValidationScene]:
    """name -> (scene, expected held verdict)."""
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


def verdict(result: RolloutResult, scene: Scene, *, max_displacement: float = 0.02
            ) -> np.ndarray:
    """Held (True) per rollout: no reset, not failed, in contact at the end, and the object's
    final position within ``max_displacement`` [m] of its start. result: W rollouts of
    ``scene``."""
    disp = np.linalg.norm(result.obj_pos[:, -1] - scene.obj.position, axis=-1)
    return (~result.failed & ~result.reset.any(1) & (result.contacts[:, -1] > 0)
            & (disp < max_displacement))
