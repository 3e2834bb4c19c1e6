"""Resampling a full camera image (and its masks) into the square hand-object crop.

The crop's geometry comes from :func:`hoe_train.render.crop_to_box`: ``K_crop`` and the 2x3
affine ``A`` taking full-image pixel coordinates to crop pixel coordinates (OpenCV pixel
centres: pixel (row v, column u) has its centre at integer (u, v)). A point that projects to
``p`` with ``K`` projects to ``A [p; 1]`` with ``K_crop``, so resampling the image through
``A`` gives the picture a camera with intrinsics ``K_crop`` would take.

Crop pixel ``q`` takes the full image at ``A2^-1 (q - a)`` (``A = [A2 | a]``): bilinear for
colour images, nearest for masks. Inside the image (within half a pixel of the outer pixel
centres) the border pixels are extended; farther out the crop is black / False. Torch's
``grid_sample`` does the sampling, so there is no OpenCV dependency. No prefilter in
:func:`crop_image` (the converters' crops; hand-object boxes in the datasets are 100-500 px
across, so a crop is rarely shrunk much): :func:`crop_planes` with ``antialias`` box-filters
the source first where the crop shrinks it by 2x or more (``hoe-infer`` on large photos).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["crop_image", "crop_mask", "crop_planes", "source_coordinates"]


def _affine(affine) -> np.ndarray:
    a = np.asarray(affine.detach().cpu().numpy() if torch.is_tensor(affine) else affine,
                   dtype=np.float64)
    if a.shape != (2, 3) or not np.isfinite(a).all():
        raise ValueError(f"affine must be a finite (2, 3) matrix, got shape {a.shape}")
    if abs(np.linalg.det(a[:, :2])) < 1e-12:
        raise ValueError(f"affine is singular: {a.tolist()}")
    return a


def source_coordinates(affine, size: int) -> np.ndarray:
    """Full-image pixel coordinates (size, size, 2) [px] (u, v) of each crop pixel centre.

    affine (2, 3): full-image to crop pixels, as :func:`~hoe_train.render.crop_to_box` returns.
    """
    a = _affine(affine)
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    j = np.arange(int(size), dtype=np.float64)
    q = np.stack(np.meshgrid(j, j, indexing="xy"), -1)  # (size, size, 2): (u', v')
    return (q - a[:, 2]) @ np.linalg.inv(a[:, :2]).T


def _sample(planes: torch.Tensor, affine, size: int, mode: str) -> tuple[torch.Tensor,
                                                                           torch.Tensor]:
    """planes (C, H, W) float64 -> (C, size, size) sampled with border padding, and the
    (size, size) bool of crop pixels whose source lies on the image (within half a pixel)."""
    _, H, W = planes.shape
    src = torch.from_numpy(source_coordinates(affine, size))
    u, v = src[..., 0], src[..., 1]
    # align_corners=False: normalised -1 / +1 are the outer pixel edges, so pixel centre u
    # sits at (2u + 1) / W - 1, for every image size.
    grid = torch.stack(((2 * u + 1) / W - 1, (2 * v + 1) / H - 1), -1)[None].to(planes)
    out = F.grid_sample(planes[None], grid, mode=mode, padding_mode="border",
                        align_corners=False)[0]
    inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    return out, inside


def crop_planes(planes: torch.Tensor, affine, size: int = 256, *,
                antialias: bool = False) -> torch.Tensor:
    """Bilinear crop of float planes (C, H, W) -> (C, size, size), zero outside the image.

    affine (2, 3): full-image to crop pixel coordinates (OpenCV centres). ``antialias``: where
    the crop shrinks the image by ``f = 1 / scale >= 2``, average each source pixel's odd
    (2 r + 1)-pixel square first (``r = floor(f / 2)``, a centred filter: no pixel moves), as
    an area resize would. Only the source window the crop reads is filtered, which gives the
    same result as filtering the whole image."""
    a = _affine(affine)
    if antialias:
        r = int(np.floor(0.5 / np.sqrt(abs(np.linalg.det(a[:, :2])))))
        if r >= 1:
            _, H, W = planes.shape
            src = source_coordinates(a, size).reshape(-1, 2)
            # Bilinear taps reach floor(u) .. floor(u) + 1, the filter r further; the window is
            # cut only at the image's edges, so "inside" below is the image's own test.
            x0, y0 = np.maximum(np.floor(src.min(0)).astype(int) - r - 1, 0)
            x1, y1 = np.minimum(np.floor(src.max(0)).astype(int) + r + 2, (W, H))
            if x0 >= x1 or y0 >= y1:  # the crop misses the image
                return planes.new_zeros((planes.shape[0], int(size), int(size)))
            planes = F.avg_pool2d(planes[None, :, y0:y1, x0:x1], 2 * r + 1, stride=1,
                                  padding=r, count_include_pad=False)[0]
            a = a.copy()  # the window's pixel (0, 0) is the image's (x0, y0)
            a[:, 2] += a[:, :2] @ np.array([x0, y0], np.float64)
    out, inside = _sample(planes, a, size, "bilinear")
    return torch.where(inside, out, torch.zeros((), dtype=out.dtype))


def crop_image(image: np.ndarray, affine, size: int = 256) -> np.ndarray:
    """Bilinear crop: image (H, W, 3) uint8 RGB -> (size, size, 3) uint8, black outside it.

    affine (2, 3): full-image to crop pixel coordinates (OpenCV centres).
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    planes = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).to(torch.float64)
    out = crop_planes(planes, affine, size)
    return out.round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()


def crop_mask(mask: np.ndarray, affine, size: int = 256) -> np.ndarray:
    """Nearest-neighbour crop: mask (H, W) bool -> (size, size) bool, False outside it."""
    m = np.asarray(mask)
    if m.dtype != bool or m.ndim != 2:
        raise ValueError(f"mask must be (H, W) bool, got {m.shape} {m.dtype}")
    out, inside = _sample(torch.from_numpy(m).to(torch.float64)[None], affine, size, "nearest")
    return ((out[0] > 0.5) & inside).numpy()
