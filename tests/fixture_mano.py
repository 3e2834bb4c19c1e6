"""The fake MANO model written as the official MANO_RIGHT.pkl / MANO_LEFT.pkl are.

:func:`dump_chumpy` mirrors the official files' layout (../shared/reference/formats.md, MANO
section): a protocol-2 pickle (Python 2's highest, as the files were written) of a dict whose
``v_template``, ``posedirs`` and ``J`` are ``chumpy.ch.Ch`` objects (the value in their state's
``x``), whose ``shapedirs`` is a ``chumpy.reordering.Select`` (``a.ravel()[idxs]`` reshaped to
``preferred_shape``) and whose ``J_regressor`` is a scipy ``csc_matrix``. chumpy itself is not
needed: stand-in classes are pickled under chumpy's module and class names.
"""

from __future__ import annotations

import pickle
import sys
import types

import numpy as np

__all__ = ["dump_chumpy", "write_official"]


class _FakeCh:
    """Looks like chumpy.ch.Ch to pickle: its state dict keeps the value in 'x'."""

    def __init__(self, x):
        self.x = x
        self._dirty_vars = set()


class _FakeSelect:
    """Looks like chumpy.reordering.Select: value = a.ravel()[idxs].reshape(preferred_shape)."""

    def __init__(self, a, idxs, preferred_shape):
        self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape


def dump_chumpy(raw: dict, path, rng: np.random.Generator) -> None:
    """Pickle ``raw`` (protocol 2, as Python 2 did) with chumpy-classed arrays, then drop chumpy."""
    names = ("chumpy", "chumpy.ch", "chumpy.reordering")
    assert not any(n in sys.modules for n in names)
    mods = {n: types.ModuleType(n) for n in names}
    for cls, mod, name in (
        (_FakeCh, "chumpy.ch", "Ch"),
        (_FakeSelect, "chumpy.reordering", "Select"),
    ):
        cls.__module__, cls.__qualname__, cls.__name__ = mod, name, name
        setattr(mods[mod], name, cls)
    sys.modules.update(mods)
    try:
        out = dict(raw)
        out["v_template"] = _FakeCh(raw["v_template"])
        out["posedirs"] = _FakeCh(raw["posedirs"])
        out["J"] = _FakeCh(raw["J"])
        flat = raw["shapedirs"].ravel()
        perm = rng.permutation(flat.size)  # stored shuffled: only idxs put it back in order
        stored = np.empty_like(flat)
        stored[perm] = flat
        out["shapedirs"] = _FakeSelect(_FakeCh(stored), perm, raw["shapedirs"].shape)
        with open(path, "wb") as f:
            pickle.dump(out, f, protocol=2)
    finally:
        for n in names:
            del sys.modules[n]
        for cls, name in ((_FakeCh, "_FakeCh"), (_FakeSelect, "_FakeSelect")):
            cls.__module__, cls.__qualname__, cls.__name__ = __name__, name, name


def write_official(raw: dict, path, seed: int = 0):
    """``raw`` (e.g. :func:`hoe_train.mano.fake.fake_mano_raw`) in the official layout at
    ``path`` (:func:`dump_chumpy`, shapedirs stored in a permutation drawn from ``seed``);
    returns ``path``."""
    dump_chumpy(raw, path, np.random.default_rng(seed))
    return path
