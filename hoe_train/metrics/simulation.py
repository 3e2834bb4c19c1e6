"""Contact-stability metrics of the paper's Table 2 (Sec. 4, "Contact Quality"): Disp. and SC.

:func:`simulation_displacement` is Hasson et al.'s simulation displacement: the hand is held
fixed, the object is released at rest in its estimated pose under gravity, and after T steps the
distance its centre travelled is the score. The seed paper evaluates it "in the same simulation
settings" as its stability cost, so it runs here on the sampler's engine
(:mod:`hoe_train.physics`: the scene of ``scene.py``, the MJCF of ``mjcf.py``, MuJoCo C through
:class:`~hoe_train.physics.backend_mujoco.MujocoBackend`) with the paper's T = 120 steps of
1/240 s (0.5 s) by default. What is and is not Hasson's protocol (obman_train's
``simulate.py``, PyBullet; see the team's metrics notes):

- same: hand static, object free under gravity along +Y of the camera frame, no reset, the
  displacement of the object's centre in metres (reported here in mm, and in cm as Hasson's
  tables print it);
- different, by design (the paper's "same simulation settings"): MuJoCo instead of PyBullet;
  T = 120 steps instead of 35 (pass ``steps=HASSON_STEPS`` for his count); the object's own mass
  and friction (``Scene.obj``) instead of 1 kg and friction 3; the hand is the 16-ellipsoid
  collision model with a kinematic palm and PD-held finger hinges (held at the estimated pose;
  they yield a little under load) instead of one static triangle mesh; the object collides with
  its convex hull or decomposition (``Scene.obj.parts``) instead of a V-HACD of fixed settings;
  its centre is its centre of mass (Hasson's PyBullet body puts the centre of mass at the vertex
  mean, so his "centre" is both);
- failures (non-finite or exploded rollouts) are NaN and flagged by default; GraspTTA's
  convention of scoring them 0.10 m is ``failure_value_m=0.10``.

:func:`state_stability_cost` is the paper's stability cost C = C_S + C_R (Eqs. 5-6,
:func:`hoe_train.refine.cost.stability_cost`) of each estimated state itself: one rollout of T
steps at the estimate, with the sampler's reset rule, i.e. the cost the sampler's first sample
gets (:attr:`~hoe_train.refine.sampler.RefineResult.initial_cost`).

Scenes are in the scene frame of ``scene.py`` (camera axes, palm centre at the origin, SI
units); MuJoCo is imported on first use only.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import torch

from .hasson import STEPS as HASSON_STEPS  # obman_train's 35 steps of 1/240 s

__all__ = ["PAPER_STEPS", "HASSON_STEPS", "SimulationDisplacement", "simulation_displacement",
           "state_stability_cost"]

PAPER_STEPS = 120  # the seed paper's T (Sec. 3.2)
# No reset during the displacement rollout: a distance no object travels in T steps, and an
# angle above pi (the largest rotation angle there is).
_NO_RESET_DISTANCE = 1e9  # [m]
_NO_RESET_ANGLE = 4.0  # [rad] > pi


class SimulationDisplacement(NamedTuple):
    """Per scene (S,): displacement_mm [mm] of the object's centre of mass after ``steps``
    steps (NaN where failed, unless a failure value was given); failed bool (the rollout turned
    non-finite or exploded); contacts int: hand-object contact points after the last step;
    final_centre (S, 3) [m]: the centre of mass at the end, scene frame."""

    displacement_mm: np.ndarray
    failed: np.ndarray
    contacts: np.ndarray
    final_centre: np.ndarray
    steps: int

    @property
    def displacement_cm(self) -> np.ndarray:
        """The same in centimetres, the unit of Hasson et al.'s tables."""
        return self.displacement_mm / 10.0


def _scenes(scenes) -> list:
    from ..physics.scene import Scene

    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise ValueError("scenes must be a Scene or a non-empty sequence of Scene")
    dofs = sorted({s.dof for s in scenes})
    if len(dofs) > 1:
        raise ValueError(f"all scenes must share one DoF form, got {dofs}; evaluate each form "
                         "in its own call")
    return scenes


def _steps(steps) -> int:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    return int(steps)


def _backend(backend, threads):
    if backend is not None:
        return backend
    from ..physics.backend_mujoco import MujocoBackend

    return MujocoBackend(threads=threads)


def _com(pos: np.ndarray, quat: np.ndarray, com_local: np.ndarray) -> np.ndarray:
    """World centre of mass (S, 3) of bodies at pos (S, 3), quat (S, 4) w x y z."""
    from ..geometry.rotations import quaternion_to_matrix

    rot = quaternion_to_matrix(torch.as_tensor(quat, dtype=torch.float64)).numpy()
    return pos + np.einsum("sij,sj->si", rot, com_local)


