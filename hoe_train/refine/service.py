"""The one entry point of the stability-driven refinement (paper Sec. 3.2).

    from hoe_train.refine import RefineConfig, refine_states
    report = refine_states(scenes, RefineConfig(backend="warp", device="cuda"))
    for item in report.results:          # input order
        item.result.vartheta, item.result.cost, item.contacts

``hoe-refine``, ``eval.py`` (``evaluation/estimates.refine_estimates``) and ``Predictor`` /
``hoe-infer --refine`` all call :func:`refine_states`; it plans the workers from the config
(``workers.plan_workers``), refines in-process with one worker or in spawned processes with
several, and merges the results back into input order.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NamedTuple

from .config import RefineConfig

if TYPE_CHECKING:
    from ..physics.config import PhysicsConfig
    from ..physics.scene import Scene
    from .workers import SceneResult

__all__ = ["refine_states", "RefineReport", "WorkerReport"]


class WorkerReport(NamedTuple):
    """One worker of a run: its number, where it ran (``label``, ``threads``), its scenes
    (count and first input index) and its seconds of work."""

    worker: int
    label: str
    threads: int | None
    scenes: int
    first_index: int
    seconds: float


class RefineReport(NamedTuple):
    """A run's results (one :class:`~hoe_train.refine.workers.SceneResult` per input scene, in
    input order), its workers, its wall seconds and the backend it ran on (registry name)."""

    results: list[SceneResult]
    workers: list[WorkerReport]
    seconds: float
    backend: str


def refine_states(scenes: Sequence[Scene], config: RefineConfig | None = None, *,
                  physics: PhysicsConfig | None = None, scene_ids: Sequence[int] | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  contact_steps: bool = False) -> RefineReport:
    """Refine every scene (one DoF form, ``config.dof``) as ``config`` says.

    scenes: built by the caller (``physics.scene``; ``refine.io.load_scenes`` for files);
    physics: the simulated scene's settings (default ``config.physics()``); scene_ids (S,)
    distinct non-negative ints keying each scene's random stream (default 0..S-1), so a scene
    refines the same whatever else is in the run; progress(done, total) after every sampler
    iteration of any worker (total = iterations x batches over all workers); contact_steps:
    each result also carries the refined state's contact records of every step
    (``SceneResult.records``; needs ``config.contacts``). Raises
    ValueError for bad settings or scenes before anything is simulated, and
    :class:`~hoe_train.refine.workers.WorkerError` when a worker fails.
    """
    from .workers import make_jobs, merge, plan_workers, refine_job, run_workers

    cfg = config or RefineConfig()
    physics = physics or cfg.physics()
    scenes = list(scenes)
    if not scenes:
        raise ValueError("refine_states: no scenes given")
    wrong = [(i, s.name) for i, s in enumerate(scenes) if s.dof != cfg.dof]
    if wrong:
        raise ValueError(f"refine_states: {len(wrong)} scenes have another DoF form than "
                         f"refine.dof={cfg.dof}, e.g. scene {wrong[0][1]!r} (index "
                         f"{wrong[0][0]})")
    if scene_ids is not None:
        ids = [int(i) for i in scene_ids]
        if len(ids) != len(scenes) or min(ids) < 0 or len(set(ids)) != len(ids):
            raise ValueError(f"refine_states: scene_ids must be {len(scenes)} distinct "
                             "non-negative ints")
    specs = plan_workers(cfg.backend, device=cfg.device, workers=cfg.workers,
                         devices=cfg.devices, threads=cfg.threads, n_scenes=len(scenes))
    if contact_steps and not cfg.contacts:
        raise ValueError("refine_states: contact_steps needs refine.contacts=true")
    jobs = make_jobs(scenes, specs, cfg, physics, ids=scene_ids, contact_steps=contact_steps)
    total = sum(j.n_batches for j in jobs) * cfg.iterations
    done = [0]

    def tick(*_):
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    t0 = time.perf_counter()
    if len(jobs) == 1:
        parts = [(refine_job(jobs[0], progress=tick), None)]
    else:
        parts = run_workers(jobs, progress=tick)
    seconds = time.perf_counter() - t0
    merged = merge(len(scenes), [results for results, _ in parts])
    workers = [WorkerReport(j.worker, j.spec.label, j.spec.threads, len(j.indices),
                            j.indices[0], seconds if sec is None else sec)
               for j, (_, sec) in zip(jobs, parts, strict=True)]
    return RefineReport(merged, workers, seconds, specs[0].backend)
