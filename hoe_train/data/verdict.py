"""The physics verdict of hand-object samples: held, Disp. and SC, as the format stores them.

A sample's scene is the one evaluation builds for its ground truth
(:func:`hoe_train.evaluation.simulate.scenes_of` on :func:`~hoe_train.evaluation.estimates.
gt_estimates`, the paper's settings: ellipsoid hand links, 20 DoF, the object's reference mesh
posed by ``object_rotation`` and ``object_centre_3d`` with its own mass and friction), so that
re-simulating a stored sample gives its stored verdict. Then, on any registered backend:

- ``stability_cost``: :func:`hoe_train.metrics.simulation.state_stability_cost` (T = 120, the
  paper's reset rule), and ``held``: :func:`hoe_train.physics.rollout.held` of that same
  rollout (the sampler's verdict of its first sample, ``RefineResult.initial_held``);
- ``sim_displacement`` [m]: :func:`hoe_train.metrics.simulation.simulation_displacement`
  (T = 120, hand fixed, no reset).

A rollout that fails (non-finite, exploded), or a scene that cannot be built, gives +inf and is
not held. Scenes are in the scene frame (camera axes, palm centre at the origin, SI units).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["ground_truth_scenes", "held_and_cost", "displacement", "verdict_backend",
           "shared_backend"]


def verdict_backend(name: str = "auto", device: str | None = None, threads: int | None = None):
    """The backend registry's ``name`` ("auto": mujoco-warp on CUDA where ``device`` names or
    torch sees a GPU, else MuJoCo C) for ``device``; ``threads`` goes to a threaded one only,
    ``device`` to a device one only (MuJoCo C named beside a CUDA generation runs on threads)."""
    from ..physics.backend import backend_class, make_backend, resolve_backend

    name, device = resolve_backend(name, device)
    cls = backend_class(name)
    return make_backend(name, device=device if cls.uses_devices else None,
                        threads=threads if cls.threaded else None)


@functools.lru_cache(maxsize=4)
def shared_backend(name: str = "auto", device: str | None = None, threads: int | None = None):
    """:func:`verdict_backend` made once per process and arguments and kept open (the
    generator's: its caches of compiled scenes, Models and graphs serve every batch)."""
    return verdict_backend(name, device, threads)


def ground_truth_scenes(samples: list[dict]) -> tuple[list, list[str]]:
    """The physics scene of each sample's ground truth (None where it has no hand ellipsoids or
    object pose, or its scene cannot be built) and the reasons, as evaluation builds them."""
    from ..evaluation.estimates import gt_estimates
    from ..evaluation.simulate import scenes_of
    from ..refine.config import RefineConfig

    return scenes_of(gt_estimates(samples), samples, RefineConfig(), is_gt=True)


class _Recording:
    """A backend that keeps the result of its last rollout: ``state_stability_cost`` returns
    the cost only, and the held verdict is of the same rollout."""

    def __init__(self, backend) -> None:
        self.backend, self.config, self.result = backend, backend.config, None

    def rollout(self, *args, **kwargs):
        self.result = self.backend.rollout(*args, **kwargs)
        return self.result


def held_and_cost(scenes: list, backend) -> tuple[np.ndarray, np.ndarray]:
    """(held (S,) bool, stability cost (S,)) of each scene's state in one batched rollout;
    a None scene or failed rollout is not held and costs +inf."""
    from ..metrics.simulation import state_stability_cost
    from ..physics.rollout import held

    n = len(scenes)
    ok = [i for i in range(n) if scenes[i] is not None]
    out_held, out_cost = np.zeros(n, dtype=bool), np.full(n, np.inf)
    if ok:
        picked = [scenes[i] for i in ok]
        rec = _Recording(backend)
        cost = state_stability_cost(picked, rec)
        out_cost[ok] = np.where(np.isfinite(cost.total), cost.total, np.inf)
        out_held[ok] = held(rec.result, np.stack([s.obj.position for s in picked]))
    return out_held, out_cost


def displacement(scenes: list, backend) -> np.ndarray:
    """Disp. (S,) [m] of each scene (T = 120 steps, hand fixed), +inf where the scene is None
    or its rollout failed."""
    from ..metrics.simulation import simulation_displacement

    n = len(scenes)
    ok = [i for i in range(n) if scenes[i] is not None]
    out = np.full(n, np.inf)
    if ok:
        d = simulation_displacement([scenes[i] for i in ok], backend)
        out[ok] = np.where(d.failed, np.inf, d.displacement_mm / 1e3)
    return out
