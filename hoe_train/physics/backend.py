"""The contract of a physics backend, and the registry that names them.

A backend simulates W rollouts of T steps of one or more scenes (paper Sec. 3.2) and returns a
:class:`~hoe_train.physics.rollout.RolloutResult`; the sampler, the metrics and every entry
point reach a backend only through this contract and :func:`make_backend`, so a new engine is
one class and one :func:`register_backend` call (the pattern of Newton's ``SolverBase``).

    backend = make_backend("mujoco", PhysicsConfig(), threads=2)
    result = backend.rollout(scenes, vartheta, translation, steps=120, scene_index=idx)

Registered here: "mujoco" (MuJoCo C, CPU threads), "warp" (mujoco-warp, a Warp device, CUDA
or CPU) and "pybullet" (PyBullet, the seed paper's engine, one CPU thread). Entries are import
paths, so naming them imports no engine; ``tests/test_backend_contract.py`` runs one suite over
every registered backend.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

if TYPE_CHECKING:  # numpy only; torch and the engines stay out of this module's import
    import numpy as np

    from .config import PhysicsConfig
    from .rollout import RolloutResult
    from .scene import Scene

__all__ = ["Backend", "CapacityError", "register_backend", "backend_class", "backend_names",
           "make_backend", "resolve_backend", "visible_cuda_count", "AUTO"]

AUTO = "auto"  # mujoco-warp on CUDA where a GPU is visible, else MuJoCo C


class CapacityError(RuntimeError):
    """A backend ran out of preallocated room (contacts, constraint rows) for some worlds, so
    their results would be wrong. ``scenes``: (index into the ``scenes`` argument, name) of each
    scene whose worlds overflowed."""

    def __init__(self, message: str, scenes: Sequence[tuple[int, str]] = ()):
        super().__init__(message)
        self.scenes = list(scenes)


class Backend(abc.ABC):
    """What every physics backend provides.

    Class attributes: ``name`` (its registry name); ``threaded`` (it runs on CPU threads and
    takes ``threads``); ``uses_devices`` (it runs on a Warp/CUDA device and takes ``device``,
    so worker processes can be spread over GPUs); neither: it runs on one CPU thread and takes
    no placement; ``ignored_settings`` (the :class:`~hoe_train.physics.config.PhysicsConfig`
    fields the engine has no counterpart for: they do not change its results; the class
    docstring says what it does instead). Instance attributes: ``config`` (the
    :class:`~hoe_train.physics.config.PhysicsConfig` it simulates); ``device`` (where it runs,
    e.g. "cpu", "cuda:0"); ``deterministic`` (True: a repeated call with the same arguments
    returns bit-identical results, and a world's result does not depend on the other worlds of
    the batch).
    """

    name: ClassVar[str]
    threaded: ClassVar[bool] = False
    uses_devices: ClassVar[bool] = False
    ignored_settings: ClassVar[tuple[str, ...]] = ()
    config: PhysicsConfig
    device: str

    @property
    @abc.abstractmethod
    def deterministic(self) -> bool:
        """Bit-identical repeats, worlds independent of each other (see the class)."""

    @abc.abstractmethod
    def rollout(self, scenes: Sequence[Scene], vartheta: np.ndarray, translation: np.ndarray,
                steps: int, *, scene_index: np.ndarray | None = None,
                reset_distance: float = 0.1, reset_angle: float = 0.3 * 3.141592653589793,
                record_contacts: Sequence[int] | bool = False) -> RolloutResult:
        """W rollouts of ``steps`` steps of the scene frame (camera axes, palm at the origin).

        scenes: one DoF form; vartheta (W, 3 + dof) [rad]; translation (W, 3) [m]; scene_index
        (W,) int into ``scenes`` (default: every world of ``scenes[0]``); reset_distance [m] and
        reset_angle [rad]: the reset rule of paper Sec. 3.2. record_contacts: the worlds whose
        every contact of every step the result's ``contact_records`` holds (True: all; False:
        none, ``contact_records`` None; ``rollout.recorded_worlds`` checks it); recording
        changes no other field. Raises ValueError naming a bad argument
        (``rollout.check_batch``), ValueError naming the scene for a scene the engine cannot
        compile, and :class:`CapacityError` naming the scenes whose worlds overflowed.
        """

    def prepare(self, scenes: Sequence[Scene], worlds: int = 1) -> None:  # noqa: B027
        """Optional: get ready for rollouts of up to ``worlds`` worlds of scenes like
        ``scenes`` (their objects, with any hand and pose), e.g. build once what such rollouts
        can share on a device. Changes no result; engines without such state ignore it."""

    def close(self) -> None:  # noqa: B027 - optional: engines with device state override it
        """Free what the backend holds (device memory, threads); it may not be used after."""


_REGISTRY: dict[str, str | type[Backend]] = {
    "mujoco": "hoe_train.physics.backend_mujoco:MujocoBackend",
    "warp": "hoe_train.physics.backend_warp:WarpBackend",
    "pybullet": "hoe_train.physics.backend_pybullet:PybulletBackend",
}


def register_backend(name: str, cls: str | type[Backend]) -> None:
    """Register ``cls`` (a :class:`Backend` subclass, or its "module:Class" path, imported on
    first use) as ``name``; raises ValueError for a taken or reserved name."""
    if not (isinstance(name, str) and name.isidentifier()) or name == AUTO:
        raise ValueError(f"register_backend: name must be an identifier other than {AUTO!r}, "
                         f"got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"register_backend: {name!r} is already registered")
    if not isinstance(cls, str) and not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise ValueError(f"register_backend: {name!r} must be a Backend subclass or a "
                         f"'module:Class' path, got {cls!r}")
    _REGISTRY[name] = cls


def backend_names() -> tuple[str, ...]:
    """The registered names (no engine imported)."""
    return tuple(_REGISTRY)


def backend_class(name: str) -> type[Backend]:
    """The class registered as ``name``; raises ValueError listing the names for another."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown physics backend {name!r}; registered: "
                         f"{', '.join(_REGISTRY)} (or {AUTO!r})")
    entry = _REGISTRY[name]
    if isinstance(entry, str):
        module, _, attr = entry.partition(":")
        entry = getattr(importlib.import_module(module), attr)
        if not (isinstance(entry, type) and issubclass(entry, Backend)):
            raise TypeError(f"physics backend {name!r}: {_REGISTRY[name]} is not a Backend")
        _REGISTRY[name] = entry
    return entry


