"""Reading helpers the dataset parsers share: checked arrays and images, errors as FrameError."""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from hoe_train.mano.loader import UnsafePickleError, plain_pickle_global

from .frame import FrameError


class FileProblem(Exception):
    """A problem in one file (``path``, ``key``, message) found by a helper that does not know
    the frame; the parser turns it into a :class:`FrameError` naming the frame."""

    def __init__(self, path, key, message):
        super().__init__(message)
        self.path, self.key = path, key


def numeric_array(value, path: Path, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``, else FileProblem naming file and key."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FileProblem(path, key, f"expected a numeric array of shape {shape}") from None
    if a.shape != shape:
        raise FileProblem(path, key, f"expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise FileProblem(path, key, "holds NaN or infinite values")
    return a


def checked_array(frame_id: str, path: Path, key: str, value, shape: tuple[int, ...]
                  ) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``, else FrameError naming file and key."""
    try:
        return numeric_array(value, path, key, shape)
    except FileProblem as e:
        raise FrameError(frame_id, str(e), path=path, key=key) from None


def read_image(frame_id: str, path: Path, mode: str = "RGB") -> np.ndarray:
    """An image file as uint8 in PIL ``mode`` ("RGB": (H, W, 3), "L": (H, W)), else FrameError
    naming the file (missing, truncated or not an image)."""
    if not path.is_file():
        raise FrameError(frame_id, "image file is missing", path=path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert(mode), dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as e:  # PIL's errors for truncated / bad data
        raise FrameError(frame_id, f"cannot decode the image ({e})", path=path) from None


class _SafeUnpickler(pickle.Unpickler):
    """Resolves what :func:`~hoe_train.mano.loader.plain_pickle_global` allows (numpy arrays,
    dtypes, scalars, inert builtins): the MANO loader's whitelist; refuses every other class."""

    def __init__(self, file, what: str):
        super().__init__(file, encoding="latin1")
        self._what = what

    def find_class(self, module: str, name: str):
        hit = plain_pickle_global(module, name)
        if hit is not None:
            return hit
        raise UnsafePickleError(f"{self._what}: refusing to load {module}.{name} (only numpy "
                                "arrays and plain containers may appear in a dataset pickle)")


def load_pickle(data: bytes, what: str):
    """Unpickle ``data`` (latin1 for Python-2 strings) through the whitelist above.

    Raises UnsafePickleError (naming ``what`` and the class) for anything but numpy arrays,
    dtypes, scalars and builtin containers; other exceptions for corrupt bytes.
    """
    return _SafeUnpickler(io.BytesIO(data), what).load()
