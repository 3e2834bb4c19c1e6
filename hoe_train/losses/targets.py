"""Pixel-map targets and readers for the decoder heads of paper Sec. 3.1 (the terms of L_2D).

The decoder predicts 22 point channels (21 hand joints in OpenPose order, then the object
centre) on a ``size x size`` grid (64 x 64) downsampled from the ``image_size x image_size``
(256 x 256) crop by the factor ``f = image_size / size`` (4).

Pixel convention (shared by every function here and by :mod:`hoe_train.losses.projection`):
crop pixels follow OpenCV, pixel (row v, column u) having its centre at the integer coordinates
``(u, v)`` and covering ``[u - 0.5, u + 0.5]``. Heatmap pixel ``q`` covers crop pixels
``f q .. f q + f - 1``, i.e. the interval ``[f q - 0.5, f (q + 1) - 0.5]``, so its centre sits at
crop coordinate ``f q + (f - 1) / 2`` and

    q = (u + 0.5) / f - 0.5        u = f (q + 0.5) - 0.5.

This is the grid that area downsampling (``avg_pool2d`` by ``f``) and ``F.interpolate`` /
``F.grid_sample`` with ``align_corners=False`` produce, so the GT masks downsampled by averaging,
the gaussian targets, the soft-argmax and the bilinear Z-map reads all agree to sub-pixel level.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["crop_to_grid", "grid_to_crop", "gaussian_heatmaps", "gaussian_energy", "soft_argmax_2d",
           "sample_maps"]


def _factor(size: int, image_size: int) -> float:
    if size < 1 or image_size < 1:
        raise ValueError(f"size ({size}) and image_size ({image_size}) must be >= 1")
    return image_size / size


def crop_to_grid(points_px: torch.Tensor, size: int = 64, image_size: int = 256) -> torch.Tensor:
    """Crop pixel coordinates (..., 2) [px] to heatmap-grid coordinates (..., 2) [grid px]:
    ``q = (u + 0.5) / f - 0.5`` with ``f = image_size / size`` (see the module docstring)."""
    f = _factor(size, image_size)
    return (points_px + 0.5) / f - 0.5


def grid_to_crop(points_grid: torch.Tensor, size: int = 64, image_size: int = 256) -> torch.Tensor:
    """Inverse of :func:`crop_to_grid`: ``u = f (q + 0.5) - 0.5``."""
    f = _factor(size, image_size)
    return f * (points_grid + 0.5) - 0.5


def gaussian_heatmaps(
    points_px: torch.Tensor,
    valid: torch.Tensor,
    size: int = 64,
    image_size: int = 256,
    sigma: float = 2.0,
) -> torch.Tensor:
    """Gaussian heatmap targets (B, P, size, size), peak 1 at each point.

    points_px (B, P, 2): ``(u, v)`` in crop pixels (OpenCV centres); valid (B, P) bool.
    ``sigma`` is the standard deviation in heatmap pixels. Value at heatmap pixel centre ``q``:
    ``exp(-|q - q_p|^2 / (2 sigma^2))`` with ``q_p`` the point on the grid (module docstring),
    so the maximum lies on the grid pixel nearest to the point, and the map is sub-pixel exact
    (not rounded to the grid). Invalid points (flag False or non-finite coordinates) give
    all-zero maps; NaN coordinates never propagate. Not differentiable in use (targets).
    """
    if points_px.dim() != 3 or points_px.shape[-1] != 2:
        raise ValueError(f"gaussian_heatmaps: points_px must be (B, P, 2), "
                         f"got {tuple(points_px.shape)}")
    if valid.shape != points_px.shape[:2]:
        raise ValueError(f"gaussian_heatmaps: valid must be {tuple(points_px.shape[:2])}, got "
                         f"{tuple(valid.shape)}")
    ok = valid.bool() & torch.isfinite(points_px).all(-1)
    q = crop_to_grid(torch.where(ok[..., None], points_px, 0.0), size, image_size)
    grid = torch.arange(size, dtype=points_px.dtype, device=points_px.device)
    gx = torch.exp(-(grid - q[..., 0, None]) ** 2 / (2 * sigma**2))  # (B, P, W)
    gy = torch.exp(-(grid - q[..., 1, None]) ** 2 / (2 * sigma**2))  # (B, P, H)
    maps = gy[..., :, None] * gx[..., None, :]
    return torch.where(ok[..., None, None], maps, 0.0)


def soft_argmax_2d(
    heatmaps: torch.Tensor, image_size: int = 256, beta: float = 20.0
) -> torch.Tensor:
    """Differentiable peak location (B, P, 2) [crop px] of heatmaps (B, P, H, W).

    ``softmax(beta * heatmap)`` over the H x W grid weights the heatmap pixel centres, whose
    expectation is mapped back to crop pixels (module docstring; square crop assumed, the
    factor per axis is ``image_size / W`` and ``image_size / H``). ``beta`` (dimensionless,
    multiplies the map values) trades the background's pull against quantisation: for the
    peak-1 gaussians of :func:`gaussian_heatmaps` with sigma 2, beta 20 recovers points at
    least 7 grid px (28 crop px) inside the crop to 0.25 crop px (mean 0.17): exp(beta) must
    outweigh the H x W background pixels (beta <= 12 drifts towards the centre by pixels),
    while a larger beta narrows the softmax below a grid pixel and rounds sub-pixel positions
    towards pixel centres (beta 50: 1.2 px). 16 is the optimum for exact peak-1 targets
    (0.15 px); 20 leaves margin for predicted peaks below 1. Points nearer the border are
    pulled inwards by the truncated gaussian.
    """
    if heatmaps.dim() != 4:
        raise ValueError(f"soft_argmax_2d: heatmaps must be (B, P, H, W), "
                         f"got {tuple(heatmaps.shape)}")
    b, p, h, w = heatmaps.shape
    prob = torch.softmax(beta * heatmaps.reshape(b, p, h * w), -1).reshape(b, p, h, w)
    like = dict(dtype=heatmaps.dtype, device=heatmaps.device)
    qx = (prob.sum(-2) * torch.arange(w, **like)).sum(-1)
    qy = (prob.sum(-1) * torch.arange(h, **like)).sum(-1)
    u = image_size / w * (qx + 0.5) - 0.5
    v = image_size / h * (qy + 0.5) - 0.5
    return torch.stack((u, v), -1)


def sample_maps(maps: torch.Tensor, points_px: torch.Tensor, image_size: int = 256) -> torch.Tensor:
    """Bilinear read (B, P) of channel p of maps (B, P, H, W) at point p's location.

    points_px (B, P, 2) ``(u, v)`` in crop pixels (OpenCV centres). Uses ``F.grid_sample``
    with ``align_corners=False`` (the grid of the module docstring), so the read is exact for a
    map linear in the pixel coordinates between the outermost pixel centres; outside them the
    border value is repeated (``padding_mode="border"``). Differentiable in ``maps`` (and in
    the points). Non-finite points are read at the crop centre (finite values and gradients,
    for the caller to mask).
    """
    if maps.dim() != 4 or points_px.dim() != 3 or points_px.shape[-1] != 2 \
            or maps.shape[:2] != points_px.shape[:2]:
        raise ValueError(f"sample_maps: maps must be (B, P, H, W) and points_px (B, P, 2), got "
                         f"{tuple(maps.shape)} and {tuple(points_px.shape)}")
    b, p, h, w = maps.shape
    ok = torch.isfinite(points_px).all(-1, keepdim=True)
    centre = (image_size - 1) / 2
    pts = torch.where(ok, points_px, centre).to(maps.dtype)
    # Normalised coordinates of grid_sample (align_corners=False): -1 and 1 are the outer edges
    # of the crop, i.e. crop coordinates -0.5 and image_size - 0.5.
    norm = (2 * pts + 1) / image_size - 1
    out = F.grid_sample(maps.reshape(b * p, 1, h, w), norm.reshape(b * p, 1, 1, 2),
                        mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(b, p)


def gaussian_energy(sigma: float) -> float:
    """``sum_q g(q)^2`` of a peak-1 gaussian of std ``sigma`` [grid px] on an unbounded grid,
    ``pi sigma^2``: the squared error of an all-zero prediction, used to normalise L_2D."""
    return math.pi * sigma**2