def simulation_displacement(scenes, backend=None, *, steps: int = PAPER_STEPS,
                            failure_value_m: float | None = None,
                            threads: int | None = None) -> SimulationDisplacement:
    """Hasson's simulation displacement (Disp.) of each scene's estimate, on the sampler's engine.

    scenes: a :class:`~hoe_train.physics.scene.Scene` or a sequence of S (one DoF form); each
    is simulated once at its own pose (``vartheta``, ``translation``), hand fixed, object
    released at rest, ``steps`` steps of the backend's timestep (default T = 120 of 1/240 s),
    without the sampler's resets. backend: a MuJoCo-compatible backend (default: a
    ``MujocoBackend`` on ``threads`` threads); its ``config`` sets gravity and contacts.
    failure_value_m [m]: the score of a failed rollout (None: NaN). See the module docstring
    for what differs from obman_train.
    """
    scenes = _scenes(scenes)
    steps = _steps(steps)
    if failure_value_m is not None and not (math.isfinite(failure_value_m)
                                            and failure_value_m >= 0):
        raise ValueError(f"failure_value_m must be None or a finite length >= 0 [m], got "
                         f"{failure_value_m!r}")
    from ..physics.mjcf import quat_from_matrix

    backend = _backend(backend, threads)
    vartheta = np.stack([s.vartheta for s in scenes])
    translation = np.stack([s.translation for s in scenes])
    r = backend.rollout(scenes, vartheta, translation, steps,
                        scene_index=np.arange(len(scenes)),
                        reset_distance=_NO_RESET_DISTANCE, reset_angle=_NO_RESET_ANGLE)
    com = np.stack([s.obj.com for s in scenes])
    start = _com(np.stack([s.obj.position for s in scenes]),
                 quat_from_matrix(np.stack([s.obj.rotation for s in scenes])), com)
    final = _com(r.obj_pos[:, -1], r.obj_quat[:, -1], com)
    disp = np.linalg.norm(final - start, axis=-1)
    failed = np.asarray(r.failed, dtype=bool) | ~np.isfinite(disp)
    fill = np.nan if failure_value_m is None else float(failure_value_m)
    disp = np.where(failed, fill, disp)
    return SimulationDisplacement(disp * 1e3, failed, np.asarray(r.contacts[:, -1]),
                                  np.where(failed[:, None], np.nan, final), steps)


def state_stability_cost(scenes, backend=None, *, steps: int = PAPER_STEPS, config=None,
                         threads: int | None = None):
    """The stability cost C = C_S + C_R (paper Eqs. 5-6) of each scene's estimate itself.

    scenes: a Scene or a sequence of S (one DoF form). Each estimate is clipped to the joint
    limits (as :func:`~hoe_train.refine.sampler.refine` does before sampling, so the hand-pose
    term is 0 at the estimate) and simulated once for ``steps`` steps with the reset rule of
    ``config`` (:class:`~hoe_train.refine.config.CostConfig`, default Eq. 6 as published:
    ``form="paper"``, the metric SC of Table 2), then scored
    by :func:`~hoe_train.refine.cost.stability_cost` with the backend's gravity. Returns its
    :class:`~hoe_train.refine.cost.StabilityCost`, one row per scene: ``total`` (S,) is C (C_S
    mixes metres and radians as the paper does, C_R is dimensionless; inf where the rollout
    failed), each term (S,) beside it.
    """
    from ..physics.scene import clamp_pose
    from ..refine.config import CostConfig
    from ..refine.cost import stability_cost

    scenes = _scenes(scenes)
    steps = _steps(steps)
    cfg = config or CostConfig(form="paper")
    if not isinstance(cfg, CostConfig):
        raise ValueError(f"config must be a CostConfig, got {type(cfg).__name__}")
    scenes = [dataclasses.replace(s, vartheta=clamp_pose(s.vartheta[None], s.dof)[0])
              for s in scenes]
    backend = _backend(backend, threads)
    vartheta = np.stack([s.vartheta for s in scenes])
    translation = np.stack([s.translation for s in scenes])
    idx = np.arange(len(scenes))
    r = backend.rollout(scenes, vartheta, translation, steps, scene_index=idx,
                        reset_distance=cfg.reset_distance, reset_angle=cfg.reset_angle)
    return stability_cost(r, scenes, vartheta, translation, scene_index=idx,
                          gravity=backend.config.gravity, config=cfg)

