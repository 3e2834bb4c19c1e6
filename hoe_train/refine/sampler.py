"""Stability-driven refinement: the paper's iterative sampling (Sec. 3.2) over (vartheta, t).

Per scene a diagonal Gaussian over the hand pose vartheta (3 + dof,) [rad] and the root
translation t (3,) [m] starts at the estimate with the configured spreads. Each of K iterations
draws N samples per scene (clipped to the joint limits), simulates all scenes' samples in one
backend batch, scores them with the stability cost, and refits the Gaussian to the samples
weighted by exp(-(C - C_min) / (temperature * (median(C) - C_min))): the weighted mean and the
weighted per-dimension standard deviation, floored; every iteration's sample 0 is the current
mean (the estimate at the first). The paper says that lower-cost samples get
greater weight and that the variances are refitted before resampling; the weighting and the
mean update are this implementation's choice (the cross-entropy / MPPI family). The result is
the lowest-cost sample seen among those whose rollout *held* the object
(:func:`~hoe_train.physics.rollout.held`: never reset, still touched, within 2 cm of its
start), else, where no sample held, the lowest-cost sample, marked ``held=False`` with the
reason in ``failure``: a rollout that let the object go and was reset cannot win over one that
held it, however low the paper's cost scores it. Among held samples the result never costs
more than a held estimate (the first iteration's sample 0 is the estimate itself). Failed
rollouts (non-finite or exploded) cost inf, get zero weight and are counted.

Random streams are per scene: scene i's draws come from ``SeedSequence(seed, spawn_key=(i,))``
(the i-th child of ``SeedSequence(seed)``), i its index in the input (``scene_ids``), so a
scene's result does not depend on which other scenes share its batch or its worker process.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from ..physics.rollout import held
from ..physics.scene import Scene, clamp_pose
from .config import TERMS, CostConfig, SamplerConfig
from .cost import StabilityCost, stability_cost

__all__ = ["RefineResult", "refine"]


class RefineResult(NamedTuple):
    """The refined state of one scene.

    vartheta (3 + dof,) [rad] and translation (3,) [m]: the lowest-cost held sample (else the
    lowest-cost one: see the module); cost: its C;
    terms: each cost term of it (dict of floats); initial_cost / initial_terms: the same for
    the estimate; history (K, 3): per iteration the best, median and mean finite cost; failed:
    rollouts that failed over the whole run; resets: object resets in the best rollout;
    object_pos (3,) [m] and object_quat (4,): the object's pose after the best rollout;
    iterations: the iterations run (fewer than K after a convergence stop; history rows of
    iterations not run are inf). held: the best rollout's verdict; initial_held: the
    estimate's; failure: "" when held, else why the result is not a held grasp; contacts: hand
    contacts at the best rollout's last step; best_iteration: the iteration (0-based) of the
    best sample; hand_displacement [m]: the largest displacement of a hand keypoint (wrist,
    joints, fingertips) from the estimate's.
    """

    vartheta: np.ndarray
    translation: np.ndarray
    cost: float
    terms: dict
    initial_cost: float
    initial_terms: dict
    history: np.ndarray
    failed: int
    resets: int
    object_pos: np.ndarray
    object_quat: np.ndarray
    iterations: int = 0
    held: bool = False
    initial_held: bool = False
    failure: str = ""
    contacts: int = 0
    best_iteration: int = -1
    hand_displacement: float = 0.0


def _terms(cost: StabilityCost, i: int) -> dict:
    return {k: float(getattr(cost, k)[i]) for k in TERMS}


def refine(scenes: Sequence[Scene], backend, config: SamplerConfig | None = None,
           cost_config: CostConfig | None = None,
           progress: Callable[[int, np.ndarray], None] | None = None,
           scene_ids: Sequence[int] | None = None) -> list[RefineResult]:
    """Refine every scene (one shared DoF form, ``config.dof``) with ``backend``.

    backend: a :class:`~hoe_train.physics.backend_mujoco.MujocoBackend` or
    :class:`~hoe_train.physics.backend_warp.WarpBackend`; all scenes' samples go into one
    rollout batch per iteration (S * N worlds). progress(k, best_costs (S,)) is called after
    each iteration. scene_ids (S,) non-negative ints, default 0..S-1: each scene's key into
    the random streams (its index in the whole input when the input is refined in batches or
    shards). Deterministic for ``config.seed``, the scene ids and a deterministic backend; a
    scene's result does not depend on the other scenes of the batch (with a backend whose
    worlds are independent, as MuJoCo C's are).
    """
    cfg = config or SamplerConfig()
    ccfg = cost_config or CostConfig()
    scenes = list(scenes)
    if not scenes:
        raise ValueError("refine: no scenes given")
    for s in scenes:
        if s.dof != cfg.dof:
            raise ValueError(f"refine: scene {s.name!r} has dof {s.dof}, the sampler dof "
                             f"{cfg.dof}; build the scenes with dof={cfg.dof}")
    # The estimate within the joint limits: the samples are clipped to them, so the cost's
    # vartheta_tilde must be too (else the estimate itself pays a hand-pose term).
    scenes = [dataclasses.replace(s, vartheta=clamp_pose(s.vartheta[None], cfg.dof)[0])
              for s in scenes]
    n_scene, n = len(scenes), cfg.samples
    dim = 3 + cfg.dof
    ids = list(range(n_scene)) if scene_ids is None else [int(i) for i in scene_ids]
    if len(ids) != n_scene or min(ids) < 0 or len(set(ids)) != n_scene:
        raise ValueError(f"refine: scene_ids must be {n_scene} distinct non-negative ints, "
                         f"got {list(scene_ids)}")
    rngs = [np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(i,)))
            for i in ids]
    gravity = backend.config.gravity

    mean_v = np.stack([s.vartheta for s in scenes])  # (S, D)
    mean_t = np.stack([s.translation for s in scenes])  # (S, 3)
    spread_v, spread_t = cfg.initial_spread(ccfg.form)
    std_v = np.full((n_scene, dim), spread_v)
    floor_v = np.full(dim, cfg.min_std_pose)
    if not cfg.sample_root_rotation:
        std_v[:, :3] = 0.0
        floor_v[:3] = 0.0
    std_t = np.full((n_scene, 3), spread_t)
    scene_index = np.repeat(np.arange(n_scene), n)

    best_cost = np.full(n_scene, np.inf)
    best_v, best_t = mean_v.copy(), mean_t.copy()
    best_terms: list[dict] = [{} for _ in scenes]
    best_pose = [(s.obj.position.copy(), np.array([1.0, 0, 0, 0])) for s in scenes]
    best_resets = np.zeros(n_scene, np.int64)
    best_held = np.zeros(n_scene, bool)
    best_contacts = np.zeros(n_scene, np.int64)
    best_iter = np.full(n_scene, -1)
    init_held = np.zeros(n_scene, bool)
    start_pos = np.stack([s.obj.position for s in scenes])[scene_index]
    init_cost, init_terms = np.full(n_scene, np.inf), [{} for _ in scenes]
    failed = np.zeros(n_scene, np.int64)
    history = np.full((cfg.iterations, n_scene, 3), np.inf)
    best_seen = np.full((cfg.iterations, n_scene), np.inf)  # best cost after each iteration
    held_seen = np.zeros((cfg.iterations, n_scene), bool)  # and whether it held
    run = 0

    for k in range(cfg.iterations):
        # Per scene: its pose draws, then its translation draws, from its own stream.
        z = [(g.standard_normal((n, dim)), g.standard_normal((n, 3))) for g in rngs]
        v = mean_v[:, None] + std_v[:, None] * np.stack([zv for zv, _ in z])
        t = mean_t[:, None] + std_t[:, None] * np.stack([zt for _, zt in z])
        # Sample 0 is the estimate at k = 0, then the refitted mean: the weighted average of
        # the best samples, without their draws' scatter in the dimensions that do not matter
        # (CEM's elitism of the mean; the other draws are as they were).
        v[:, 0], t[:, 0] = mean_v, mean_t
        v = clamp_pose(v.reshape(-1, dim), cfg.dof)
        t = t.reshape(-1, 3)
        result = backend.rollout(scenes, v, t, cfg.steps, scene_index=scene_index,
                                 reset_distance=ccfg.reset_distance,
                                 reset_angle=ccfg.reset_angle)
        cost = stability_cost(result, scenes, v, t, scene_index=scene_index, gravity=gravity,
                              config=ccfg)
        c = cost.total.reshape(n_scene, n)
        kept = held(result, start_pos).reshape(n_scene, n)
        vs, ts = v.reshape(n_scene, n, dim), t.reshape(n_scene, n, 3)
        for s in range(n_scene):
            rows = slice(s * n, (s + 1) * n)
            ok = np.isfinite(c[s])
            failed[s] += int((~ok).sum())
            if k == 0:
                init_cost[s] = c[s, 0]
                init_terms[s] = _terms(cost, s * n)
                init_held[s] = kept[s, 0]
            if ok.any():
                j = int(np.argmin(np.where(ok, c[s], np.inf)))
                history[k, s] = (c[s, j], np.median(c[s, ok]), c[s, ok].mean())
                good = ok & kept[s]
                if good.any():  # a held sample beats any that let the object go
                    j = int(np.argmin(np.where(good, c[s], np.inf)))
                better = (kept[s, j] and not best_held[s]) or (
                    kept[s, j] == best_held[s] and c[s, j] < best_cost[s])
                if better:
                    best_cost[s], best_held[s], best_iter[s] = c[s, j], kept[s, j], k
                    best_v[s], best_t[s] = vs[s, j], ts[s, j]
                    best_terms[s] = _terms(cost, s * n + j)
                    best_pose[s] = (result.obj_pos[rows][j, -1].copy(),
                                    result.obj_quat[rows][j, -1].copy())
                    best_resets[s] = int(result.reset[rows][j].sum())
                    best_contacts[s] = int(result.contacts[rows][j, -1])
                # Refit the Gaussian to the weighted finite samples.
                cs = c[s, ok]
                spread = max(float(np.median(cs) - cs.min()), 1e-12)
                w = np.exp(-(cs - cs.min()) / (cfg.temperature * spread))
                w /= w.sum()
                xv, xt = vs[s, ok], ts[s, ok]
                mean_v[s] = w @ xv
                mean_t[s] = w @ xt
                std_v[s] = np.maximum(np.sqrt(w @ np.square(xv - mean_v[s])), floor_v)
                std_t[s] = np.maximum(np.sqrt(w @ np.square(xt - mean_t[s])),
                                      cfg.min_std_translation)
                if not cfg.sample_root_rotation:
                    mean_v[s, :3], std_v[s, :3] = scenes[s].vartheta[:3], 0.0
        if progress is not None:
            progress(k, best_cost.copy())
        best_seen[k], held_seen[k] = best_cost, best_held
        run = k + 1
        p = cfg.stop_patience
        if p is not None and k >= p:
            was = best_seen[k - p]
            gain = np.where(np.isfinite(was), was - best_cost, np.inf)
            same = held_seen[k - p] == best_held  # turning held is progress
            if (np.isfinite(best_cost) & same & (gain <= cfg.stop_tolerance * np.abs(was))).all():
                break

    return [RefineResult(best_v[s].copy(), best_t[s].copy(), float(best_cost[s]), best_terms[s],
                         float(init_cost[s]), init_terms[s], history[:, s].copy(),
                         int(failed[s]), int(best_resets[s]), best_pose[s][0], best_pose[s][1],
                         run, bool(best_held[s]), bool(init_held[s]),
                         "" if best_held[s] else _why_not_held(scenes[s], best_resets[s],
                                                               best_contacts[s], best_pose[s][0],
                                                               best_cost[s]),
                         int(best_contacts[s]), int(best_iter[s]),
                         _hand_displacement(scenes[s], best_v[s], best_t[s]))
            for s in range(n_scene)]


def _why_not_held(scene: Scene, resets: int, contacts: int, position, cost: float) -> str:
    """Why the best sample is no held grasp (no sample held the object)."""
    from ..physics.rollout import HELD_DISPLACEMENT

    if not np.isfinite(cost):
        return "every rollout failed (non-finite or exploded)"
    moved = float(np.linalg.norm(np.asarray(position) - scene.obj.position))
    why = []
    if resets:
        why.append(f"the object was reset {resets} times")
    if contacts == 0:
        why.append("no hand contact at the end")
    if moved >= HELD_DISPLACEMENT:
        why.append(f"the object ended {moved * 1e3:.0f} mm from its start")
    return "no sample held the object (best: " + (", ".join(why) or "dropped") + ")"


def _hand_displacement(scene: Scene, vartheta: np.ndarray, translation: np.ndarray) -> float:
    """The largest distance [m] between a hand keypoint (the 21 of
    :func:`~hoe_train.physics.link_meshes.hand_keypoints`) at (vartheta, translation) and at
    the scene's estimate."""
    from ..physics.link_meshes import hand_keypoints

    a = hand_keypoints(scene.tree, vartheta, translation)
    b = hand_keypoints(scene.tree, scene.vartheta, scene.translation)
    return float(np.linalg.norm(a - b, axis=-1).max())
