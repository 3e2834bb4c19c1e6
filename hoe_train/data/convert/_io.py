"""Reading helpers the dataset parsers share: checked arrays and images, errors as FrameError."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from .frame import FrameError


def checked_array(frame_id: str, path: Path, key: str, value, shape: tuple[int, ...]
                  ) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``, else FrameError naming file and key."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError(frame_id, f"expected a numeric array of shape {shape}", path=path,
                         key=key) from None
    if a.shape != shape:
        raise FrameError(frame_id, f"expected shape {shape}, got {a.shape}", path=path, key=key)
    if not np.isfinite(a).all():
        raise FrameError(frame_id, "holds NaN or infinite values", path=path, key=key)
    return a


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
