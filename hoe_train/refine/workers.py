"""Spreading a refinement over worker processes: one per GPU, or several on the CPU.

The scenes are split into contiguous shares by input index (:func:`split`); each worker refines
its share with the same settings and seed (:func:`refine_job`), in batches of
``batch_scenes``, and the parent puts the per-scene results back into input order
(:func:`merge`). The sampler draws every scene's samples from its own random stream, keyed by
the scene's id (its input index unless the caller gives ids; see
:mod:`~hoe_train.refine.sampler`), so a scene's result does not depend on the split or the
batching (exactly so on a deterministic backend such as MuJoCo C; mujoco-warp on a GPU gathers
contacts with atomics, so there it matches to float32 rounding).

Workers are separate processes started with the "spawn" method (CUDA and Warp are not
fork-safe). A GPU worker is pinned to its card by ``CUDA_VISIBLE_DEVICES`` in the environment
it is started with, so the card is the only one its CUDA runtime, Warp and torch ever see (as
"cuda:0"): no stray context or allocation lands on another card, whatever code takes the default
device; a ``device="cuda:k"`` argument would leave all cards visible to every process. Workers
of a threaded backend (MuJoCo C) share the cores: ``threads`` each, default the cores divided
by the workers.

:func:`run_workers` starts the workers, feeds ``progress`` one call per sampler iteration of
any worker, and returns the shares' results; a worker that raises or dies fails the whole run
(:class:`WorkerError`, with the worker's message and traceback), and the other workers are
stopped. Workers ignore SIGINT: on Ctrl-C the parent stops them and re-raises. A single worker
runs in the calling process (:func:`refine_job`).
"""

from __future__ import annotations

import dataclasses
import os
import queue
import signal
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ..physics.backend import (
    backend_class,
    backend_names,
    make_backend,
    resolve_backend,
    visible_cuda_count,
)
from ..physics.config import PhysicsConfig
from ..process_guard import die_with_parent
from .config import RefineConfig

if TYPE_CHECKING:  # torch: imported by the workers, not by `hoe-refine --help`
    from ..physics.scene import Scene
    from .sampler import RefineResult

__all__ = ["WorkerSpec", "WorkerJob", "SceneResult", "WorkerError", "split", "merge",
           "plan_workers", "make_jobs", "refine_job", "worker_main", "run_workers",
           "available_cores"]


class WorkerSpec(NamedTuple):
    """Where one worker runs: ``backend`` a registered backend name; ``device`` the Warp device
    as the worker sees it (None: the backend's default); ``threads`` CPU threads of a threaded
    backend (None: all cores); ``cuda_visible`` the CUDA_VISIBLE_DEVICES value it is started
    with (None: inherited); ``label`` how messages name it (e.g. "cuda:1", "cpu")."""

    backend: str
    device: str | None
    threads: int | None
    cuda_visible: str | None
    label: str


@dataclasses.dataclass(frozen=True)
class WorkerJob:
    """One worker's share: the scenes at input positions ``indices`` (their random-stream ids
    ``ids``) and how to refine them."""

    worker: int
    indices: tuple[int, ...]
    ids: tuple[int, ...]
    scenes: tuple[Scene, ...]
    spec: WorkerSpec
    config: RefineConfig
    physics: PhysicsConfig
    contact_steps: bool = False  # also return each refined state's contacts of every step

    def __post_init__(self):
        if not len(self.indices) == len(self.ids) == len(self.scenes):
            raise ValueError(f"WorkerJob: {len(self.indices)} indices and {len(self.ids)} ids "
                             f"for {len(self.scenes)} scenes")

    @property
    def n_batches(self) -> int:
        return -(-len(self.scenes) // self.config.batch_scenes)

    def describe(self) -> str:
        span = (f"scene {self.indices[0]}" if len(self.indices) == 1
                else f"scenes {self.indices[0]}-{self.indices[-1]}" if self._contiguous()
                else f"{len(self.indices)} scenes")
        return f"worker {self.worker} ({self.spec.label}, {span})"

    def _contiguous(self) -> bool:
        return all(b == a + 1 for a, b in zip(self.indices[:-1], self.indices[1:], strict=True))


class SceneResult(NamedTuple):
    """One refined scene: its input ``index``, the sampler's result, (``config.contacts``) the
    contacts of the refined state's rollout at its last step, from MuJoCo C (one dict per
    contact, :func:`~hoe_train.physics.rollout.sample_contacts`) and (``contact_steps``) the
    :class:`~hoe_train.physics.rollout.ContactRecord` of every step of that rollout."""

    index: int
    result: RefineResult
    contacts: list | None
    records: Any = None


class WorkerError(RuntimeError):
    """A worker failed; the message names it and carries its error, ``remote_traceback`` the
    worker's traceback (empty when it died without one)."""

    def __init__(self, message: str, remote_traceback: str = ""):
        super().__init__(message)
        self.remote_traceback = remote_traceback


# -- splitting and merging ----------------------------------------------------------------------

def split(n: int, workers: int, strategy: str = "contiguous") -> list[list[int]]:
    """The input indices 0..n-1 in ``min(workers, n)`` non-empty shares whose sizes differ by at
    most one: "contiguous" runs (scenes of one object, often neighbours in a dataset, stay
    together and share their batched launches on mujoco-warp) or "round_robin" (i, i + k, ...).
    """
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"split: need at least one scene, got n={n!r}")
    if not (isinstance(workers, (int, np.integer)) and workers >= 1):
        raise ValueError(f"split: workers must be a positive integer, got {workers!r}")
    k = min(int(workers), int(n))
    if strategy == "contiguous":
        return [a.tolist() for a in np.array_split(np.arange(n), k)]
    if strategy == "round_robin":
        return [list(range(i, n, k)) for i in range(k)]
    raise ValueError(f"split: strategy must be 'contiguous' or 'round_robin', got {strategy!r}")


