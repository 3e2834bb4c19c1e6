"""``hoe-synth``: write the built-in synthetic dataset in the canonical format.

    hoe-synth --out DIR --n N --seed S [--workers W] [--batch-size 32] [--shard-size 1024]
              [--hand-only 0.1] [--object-only 0.1] [--device auto|cpu|cuda[:k]]
              [--backend auto|mujoco|warp] [--keep-unstable] [--contact-sheet PNG]

Every hand-and-object sample is simulated on the physics backend (``--backend``, on
``--device``; "auto": mujoco-warp on a GPU, else MuJoCo C) and stored with its verdict (held),
Disp. and SC; grasps that drop the object are redrawn, or with ``--keep-unstable`` kept,
flagged by their verdict. Batches are generated in parallel worker processes and written in
batch order, so the dataset is the same for a seed whatever the number of workers. With one
worker the batches are made in this process; either way a writer thread checks and writes them
while the next ones are made.
An interrupted run leaves only complete shards (see ``shards.py``); the output folder must not
already hold a dataset.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import sys
import threading
import time
from pathlib import Path

__all__ = ["main", "build_parser", "write_synthetic"]


def _warm() -> None:
    from ..process_guard import die_with_parent

    die_with_parent()  # a parent killed with SIGKILL takes its workers with it
    import torch

    from .synthetic import SynthConfig, _objects

    # One torch thread per worker: the workers already fill the cores, and torch's thread pool
    # spinning against the other processes made two workers slower than one.
    torch.set_num_threads(1)
    _objects(SynthConfig().n_random_objects)  # each worker builds the object meshes once


def _batch(args):
    from .synthetic import generate_columns

    seed, index, size, config, device, threads = args
    return generate_columns(seed, index, size, config, device=device, threads=threads)


def resolve_device(device: str) -> str:
    """"auto": "cuda" where torch sees a GPU, else "cpu"; any other device as given."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class _Background:
    """Runs ``consume(item)`` for each :meth:`put` item in one thread, in order, at most
    ``depth`` items behind. An error in ``consume`` is raised in the caller at its next
    :meth:`put` or at the exit; an error in the caller stops the thread after its current item
    (what was queued is dropped). Generation on a GPU is bound by the host issuing kernels, and
    the shard writes (schema checks, copies, file writes) would otherwise wait for it and it
    for them."""

    _END = object()

    def __init__(self, consume, depth: int = 2):
        self._consume = consume
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._abort = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hoe-synth-writer", daemon=True)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._END or self._abort.is_set():
                return
            try:
                self._consume(item)
            except BaseException as e:  # handed to the caller
                self._error = e
                return

    def _check(self) -> None:
        if self._error is not None:
            raise self._error

    def put(self, item) -> None:
        while True:
            self._check()
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                if not self._thread.is_alive():
                    self._check()
                    raise RuntimeError("hoe-synth: the writer thread stopped") from None

    def __enter__(self) -> _Background:
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._abort.set()
            while True:  # unblock the thread if it waits for an item
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    break
            self._queue.put(self._END)
            self._thread.join()
            return
        self.put(self._END)
        self._thread.join()
        self._check()


