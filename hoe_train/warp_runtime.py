"""Warp, loaded on first use, and the glue between Warp launches and torch tensors.

Warp is imported lazily so that the command-line tools and converters, which never launch a
kernel, do not pay for it at start-up. The kernel cache goes to ``WARP_CACHE_PATH`` when set
(the Makefile and CI put it inside the checkout); Warp's own messages are kept to warnings.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["warp", "launch"]


@functools.lru_cache(maxsize=1)
def warp():
    """The initialised ``warp`` module."""
    import warp as wp

    wp.config.log_level = 30  # logging.WARNING: no per-module load lines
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
