"""Ray-cast rendering of the ellipsoid hand and its object (ellipsoid or triangle mesh), the
synthetic images' shading and backgrounds, and crop intrinsics. Warp loads on the first
:func:`render` call only."""

from .raycast_render import (
    RenderOutput,
    backgrounds,
    crop_to_box,
    render,
    shade,
    visible_masks,
)

__all__ = ["RenderOutput", "backgrounds", "crop_to_box", "render", "shade", "visible_masks"]
