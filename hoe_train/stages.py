"""Named stages of a job: ranges for ``torch.profiler`` and wall times for listeners.

    with stage("synth.render"):
        ...

Inside a ``torch.profiler`` session each stage is a named range (``record_function``); a
listener added with :func:`listen` gets ``(name, seconds)`` as each stage ends, so a benchmark
can print where the time goes while a job runs (``bench/synth.py --stages``). Stages nest: an
outer stage's seconds include its inner ones'. The seconds are host wall time: device work
shows up where the host waits for it (a copy of results to the host). With no profiler and no
listener a stage costs about a microsecond.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

__all__ = ["stage", "listen"]

_listeners: list[Callable[[str, float], None]] = []


@contextlib.contextmanager
def listen(fn: Callable[[str, float], None]) -> Iterator[None]:
    """Call ``fn(name, seconds)`` at the end of every stage of this process while inside."""
    _listeners.append(fn)
    try:
        yield
    finally:
        _listeners.remove(fn)


@contextlib.contextmanager
def stage(name: str) -> Iterator[None]:
    """The block as the stage ``name`` (see the module docstring)."""
    import torch

    with torch.profiler.record_function(name):
        if not _listeners:
            yield
            return
        t0 = time.perf_counter()
        try:
            yield
        finally:
            seconds = time.perf_counter() - t0
            for fn in list(_listeners):
                fn(name, seconds)
