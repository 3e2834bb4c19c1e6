"""Constant tensors made once per device, and traced through by ``torch.compile``.

A tensor built from Python or numpy data on a GPU is a blocking host-to-device copy, which
waits for the stream to drain; inside a training step that stops the host from queueing kernels
ahead of the device. So the constants of the hot paths (pair weights, index tensors, joint
limits, normalisation statistics) are built once per (arguments, device) and shared. Under
``torch.compile`` the cache is bypassed and the builder is traced instead (Dynamo would trace
through ``functools.lru_cache`` anyway, with a warning); the compiler folds it into a constant.

Shared tensors are read-only by contract: a caller that needs to modify one clones it.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["constant_cache"]


def constant_cache(maxsize: int = 16):
    """Decorator: ``functools.lru_cache(maxsize)`` of a builder of constant tensors (hashable
    arguments, e.g. sizes, dtypes and a ``torch.device``), called directly while
    ``torch.compile`` traces."""
    def wrap(build):
        cached = functools.lru_cache(maxsize=maxsize)(build)

        @functools.wraps(build)
        def call(*args, **kwargs):
            if torch.compiler.is_compiling():
                return build(*args, **kwargs)
            return cached(*args, **kwargs)

        call.cache_clear = cached.cache_clear
        return call
    return wrap
