"""Warp, loaded on first use, and the glue between Warp launches and torch tensors.

Warp is imported lazily so that the command-line tools and converters, which never launch a
kernel, do not pay for it at start-up. The kernel cache goes to ``WARP_CACHE_PATH`` when set
(the Makefile and CI put it inside the checkout); Warp's own messages are kept to warnings.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import tempfile

import torch

__all__ = ["warp", "launch"]

# What Warp's native start-up prints to the C stderr where no NVIDIA driver is installed, in
# words that say nothing on a machine without a GPU (warp/native/cuda_util.cpp).
_NO_DRIVER = ("Warp CUDA warning: Could not find or load the NVIDIA CUDA driver",)


@contextlib.contextmanager
def _without_native_lines(prefixes: tuple[str, ...]):
    """Capture what native code writes to file descriptor 2 inside the block, then write it
    back less the lines starting with ``prefixes``."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
            kept = [line for line in text.splitlines(keepends=True)
                    if not line.startswith(prefixes)]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


@functools.lru_cache(maxsize=1)
def warp():
    """The initialised ``warp`` module. On a machine where torch sees no CUDA device, Warp's
    "could not find or load the NVIDIA CUDA driver" line is dropped: CPU kernels are all there
    is to run (other native messages still show)."""
    import warp as wp

    wp.config.log_level = 30  # logging.WARNING: no per-module load lines
    quiet = _NO_DRIVER if not torch.cuda.is_available() else ()
    with _without_native_lines(quiet) if quiet else contextlib.nullcontext():
        wp.init()
    return wp


def launch(kernel, dim, inputs, device: torch.device, *, block_dim: int = 256) -> None:
    """Launch ``kernel`` over ``dim`` on the Warp device of ``device``, on torch's current CUDA
    stream there, so that the launch is ordered with the surrounding torch work."""
    wp = warp()
    wp_device = wp.device_from_torch(device)
    stream = None
    if device.type == "cuda":
        stream = wp.stream_from_torch(torch.cuda.current_stream(device))
    wp.launch(kernel, dim=dim, inputs=inputs, device=wp_device, stream=stream,
              block_dim=block_dim)
