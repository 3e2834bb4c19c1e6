"""Resampling a full camera image (and its masks) into the square hand-object crop.

The crop's geometry comes from :func:`hoe_train.render.crop_to_box`: ``K_crop`` and the 2x3
affine ``A`` taking full-image pixel coordinates to crop pixel coordinates (OpenCV pixel
centres: pixel (row v, column u) has its centre at integer (u, v)). A point that projects to
``p`` with ``K`` projects to ``A [p; 1]`` with ``K_crop``, so resampling the image through
``A`` gives the picture a camera with intrinsics ``K_crop`` would take.

Crop pixel ``q`` takes the full image at ``A2^-1 (q - a)`` (``A = [A2 | a]``): bilinear for
colour images, nearest for masks. Inside the image (within half a pixel of the outer pixel
centres) the border pixels are extended; farther out the crop is black / False. Torch's
``grid_sample`` does the sampling, so there is no OpenCV dependency. No prefilter: a crop
shrunk by much more than 2x aliases (hand-object boxes in the datasets are 100-500 px across).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["crop_image", "crop_mask", "source_coordinates"]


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
    grid = torch.stack(((2 * u + 1) / W - 1, (2 * v + 1) / H - 1), -1)[None]
    out = F.grid_sample(planes[None], grid, mode=mode, padding_mode="border",
                        align_corners=False)[0]
    inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    return out, inside


def crop_image(image: np.ndarray, affine, size: int = 256) -> np.ndarray:
    """Bilinear crop: image (H, W, 3) uint8 RGB -> (size, size, 3) uint8, black outside it.

    affine (2, 3): full-image to crop pixel coordinates (OpenCV centres).
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    planes = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).to(torch.float64)
    out, inside = _sample(planes, affine, size, "bilinear")
    out = torch.where(inside, out, torch.zeros(()))
    return out.round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()


def crop_mask(mask: np.ndarray, affine, size: int = 256) -> np.ndarray:
    """Nearest-neighbour crop: mask (H, W) bool -> (size, size) bool, False outside it."""
    m = np.asarray(mask)
    if m.dtype != bool or m.ndim != 2:
        raise ValueError(f"mask must be (H, W) bool, got {m.shape} {m.dtype}")
    out, inside = _sample(torch.from_numpy(m).to(torch.float64)[None], affine, size, "nearest")
    return ((out[0] > 0.5) & inside).numpy()
