"""The size rule for input images: the network's square crop is resized to ``IMAGE_SIZE``
(256 px); a short side below :data:`MIN_IMAGE_SIDE` is refused, one below 256 px warned about.
Light (no torch), so that ``hoe-infer --help`` and its input checks start fast."""

from __future__ import annotations

from ..data.schema import IMAGE_SIZE

__all__ = ["IMAGE_SIZE", "MIN_IMAGE_SIDE", "check_image_size"]

# Below 32 px the crop is upsampled more than 8 times to the 256 px input: each source pixel
# covers 2 x 2 cells of the 64 x 64 heatmaps and a hand filling the crop has fingers about
# 3 px wide, so there is nothing left for the network to resolve.
MIN_IMAGE_SIDE = 32


def check_image_size(height: int, width: int, where: str) -> str | None:
    """Raise ValueError naming ``where`` if the square crop ``min(height, width)`` is below
    :data:`MIN_IMAGE_SIDE`; return a warning (the upsampling factor) if it is below
    ``IMAGE_SIZE``, else None."""
    side = min(int(height), int(width))
    if side < MIN_IMAGE_SIDE:
        raise ValueError(f"{where}: {width} x {height} px is too small: the network needs at "
                         f"least {MIN_IMAGE_SIDE} px on the short side (its square crop is "
                         f"resized to {IMAGE_SIZE} x {IMAGE_SIZE})")
    if side < IMAGE_SIZE:
        return (f"{where}: {width} x {height} px: its {side} px crop is upsampled "
                f"{IMAGE_SIZE / side:.3g}x to the network's {IMAGE_SIZE} x {IMAGE_SIZE} input; "
                "the estimate may be poor")
    return None
