"""Worker processes that die with their parent.

A worker started by ``multiprocessing`` (the "spawn" method of ``hoe-convert`` and
``hoe-refine``, the "forkserver" of ``hoe-synth``) outlives a parent killed by SIGKILL: it runs
on as an orphan, holding the parent's stdout / stderr pipes (so a caller waiting for their end
hangs) and the pipe that keeps multiprocessing's resource tracker alive (so that lingers too).
:func:`die_with_parent`, called first thing in the worker, ends the worker when its parent
ends; once every holder of the tracker's pipe is gone, the tracker reads its end and exits.

Two mechanisms, both armed where available:

- Linux: the kernel kills the worker (``prctl(PR_SET_PDEATHSIG, SIGKILL)``) when the process
  that forked it dies: immediate, even while the worker is busy in C code. That is the parent
  itself with "spawn". The kernel ties this to the *thread* that started the worker, so start
  workers from a thread that lives as long as the parent (the main thread; ProcessPoolExecutor
  with "spawn" starts them in ``submit``'s thread).
- Any platform: a daemon thread waits on multiprocessing's parent sentinel (a pipe only the
  parent holds open) and exits the worker when it closes. This covers "forkserver" workers,
  whose OS parent is the fork server: it only exits once every worker has let go of its
  pipe, so the kernel signal alone would never come.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int | None = None) -> None:
    """End this process when its parent process ends (module docstring).

    If the parent died before the guard was armed (the race between the start and this
    call), the process exits at once with status 1: for a multiprocessing worker when its
    parent sentinel (a pipe the parent holds open while it lives) is closed; with
    ``parent_pid`` given, when ``os.getppid()`` is no longer that pid.
    Raises OSError when the kernel refuses the request.
    """
    parent = multiprocessing.parent_process()
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    if parent is not None and parent.sentinel is not None:
        from multiprocessing.connection import wait

        def watch(sentinel=parent.sentinel) -> None:
            wait([sentinel])  # readable only once the parent's end is closed
            os._exit(1)

        threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
    if parent_pid is not None:
        gone = os.getppid() != parent_pid
    else:
        gone = parent is not None and not parent.is_alive()
    if gone:  # already orphaned: the signal will never come
        os._exit(1)
