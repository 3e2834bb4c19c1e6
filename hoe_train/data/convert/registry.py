"""One parser per dataset behind one registry (``hoe-convert NAME``).

A parser subclasses :class:`DatasetParser`, sets ``name`` and ``layout`` (what its root holds),
and is registered with :func:`register`. It is constructed with the dataset root (checked at
once: a wrong root raises :class:`~.frame.DatasetRootError` saying what was expected, from
:meth:`DatasetParser.root_error`), lists its frames cheaply and in a stable order with
:meth:`DatasetParser.frame_ids` (a root where it lists none is refused the same way by the
conversion), and reads one with :meth:`DatasetParser.load`. ``load`` runs in worker
processes, so a parser holds only picklable state (paths, small tables) and opens files per
call.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

from .frame import DatasetRootError, Frame

__all__ = ["DatasetParser", "available", "dataset_path", "get_parser", "register"]

# name -> module that registers it; imported on first use so that `hoe-convert --help` and one
# dataset's conversion do not import every parser.
_MODULES = {
    "freihand": "hoe_train.data.convert.freihand",
    "dexycb": "hoe_train.data.convert.dexycb",
    "ho3d": "hoe_train.data.convert.ho3d",
    "contactpose": "hoe_train.data.convert.contactpose",
    "grab": "hoe_train.data.convert.grab",
    "obman": "hoe_train.data.convert.obman",
}
_REGISTRY: dict[str, type[DatasetParser]] = {}


def dataset_path(path: str | Path | None) -> Path | None:
    """``path`` made absolute and resolved (None stays None): what a parser keeps of its root
    and path options, so that the paths it puts in samples (``object_mesh``) work from any
    working directory."""
    return None if path is None else Path(path).expanduser().resolve()


class DatasetParser(ABC):
    """Reads one dataset into :class:`~.frame.Frame` objects (camera frame, OpenCV, metres).

    root: the dataset's top folder as the user downloaded it. split: the dataset's split name
    (each parser documents its own; "train" where it has one). Options are parser-specific
    keywords after ``split`` (each parser documents them; ``hoe-convert NAME --help-options``
    lists them with their defaults, ``-o KEY=VALUE`` sets them); unknown ones raise TypeError.

    A parser that leaves things out while listing frames (ContactPose's cameras without
    extracted images, GRAB's sequences without contact) records them in ``self.skipped``
    ({what: reason}, filled by :meth:`frame_ids`); the conversion reports and records them.

    ``fix_left_shapedirs``: whether the dataset's left-hand annotations were made with the
    *fixed* MANO_LEFT (``shapedirs[:, 0, :] *= -1``, :func:`hoe_train.mano.load_mano`); the CLI
    loads the left model accordingly (``--[no-]fix-left-shapedirs`` overrides). DexYCB and the
    datasets annotated with manopth or MANO's own code used the raw MANO_LEFT; none of the
    parsers here is known to have used the fixed one (ContactPose: raw as far as known; GRAB:
    per-subject templates, no betas, so shapedirs never enter; FreiHAND, HO3D, ObMan: right
    hands only), so all keep False. Set True on a parser whose annotations used the fix.
    """

    name: ClassVar[str] = ""
    # What the root holds, one line for messages, the root written ROOT and the split {split}
    # ("ROOT/{split}/SEQ/meta/%04d.pkl, ..."); :meth:`expected_layout` fills them in.
    layout: ClassVar[str] = ""
    splits: ClassVar[tuple[str, ...]] = ("train",)
    fix_left_shapedirs: ClassVar[bool] = False

    def __init__(self, root: str | Path, *, split: str = "train"):
        self.root = dataset_path(root)
        if split not in self.splits:
            raise ValueError(f"{self.name}: unknown split {split!r}; expected one of "
                             f"{', '.join(self.splits)}")
        self.split = split
        if not self.root.is_dir():
            raise self.root_error(f"dataset root {self.root} is not a folder")
        self.check_root()

    def expected_layout(self) -> str:
        """``layout`` with this parser's root and split filled in."""
        return (self.layout.replace("{split}", self.split).replace("ROOT", str(self.root))
                or "a root this parser accepts (it declares no layout)")

    def root_error(self, problem: str) -> DatasetRootError:
        """The error for a root that is not this dataset: ``"NAME: PROBLEM; expected LAYOUT"``
        (``problem`` says what was not found, :meth:`expected_layout` what should be there)."""
        return DatasetRootError(f"{self.name}: {problem}; expected {self.expected_layout()}")

    @abstractmethod
    def check_root(self) -> None:
        """Raise :meth:`root_error` unless ``self.root`` holds this dataset; the problem names
        the file or folder that was expected and not found. Cheap: it runs at construction."""

    @abstractmethod
    def frame_ids(self) -> list[str]:
        """Every frame of the split, in a stable order (the same list on every run)."""

    @abstractmethod
    def load(self, frame_id: str) -> Frame:
        """The frame ``frame_id``; raises :class:`~.frame.FrameError` naming the file and key."""


def register(cls: type[DatasetParser]) -> type[DatasetParser]:
    """Class decorator: make ``cls`` available as ``hoe-convert cls.name``."""
    if not cls.name or not cls.layout:
        raise ValueError(f"{cls.__qualname__} must set a name and a layout (what its root "
                         "holds) to be registered")
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a dataset parser named {cls.name!r} is already registered "
                         f"({_REGISTRY[cls.name].__qualname__})")
    _REGISTRY[cls.name] = cls
    return cls


def available() -> tuple[str, ...]:
    """The dataset names ``hoe-convert`` accepts."""
    return tuple(sorted(set(_MODULES) | set(_REGISTRY)))


def get_parser(name: str) -> type[DatasetParser]:
    """The parser class registered as ``name`` (importing its module on first use)."""
    key = name.lower()
    if key not in _REGISTRY and key in _MODULES:
        importlib.import_module(_MODULES[key])
    if key not in _REGISTRY:
        raise KeyError(f"unknown dataset {name!r}; expected one of {', '.join(available())}")
    return _REGISTRY[key]