def visible_cuda_count() -> int:
    """The CUDA devices torch sees (0 without CUDA); creates no CUDA context."""
    import torch

    return int(torch.cuda.device_count()) if torch.cuda.is_available() else 0


def resolve_backend(name: str, device: str | None = None) -> tuple[str, str | None]:
    """(registered name, device) for ``name``, resolving "auto": "warp" on "cuda" where a GPU
    is visible (or ``device`` names one), else "mujoco" (and ``device`` left as given)."""
    if name != AUTO:
        backend_class(name)  # an unknown name fails here, listing the registered ones
        return name, device
    if device is not None and device.strip().lower() == "cpu":
        return "mujoco", None
    if device is not None or visible_cuda_count() > 0:
        return "warp", device or "cuda"
    return "mujoco", None


def make_backend(name: str, config: PhysicsConfig | None = None, *, device: str | None = None,
                 threads: int | None = None) -> Backend:
    """An instance of the backend ``name`` ("auto": :func:`resolve_backend`) simulating
    ``config``. ``threads`` goes to a threaded backend and ``device`` to a device backend;
    ``device="cpu"`` is accepted by every CPU backend; anything else given to a backend that
    does not take it is a ValueError naming the option."""
    name, device = resolve_backend(name, device)
    cls = backend_class(name)
    kwargs: dict = {}
    if threads is not None:
        if not cls.threaded:
            where = "a device" if cls.uses_devices else "one CPU thread"
            raise ValueError(f"threads={threads!r}: the {name!r} backend runs on {where}, not "
                             "CPU threads")
        kwargs["threads"] = threads
    if device is not None and not (not cls.uses_devices and device.strip().lower() == "cpu"):
        if not cls.uses_devices:
            where = "CPU threads (give threads)" if cls.threaded else "one CPU thread"
            raise ValueError(f"device={device!r}: the {name!r} backend runs on {where}")
        kwargs["device"] = device
    return cls(config, **kwargs)
