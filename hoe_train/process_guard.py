"""Worker processes that die with their parent.

A worker started by ``multiprocessing`` (the "spawn" method, as ``hoe-convert`` and
``hoe-refine`` use) outlives a parent killed by SIGKILL: it runs on as an orphan, holding the
parent's stdout / stderr pipes (so a caller waiting for their end hangs) and the pipe that keeps
multiprocessing's resource tracker alive (so that lingers too). :func:`die_with_parent`, called
first thing in the worker, ends the worker when its parent ends; once every holder of the
tracker's pipe is gone, the tracker reads its end and exits by itself.

On Linux it asks the kernel (``prctl(PR_SET_PDEATHSIG, SIGKILL)``) to kill the worker when the
parent dies: immediate, even while the worker is busy in C code. The kernel ties this to the
parent *thread* that started the worker, so start workers from a thread that lives as long as
the parent (the main thread; ProcessPoolExecutor with "spawn" starts them in ``submit``'s
thread). Elsewhere a daemon thread waits on multiprocessing's parent sentinel and exits the
worker when it closes.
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

    parent_pid: the pid of the process that started this one; default multiprocessing's
    ``parent_process()`` (set by the parent at start, so right even when the parent is already
    gone), else ``os.getppid()``. If the parent died before the guard was armed (the race
    between the start and this call), the process exits at once with status 1.
    Raises OSError when the kernel refuses the request.
    """
    parent = multiprocessing.parent_process()
    if parent_pid is None:
        parent_pid = parent.pid if parent is not None else os.getppid()
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    elif parent is not None and parent.sentinel is not None:
        from multiprocessing.connection import wait

        def watch(sentinel=parent.sentinel) -> None:
            wait([sentinel])
            os._exit(1)

        threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
    if os.getppid() != parent_pid:  # already orphaned: the signal will never come
        os._exit(1)
