"""The stability cost C = C_S + C_R of paper Eqs. 5-6, from a batch of rollouts.

C_S = ||p_hat - p_tilde||_2 + L_Q(q_hat^-1 q_tilde)
      + ||vartheta_hat - vartheta_tilde||_1 / |vartheta| + ||t_hat - t_tilde||_2
C_R = 1/T sum_t ||f(t) - M a||^2 / ||M g||^2 + ||tau(t) - I alpha||^2 / tau_ref^2 + exp(-m(t))
C_P = (d / penetration_scale)^2, the held form's only (d: the sampled state's deepest
      hand-object interpenetration [m])

Reading of the symbols (the paper leaves them implicit): p_tilde, q_tilde are the object's
estimated (start) pose and p_hat, q_hat its pose after the T steps; vartheta_tilde, t_tilde
the estimated hand pose and root translation (t_tilde = 0) and vartheta_hat, t_hat the sample
under test; L_Q is the rotation angle [rad]. f(t) is the *resultant* force on the object, the
hand's contact force plus gravity, so that a = 0 (the paper's static target) is met exactly by
an object the hand holds still: f = 0. tau(t) is the hand's contact torque about the object's
centre of mass (gravity has none there). The paper's torque normaliser ||I_o alpha||^2 is zero
for its alpha = 0; here tau_ref = M ||g|| L (see :class:`~hoe_train.refine.config.CostConfig`).
Units: C_S mixes metres and radians as the paper does; C_R is dimensionless. That is
``CostConfig.form="paper"``; the default form "held" (see :class:`CostConfig`) measures every
term in units of a tolerance, so that a rollout that lets the object go, or a hand far from the
estimate, can never score below one that holds it near the estimate.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..physics.mjcf import quat_from_matrix
from ..physics.rollout import RolloutResult, quat_angle
from ..physics.scene import Scene
from .config import TERMS, CostConfig

__all__ = ["StabilityCost", "stability_cost", "TERMS"]

class StabilityCost(NamedTuple):
    """Per-rollout cost (W,) and each term (W,) before switching (so a report can show the
    terms an ablation left out), in the units of ``CostConfig.form``; ``total`` sums the
    switched-on terms, or is the final displacement [m] for ``objective="displacement"``; inf
    for failed rollouts."""

    total: np.ndarray
    object_translation: np.ndarray
    object_rotation: np.ndarray
    hand_pose: np.ndarray
    hand_translation: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    contacts: np.ndarray
    penetration: np.ndarray

    @property
    def c_s(self) -> np.ndarray:
        return self.object_translation + self.object_rotation + self.hand_pose \
            + self.hand_translation

    @property
    def c_r(self) -> np.ndarray:
        return self.force + self.torque + self.contacts


def stability_cost(result: RolloutResult, scenes: list[Scene] | Scene, vartheta: np.ndarray,
                   translation: np.ndarray, *, scene_index: np.ndarray | None = None,
                   gravity=(0.0, 9.81, 0.0), config: CostConfig | None = None) -> StabilityCost:
    """The cost of W rollouts (paper Eqs. 5-6).

    result: W rollouts of T steps; scenes and scene_index (W,) as given to the backend;
    vartheta (W, 3 + dof) [rad] and translation (W, 3) [m]: the sampled hand states;
    gravity (3,) [m/s^2]: the scene's.
    """
    cfg = config or CostConfig()
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    n_world = len(vartheta)
    idx = np.zeros(n_world, np.int64) if scene_index is None else np.asarray(scene_index)
    # Per scene once, then gathered per world: the sampler scores S x N worlds per iteration.
    p0 = np.stack([s.obj.position for s in scenes])[idx]
    q0 = quat_from_matrix(np.stack([s.obj.rotation for s in scenes]))[idx]
    v0 = np.stack([s.vartheta for s in scenes])[idx]
    t0 = np.stack([s.translation for s in scenes])[idx]
    mass = np.array([s.obj.mass for s in scenes])[idx]
    if cfg.torque_length == "size":
        arm = np.array([s.obj.half_extent for s in scenes])[idx]
    else:
        arm = np.full(n_world, float(cfg.torque_length))

    g = np.asarray(gravity, dtype=np.float64)
    weight = mass * np.linalg.norm(g)  # ||M g|| [N]
    resultant = result.force + mass[:, None, None] * g  # hand contacts plus gravity [N]
    force = (np.square(resultant).sum(-1) / np.square(weight)[:, None]).mean(1)
    torque = (np.square(result.torque).sum(-1) / np.square(weight * arm)[:, None]).mean(1)
    if cfg.form == "paper":
        obj_t = np.linalg.norm(result.obj_pos[:, -1] - p0, axis=-1)
        obj_r = quat_angle(result.obj_quat[:, -1], q0)
        hand_p = np.abs(np.asarray(vartheta) - v0).sum(-1) / v0.shape[-1]
        hand_t = np.linalg.norm(np.asarray(translation) - t0, axis=-1)
    else:  # "held": C_S in tolerances: the largest excursion, a trust region
        obj_t = np.linalg.norm(result.obj_pos - p0[:, None], axis=-1).max(1) \
            / cfg.displacement_scale
        obj_r = quat_angle(result.obj_quat, q0[:, None]).max(1) / cfg.rotation_scale
        hand_p, hand_t = _hand_terms(scenes, idx, np.asarray(vartheta, dtype=np.float64),
                                     np.asarray(translation, dtype=np.float64), cfg.hand_scale)
    contacts = np.exp(-result.contacts.astype(np.float64)).mean(1)
    depth = np.asarray(result.depth[:, 0], dtype=np.float64)  # the sampled state's [m]
    pen = depth if cfg.form == "paper" else np.square(depth / cfg.penetration_scale)

    terms = dict(object_translation=obj_t, object_rotation=obj_r, hand_pose=hand_p,
                 hand_translation=hand_t, force=force, torque=torque, contacts=contacts,
                 penetration=pen)
    if cfg.objective == "displacement":  # the object's final distance [m], either form
        total = np.linalg.norm(result.obj_pos[:, -1] - p0, axis=-1)
    else:  # Eq. 6 has no penetration term: the paper's form only reports it
        on = {k: getattr(cfg, k) and not (k == "penetration" and cfg.form == "paper")
              for k in terms}
        total = sum(np.where(on[k], v, 0.0) for k, v in terms.items())
    total = np.where(result.failed | ~np.isfinite(total), np.inf, total)
    return StabilityCost(total, **terms)


def _hand_terms(scenes: list[Scene], idx: np.ndarray, vartheta: np.ndarray,
                translation: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The held form's hand terms (W,) each: the mean squared displacement of the 21 hand
    keypoints from the estimate's, by the pose at the estimate's root translation and by the
    root translation alone (a rigid shift of every keypoint), over scale^2 [m^2]."""
    from ..physics.link_meshes import hand_keypoints

    pose = np.empty(len(idx))
    for s in np.unique(idx):
        rows = idx == s
        sc = scenes[s]
        ref = hand_keypoints(sc.tree, sc.vartheta, sc.translation)  # (21, 3)
        keys = hand_keypoints(sc.tree, vartheta[rows],
                              np.broadcast_to(sc.translation, (int(rows.sum()), 3)))
        pose[rows] = np.square(keys - ref).sum(-1).mean(-1)
    t0 = np.stack([s.translation for s in scenes])[idx]
    shift = np.square(translation - t0).sum(-1)
    return pose / scale**2, shift / scale**2