def write_synthetic(out, n: int, *, seed: int = 0, workers: int = 1, batch_size: int = 32,
                    shard_size: int = 1024, hand_only: float = 0.1, object_only: float = 0.1,
                    contact_sheet_path=None, progress: bool = True, device: str = "cpu",
                    backend: str = "auto", keep_unstable: bool = False,
                    simulate: bool = True) -> dict:
    """Generate ``n`` samples into ``out`` (grasps, rendering and the physics ``backend`` on
    ``device``; "auto" as :func:`resolve_device`; ``simulate=False``: no physics verdicts, the
    first grasps kept); returns a summary (counts per kind, held hand-and-object samples,
    seconds)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from .contact_sheet import contact_sheet
    from .schema import FLAGS
    from .shards import ShardWriter
    from .synthetic import SynthConfig

    if n < 1 or workers < 1 or batch_size < 1:
        raise ValueError(f"n ({n}), workers ({workers}) and batch_size ({batch_size}) must be "
                         ">= 1")
    from ..physics.backend import resolve_backend

    config = SynthConfig(hand_only=hand_only, object_only=object_only, backend=backend,
                         keep_unstable=keep_unstable, simulate=simulate)  # checks the shares
    device = resolve_device(device)
    resolve_backend(backend, device)  # an unknown name fails here, listing the registered ones
    threads = max(1, (os.cpu_count() or 1) // workers)  # a CPU backend's, per worker
    jobs = [(seed, i, min(batch_size, n - i * batch_size), config, device, threads)
            for i in range((n + batch_size - 1) // batch_size)]
    counts = {"hand_and_object": 0, "hand_only": 0, "object_only": 0, "held": 0}
    first: list[dict] = []
    start = time.perf_counter()
    hand, obj = FLAGS.index("hand_3d"), FLAGS.index("object_pose")
    pool = None
    if workers > 1:
        # A fork server: a clean process (no OpenMP or CUDA state inherited from this one, so
        # no fork deadlocks) that has imported the generator once; workers fork from it.
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["hoe_train.data.synthetic"])
        pool = ctx.Pool(workers, initializer=_warm)
    try:
        results = pool.imap(_batch, jobs) if pool else map(_batch, jobs)
        with ShardWriter(out, shard_size=shard_size, source="synthetic") as writer, Progress(
                "[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                TimeRemainingColumn(), disable=not progress) as bar:
            task = bar.add_task("hoe-synth", total=n)

            def consume(columns: dict) -> None:  # in the writer thread
                writer.add_columns(columns)  # checked as one batch
                has = columns["has"]
                counts["hand_and_object"] += int((has[:, hand] & has[:, obj]).sum())
                counts["hand_only"] += int((has[:, hand] & ~has[:, obj]).sum())
                counts["object_only"] += int((~has[:, hand]).sum())
                counts["held"] += int(columns["held"].sum())
                for b in range(min(16 - len(first), len(has))):
                    first.append({name: v[b] for name, v in columns.items()})
                bar.advance(task, len(has))

            with _Background(consume) as background:
                for columns in results:
                    background.put(columns)
    finally:
        if pool:
            pool.terminate()
    seconds = time.perf_counter() - start
    if contact_sheet_path:
        contact_sheet(first, contact_sheet_path)
    return {"samples": n, **counts, "seconds": seconds, "samples_per_s": n / seconds,
            "out": str(out)}


def build_parser() -> argparse.ArgumentParser:
    from ..cli_args import HelpFormatter

    ap = argparse.ArgumentParser(prog="hoe-synth", description=__doc__.splitlines()[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="output folder (new)")
    ap.add_argument("--n", required=True, type=int, help="number of samples")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of every random draw (a seed and batch size give the same "
                         "samples on any device and worker count)")
    ap.add_argument("--workers", type=int, default=1, help="generation processes")
    ap.add_argument("--batch-size", type=int, default=32,
                    help="samples generated together (on a GPU, e.g. 512)")
    ap.add_argument("--shard-size", type=int, default=1024, help="samples per shard file")
    ap.add_argument("--hand-only", type=float, default=0.1,
                    help="share of samples with a hand and no object")
    ap.add_argument("--object-only", type=float, default=0.1,
                    help="share of samples with an object and no hand")
    ap.add_argument("--device", default="auto",
                    help="auto, cpu or cuda[:k]: grasps, rendering and physics (auto: cuda "
                         "where a GPU is visible)")
    ap.add_argument("--backend", default="auto",
                    help="physics backend of the verdicts: a registered name (mujoco, warp) or "
                         "auto (mujoco-warp on CUDA, else MuJoCo C)")
    ap.add_argument("--keep-unstable", action="store_true",
                    help="keep grasps that drop the object (flagged by the stored verdict) "
                         "instead of redrawing them")
    ap.add_argument("--contact-sheet", type=Path, default=None,
                    help="also write a PNG of the first 16 samples")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = write_synthetic(args.out, args.n, seed=args.seed, workers=args.workers,
                                  batch_size=args.batch_size, shard_size=args.shard_size,
                                  hand_only=args.hand_only, object_only=args.object_only,
                                  contact_sheet_path=args.contact_sheet, device=args.device,
                                  backend=args.backend, keep_unstable=args.keep_unstable)
    except ValueError as e:
        print(f"hoe-synth: {e}", file=sys.stderr)
        return 2
    print(f"hoe-synth: wrote {summary['samples']} samples to {summary['out']} "
          f"({summary['hand_and_object']} hand+object, {summary['held']} of them held, "
          f"{summary['hand_only']} hand only, {summary['object_only']} object only) in "
          f"{summary['seconds']:.1f} s, "
          f"{summary['samples_per_s']:.1f} samples/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
