"""Reading helpers the dataset parsers share: checked arrays and images, errors as FrameError."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from hoe_train.untrusted import PlainUnpickler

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


def load_pickle(data: bytes, what: str):
    """Unpickle ``data`` (latin1 for Python-2 strings) through
    :class:`~hoe_train.untrusted.PlainUnpickler`: numpy arrays, dtypes, scalars and builtin
    containers only, no dtype with forged flags, no array allocated at a declared shape.

    Raises UnsafePickleError (naming ``what`` and the class) for anything else; other
    exceptions (pickle.UnpicklingError, EOFError, ...) for corrupt bytes.
    """
    return PlainUnpickler(io.BytesIO(data), what).load()
