"""A contact sheet of canonical samples: images with their masks and 2D joints drawn on, so a
person can look at the data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from ..atomic import atomic_open
from .schema import FLAGS

__all__ = ["contact_sheet"]

# OpenPose bones (parent, child) of the 21 joints, drawn as the skeleton.
_BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10),
          (10, 11), (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19),
          (19, 20)]
_FINGER_COLOURS = [(255, 64, 64), (255, 200, 0), (64, 220, 64), (0, 180, 255), (200, 80, 255)]


def _tile(sample: dict) -> Image.Image:
    img = sample["image"].astype(np.float32)
    has = sample["has"]
    for flag, field, colour in (("hand_mask", "hand_mask", (255, 0, 0)),
                                ("object_mask", "object_mask", (0, 90, 255))):
        if has[FLAGS.index(flag)]:
            m = sample[field][..., None]
            img = np.where(m, 0.65 * img + 0.35 * np.array(colour), img)
    tile = Image.fromarray(img.clip(0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(tile)
    if has[FLAGS.index("hand_2d")]:
        uv = sample["joints_2d"]
        for n, (a, b) in enumerate(_BONES):
            draw.line([tuple(uv[a]), tuple(uv[b])], fill=_FINGER_COLOURS[n // 4], width=2)
        for u, v in uv:
            draw.ellipse([u - 2, v - 2, u + 2, v + 2], fill=(255, 255, 255))
    if has[FLAGS.index("object_pose")]:
        u, v = sample["object_centre_2d"]
        draw.line([u - 5, v, u + 5, v], fill=(0, 255, 255), width=2)
        draw.line([u, v - 5, u, v + 5], fill=(0, 255, 255), width=2)
    draw.text((4, 2), str(sample["sample_id"])[-16:], fill=(255, 255, 255))
    return tile


def contact_sheet(samples, path, *, columns: int = 4) -> Path:
    """Write a PNG grid of ``samples`` (canonical sample dicts) to ``path``; red: hand mask,
    blue: object mask, coloured skeleton: 2D joints, cyan cross: object centre."""
    samples = list(samples)
    if not samples:
        raise ValueError("contact_sheet: no samples to draw")
    tiles = [_tile(s) for s in samples]
    w, h = tiles[0].size
    rows = (len(tiles) + columns - 1) // columns
    sheet = Image.new("RGB", (columns * w, rows * h), (30, 30, 30))
    for n, t in enumerate(tiles):
        sheet.paste(t, ((n % columns) * w, (n // columns) * h))
    path = Path(path)
    with atomic_open(path, "wb") as f:
        sheet.save(f, format="PNG")
    return path
