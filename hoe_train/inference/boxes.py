"""Hand boxes for ``hoe-infer``: the ``--bbox`` string, the ``--bboxes`` JSON and their checks.

A box is ``(x0, y0, x1, y1)`` [px] in the input image's continuous pixel coordinates, OpenCV
centres (pixel (u, v) is centred on the integers and spans u - 0.5 .. u + 0.5, so a mask over
columns i0..i1 has x0 = i0 - 0.5, x1 = i1 + 0.5): the box around the hand and the object it
holds, as a hand detector gives it (a detector's corner-origin box is half a pixel off, which
does not matter at the crop's scale). The crop it gives is the square of side ``margin`` x its
longer side centred on it (:mod:`hoe_train.inference.predict`).

The ``--bboxes`` JSON is an object mapping an image (its path as given on the command line, its
absolute path or its file name, tried in that order) to ``[x0, y0, x1, y1]``, to ``null``
(centre crop) or to an object ``{"bbox": [...] or null, "K": [[fx, 0, cx], [0, fy, cy],
[0, 0, 1]]}`` (K optional: that image's intrinsics [px]); a top-level ``"images"`` object of such
entries is read instead (``hoe-export-images`` writes ``images.json`` so). Light (no torch).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .image_size import IMAGE_SIZE, MIN_IMAGE_SIDE

__all__ = ["BoxError", "parse_bbox", "check_box", "read_bboxes", "lookup"]


class BoxError(ValueError):
    """A bad box, box file or entry; the message names it and what was expected."""


def _box(values, where: str) -> tuple[float, float, float, float]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__") or len(values) != 4:
        raise BoxError(f"{where}: a box is 4 numbers x0, y0, x1, y1 [px], got {values!r}")
    try:
        box = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise BoxError(f"{where}: a box is 4 numbers x0, y0, x1, y1 [px], got {values!r}") \
            from None
    if any(isinstance(v, bool) for v in values) or not all(math.isfinite(v) for v in box):
        raise BoxError(f"{where}: a box is 4 finite numbers x0, y0, x1, y1 [px], got "
                       f"{values!r}")
    x0, y0, x1, y1 = box
    if not (x1 > x0 and y1 > y0):
        raise BoxError(f"{where}: box {list(box)} must have x1 > x0 and y1 > y0 (x0, y0 the "
                       "top-left corner, x1, y1 the bottom-right) [px]")
    return box


def parse_bbox(text: str) -> tuple[float, float, float, float]:
    """``"x0,y0,x1,y1"`` [px] -> the box; :class:`BoxError` naming the text otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise BoxError(f"--bbox {text!r}: expected 4 comma-separated numbers x0,y0,x1,y1 [px]")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise BoxError(f"--bbox {text!r}: expected 4 comma-separated numbers x0,y0,x1,y1 "
                       "[px]") from None
    return _box(values, f"--bbox {text!r}")


def check_box(box, width: int, height: int, margin: float,
              where: str) -> tuple[tuple[float, float, float, float], str | None]:
    """(the box as 4 floats, a warning or None) for a box of a ``width`` x ``height`` image;
    :class:`BoxError` naming ``where`` for a malformed box, one outside the image, or one
    whose crop (``margin`` x its longer side) is under :data:`MIN_IMAGE_SIDE`; the warning
    says that a crop under ``IMAGE_SIZE`` px is upsampled."""
    x0, y0, x1, y1 = b = _box(box, where)
    if not (x1 > -0.5 and x0 < width - 0.5 and y1 > -0.5 and y0 < height - 0.5):
        raise BoxError(f"{where}: box {list(b)} is outside the {width} x {height} px image "
                       f"(x in -0.5 .. {width - 0.5}, y in -0.5 .. {height - 0.5}: pixel "
                       "coordinates of this image?)")
    side = margin * max(x1 - x0, y1 - y0)
    if side < MIN_IMAGE_SIDE:
        raise BoxError(f"{where}: box {list(b)} is too small: its crop ({margin:g} x its longer "
                       f"side, {side:.3g} px) is under the network's minimum of "
                       f"{MIN_IMAGE_SIDE} px")
    if side < IMAGE_SIZE:
        return b, (f"{where}: box {list(b)}: its {side:.3g} px crop is upsampled "
                   f"{IMAGE_SIZE / side:.3g}x to the network's {IMAGE_SIZE} x {IMAGE_SIZE} "
                   "input; the estimate may be poor")
    return b, None


def _intrinsics(k, where: str) -> list[list[float]]:
    try:
        rows = [[float(v) for v in row] for row in k]
    except (TypeError, ValueError):
        rows = None
    if (rows is None or len(rows) != 3 or any(len(r) != 3 for r in rows)
            or not all(math.isfinite(v) for r in rows for v in r)
            or not (rows[0][0] > 0 and rows[1][1] > 0) or rows[2] != [0.0, 0.0, 1.0]):
        raise BoxError(f"{where}: K must be a 3 x 3 pinhole matrix [[fx, s, cx], [0, fy, cy], "
                       f"[0, 0, 1]] with fx, fy > 0 [px], got {k!r}")
    return rows


def read_bboxes(path) -> dict[str, dict]:
    """The ``--bboxes`` file (layout: module docstring) -> ``{key: {"bbox": box or None, "K":
    3 x 3 list or None}}``; :class:`BoxError` naming the file and the key for an unreadable
    file, bad JSON, or an entry that is not a box, null or ``{"bbox": ..., "K": ...}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BoxError(f"{path}: unreadable ({exc.strerror or exc})") from exc
    except ValueError as exc:  # JSON or UTF-8
        raise BoxError(f"{path}: not valid JSON ({exc})") from exc
    if isinstance(data, dict) and isinstance(data.get("images"), dict):
        data = data["images"]
    if not isinstance(data, dict):
        raise BoxError(f"{path}: expected a JSON object mapping image path or file name to "
                       f"[x0, y0, x1, y1], got {type(data).__name__}")
    out = {}
    for key, entry in data.items():
        where = f"{path}: entry {key!r}"
        k = None
        if isinstance(entry, dict):
            if "bbox" not in entry:
                raise BoxError(f"{where}: an object entry needs a 'bbox' key ([x0, y0, x1, y1] "
                               "or null)")
            if entry.get("K") is not None:
                k = _intrinsics(entry["K"], where)
            entry = entry["bbox"]
        out[key] = {"bbox": None if entry is None else _box(entry, where), "K": k}
    return out


def lookup(boxes: dict[str, dict], image: Path, source: str) -> dict:
    """The entry of ``image`` in :func:`read_bboxes`' dict: by its path as given, its absolute
    path, then its file name; :class:`BoxError` naming the image and ``source`` (the file) if
    none matches."""
    for key in (str(image), str(Path(image).resolve()), Path(image).name):
        if key in boxes:
            return boxes[key]
    raise BoxError(f"{image}: no entry in {source} (looked up as {str(image)!r}, "
                   f"{str(Path(image).resolve())!r} and {Path(image).name!r})")
