"""Ray-cast rendering of the ellipsoid hand and its object (ellipsoid or triangle mesh), the
synthetic images' shading and backgrounds, and crop intrinsics. Warp loads on the first
:func:`render` call only."""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "raycast_render": [
            "RenderOutput", "backgrounds", "crop_to_box", "render", "shade", "visible_masks",
        ],
    },
)