def merge(n: int, parts: Iterable[Sequence[tuple[int, Any]]]) -> list:
    """The per-scene items of ``parts`` (shares in any order, each a sequence of
    ``(index, item)``, e.g. :class:`SceneResult`) as one list in input order 0..n-1; raises
    ValueError on an index out of range, twice, or missing."""
    out: list = [None] * n
    seen = np.zeros(n, dtype=bool)
    for part in parts:
        for entry in part:
            i = int(entry[0])
            if not 0 <= i < n:
                raise ValueError(f"merge: scene index {i} outside 0..{n - 1}")
            if seen[i]:
                raise ValueError(f"merge: scene index {i} returned twice")
            seen[i] = True
            out[i] = entry
    if not seen.all():
        missing = np.flatnonzero(~seen)
        raise ValueError(f"merge: no result for scene indices {missing[:10].tolist()}"
                         + (" ..." if len(missing) > 10 else ""))
    return out


# -- planning ---------------------------------------------------------------------------------

def _cuda_visible_entry(k: int) -> str:
    """The CUDA_VISIBLE_DEVICES value that pins a child to the parent's device ``cuda:k``."""
    current = os.environ.get("CUDA_VISIBLE_DEVICES")
    if current is None:
        return str(k)
    entries = [e.strip() for e in current.split(",") if e.strip()]
    if k >= len(entries):
        raise ValueError(f"--devices: cuda:{k} is not among CUDA_VISIBLE_DEVICES={current!r}")
    return entries[k]


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask on Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def plan_workers(backend: str, *, device: str | None = None, workers: int | str | None = None,
                 devices: Sequence[int] | str | None = None, threads: int | None = None,
                 n_scenes: int | None = None, cuda_count: int | None = None,
                 cores: int | None = None) -> list[WorkerSpec]:
    """The workers of a run (one :class:`WorkerSpec` each; one spec: run in-process).

    backend: a registered name or "auto" (``physics.backend.resolve_backend``). A threaded
    backend (MuJoCo C): ``workers`` processes (None or "auto": 1, its threads already use every
    core), each with ``threads`` threads (default: the cores divided among them). A backend on
    one CPU thread (PyBullet): ``workers`` processes (None: 1, "auto": one per core). A device
    backend (mujoco-warp) on CUDA (``devices`` given, or ``device`` None/"cuda..." with a GPU
    visible): the GPUs are ``devices`` ("all": every visible one), else all visible GPUs for
    ``device`` None/"cuda", else the one ``device`` names; ``workers`` None: one per listed
    device when ``devices`` is given, else 1; "auto": one per GPU; N: N processes given the
    GPUs in turn. On the CPU device: ``workers`` processes (None/"auto": 1). ``n_scenes`` caps
    the count (no empty share). ``cuda_count`` and ``cores`` default to what this machine has.
    Raises ValueError naming the option (workers, devices, device, threads).
    """
    if workers is not None and workers != "auto" and not (isinstance(workers, int)
                                                          and workers >= 1):
        raise ValueError(f"workers must be a positive integer or 'auto', got {workers!r}")
    if threads is not None and not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    if devices is not None and backend != "auto" and not backend_class(backend).uses_devices:
        where = "CPU threads" if backend_class(backend).threaded else "one CPU thread"
        raise ValueError(f"devices: the {backend!r} backend runs on {where} (use workers "
                         "N); devices need one of "
                         + ", ".join(n for n in backend_names() if backend_class(n).uses_devices))
    if devices is not None and backend == "auto":
        name = next(n for n in backend_names() if backend_class(n).uses_devices)
    else:
        name, device = resolve_backend(backend, device)
    cls = backend_class(name)
    cores = cores or available_cores()
    if cls.threaded:
        if device is not None and device.strip().lower() != "cpu":
            raise ValueError(f"device={device!r}: the {name!r} backend runs on CPU threads")
        n = 1 if workers in (None, "auto") else workers
        n = min(n, n_scenes) if n_scenes else n
        if n == 1:
            return [WorkerSpec(name, None, threads, None, "cpu")]
        per = threads or max(1, cores // n)
        return [WorkerSpec(name, None, per, None, f"cpu {per} threads") for _ in range(n)]
    if not cls.uses_devices:  # one CPU thread per process
        if threads is not None:
            raise ValueError(f"threads: the {name!r} backend runs on one CPU thread per process "
                             "(use workers N)")
        if device is not None and device.strip().lower() != "cpu":
            raise ValueError(f"device={device!r}: the {name!r} backend runs on the CPU")
        n = 1 if workers is None else cores if workers == "auto" else workers
        n = min(n, n_scenes) if n_scenes else n
        return [WorkerSpec(name, None, None, None, "cpu") for _ in range(n)]
    if threads is not None:
        raise ValueError(f"threads: the {name!r} backend runs on a device, not CPU threads")

    on_cpu = device is not None and device.strip().lower() == "cpu"
    if devices is not None and on_cpu:
        raise ValueError("devices selects GPUs: it cannot go with device 'cpu'")
    wants_cuda = devices is not None or (device is not None and not on_cpu)
    if workers in (None, 1) and devices is None:
        return [WorkerSpec(name, device, None, None, device or "default device")]
    count = visible_cuda_count() if cuda_count is None else cuda_count
    if not on_cpu and (wants_cuda or count > 0):
        if count == 0:
            raise ValueError(f"{'devices' if devices is not None else 'device'}: no CUDA "
                             "device is visible (torch.cuda.device_count() is 0)")
        if devices == "all" or (devices is None and device in (None, "cuda")):
            gpus = list(range(count))
        elif devices is not None:
            gpus = list(devices)
        else:
            from .config import parse_devices

            try:
                gpus = list(parse_devices(device))
            except ValueError:
                gpus = []
            if len(gpus) != 1:
                raise ValueError(f"device must be cpu, cuda or cuda:N, got {device!r} (use "
                                 "devices for several GPUs)")
        bad = [g for g in gpus if g >= count]
        if bad:
            raise ValueError(f"devices: cuda:{bad[0]} is not visible ({count} CUDA device"
                             f"{'s' if count != 1 else ''}: cuda:0..cuda:{count - 1})")
        n = len(gpus) if workers == "auto" or (workers is None) else workers
        n = min(n, n_scenes) if n_scenes else n
        if n == 1:
            return [WorkerSpec(name, f"cuda:{gpus[0]}", None, None, f"cuda:{gpus[0]}")]
        return [WorkerSpec(name, "cuda:0", None, _cuda_visible_entry(gpus[i % len(gpus)]),
                           f"cuda:{gpus[i % len(gpus)]}") for i in range(n)]
    n = 1 if workers in (None, "auto") else workers
    n = min(n, n_scenes) if n_scenes else n
    return [WorkerSpec(name, "cpu", None, None, "cpu") for _ in range(n)]


def make_jobs(scenes: Sequence[Scene], specs: Sequence[WorkerSpec], config: RefineConfig,
              physics: PhysicsConfig, *, ids: Sequence[int] | None = None,
              strategy: str = "contiguous", contact_steps: bool = False) -> list[WorkerJob]:
    """One :class:`WorkerJob` per worker spec, the scenes split by :func:`split`; ``ids``
    (default: the input positions) key the scenes' random streams; ``contact_steps``: see
    :class:`SceneResult`."""
    ids = list(range(len(scenes))) if ids is None else [int(i) for i in ids]
    shares = split(len(scenes), len(specs), strategy)
    return [WorkerJob(w, tuple(idx), tuple(ids[i] for i in idx),
                      tuple(scenes[i] for i in idx), specs[w], config, physics, contact_steps)
            for w, idx in enumerate(shares)]


# -- the work ---------------------------------------------------------------------------------

def refine_job(job: WorkerJob, progress: Callable[[], None] | None = None
               ) -> list[SceneResult]:
    """Refine ``job``'s scenes in this process: batches of ``config.batch_scenes`` scenes in
    share order; then (``config.contacts``) each refined state's contacts from MuJoCo C, the
    reference engine (and, ``job.contact_steps``, their records of every step).
    ``progress()`` is called after every sampler iteration. Returns one :class:`SceneResult`
    per scene, in share order."""
    from ..physics.backend_mujoco import MujocoBackend
    from ..physics.rollout import sample_contacts
    from .sampler import refine

    spec, cfg = job.spec, job.config
    backend = make_backend(spec.backend, job.physics, device=spec.device, threads=spec.threads)
    reference = backend if isinstance(backend, MujocoBackend) else None
    sampler, cost = cfg.sampler(), cfg.cost_config()
    step = None if progress is None else (lambda k, best: progress())
    out: list[SceneResult] = []
    try:
        for lo in range(0, len(job.scenes), cfg.batch_scenes):
            batch = list(job.scenes[lo:lo + cfg.batch_scenes])
            rows = job.indices[lo:lo + cfg.batch_scenes]
            ids = job.ids[lo:lo + cfg.batch_scenes]
            results = refine(batch, backend, sampler, cost, progress=step, scene_ids=ids)
            for i, scene, res in zip(rows, batch, results, strict=True):
                contacts = records = None
                if cfg.contacts:
                    if reference is None:  # one thread: the workers' cores are the GPU's
                        reference = MujocoBackend(job.physics, threads=1)
                    contacts, records = sample_contacts(
                        reference, scene, res.vartheta, res.translation, sampler.steps,
                        reset_distance=cost.reset_distance, reset_angle=cost.reset_angle)
                out.append(SceneResult(i, res, contacts,
                                       records if job.contact_steps else None))
    finally:
        backend.close()
        if reference is not None and reference is not backend:
            reference.close()
    return out


def worker_main(job: WorkerJob, events) -> None:
    """A worker process's entry point: refine ``job`` and report on ``events`` (a
    multiprocessing queue) ``("progress", worker)`` per iteration, then ``("done", worker,
    results, seconds)`` or ``("error", worker, message, traceback)``."""
    die_with_parent()  # a parent killed with SIGKILL takes its workers with it
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    if job.spec.cuda_visible is not None:  # already so from the parent; before any CUDA use
        os.environ["CUDA_VISIBLE_DEVICES"] = job.spec.cuda_visible
    t0 = time.perf_counter()
    try:
        results = refine_job(job, progress=lambda: events.put(("progress", job.worker)))
    except BaseException as exc:  # noqa: BLE001 - every failure goes to the parent
        events.put(("error", job.worker, f"{type(exc).__name__}: {exc}",
                    traceback.format_exc()))
        events.close()
        events.join_thread()
        raise SystemExit(1) from None
    events.put(("done", job.worker, results, time.perf_counter() - t0))
    events.close()
    events.join_thread()


class _Env:
    """Set (or leave) one environment variable for the duration of a ``with`` block."""

    def __init__(self, key: str, value: str | None):
        self.key, self.value, self.old = key, value, None

    def __enter__(self):
        self.old = os.environ.get(self.key)
        if self.value is not None:
            os.environ[self.key] = self.value

    def __exit__(self, *exc):
        if self.value is None:
            return
        if self.old is None:
            os.environ.pop(self.key, None)
        else:
            os.environ[self.key] = self.old


def run_workers(jobs: Sequence[WorkerJob], progress: Callable[[int], None] | None = None, *,
                poll_s: float = 0.2, target: Callable | None = None
                ) -> list[tuple[list[SceneResult], float]]:
    """Run each job in its own spawned process; returns per job (in ``jobs`` order) its
    results and its seconds of work. ``progress(worker)`` is called once per sampler
    iteration of any worker. A worker that raises or dies raises :class:`WorkerError` here
    (the first failure reported), after the other workers are stopped; so does Ctrl-C
    (KeyboardInterrupt, re-raised). ``target`` replaces :func:`worker_main` (tests)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    events = ctx.Queue()
    procs = []
    target = target or worker_main
    done: dict[int, tuple[list[SceneResult], float]] = {}
    by_worker = {job.worker: job for job in jobs}
    try:
        for job in jobs:
            p = ctx.Process(target=target, args=(job, events), daemon=True,
                            name=f"hoe-refine-worker-{job.worker}")
            with _Env("CUDA_VISIBLE_DEVICES", job.spec.cuda_visible):
                p.start()
            procs.append(p)
        while len(done) < len(jobs):
            try:
                msg = events.get(timeout=poll_s)
            except queue.Empty:
                dead = [(job, p) for job, p in zip(jobs, procs, strict=True)
                        if job.worker not in done and p.exitcode is not None]
                if not dead:
                    continue
                try:  # a worker that exited has flushed its last message: read it first
                    msg = events.get(timeout=1.0)
                except queue.Empty:
                    job, p = dead[0]
                    raise WorkerError(f"{job.describe()} died with exit code {p.exitcode} "
                                     "before reporting a result") from None
            kind, worker = msg[0], msg[1]
            if kind == "progress":
                if progress is not None:
                    progress(worker)
            elif kind == "done":
                done[worker] = (msg[2], msg[3])
            elif kind == "error":
                raise WorkerError(f"{by_worker[worker].describe()} failed: {msg[2]}", msg[3])
        for p in procs:
            p.join()
        return [done[job.worker] for job in jobs]
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
        events.close()
        events.cancel_join_thread()
