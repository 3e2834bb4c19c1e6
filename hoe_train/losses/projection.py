"""The differentiable projection Pi of paper Eq. 6 (L_S2): weak-perspective masks of ellipsoids.

The paper projects the hand and object ellipsoids "through orthogonal projection", with "the
camera parameters ... obtained by comparing the scale and translation of the hand model with
2D key-points in the image". Here that camera is the weak-perspective map of a 3D point
``(x, y, z)`` [m] (any frame whose axes are the camera's, e.g. palm-relative) to crop pixels

    (u, v) = s (x, y) + t,        s (B,) [px/m],  t (B, 2) [px],

fitted in closed form to 2D keypoints (:func:`fit_weak_perspective`) or set from a depth and
a pixel (:func:`weak_perspective_from_depth`). Masks are drawn on the ``size x size`` grid
downsampled from the ``image_size`` crop (grid convention of :mod:`hoe_train.losses.targets`:
``q = (u + 0.5) / f - 0.5``, ``f = image_size / size``) by the exact ellipse silhouettes of
:mod:`hoe_train.geometry.silhouette` (``orthographic_ellipse`` then ``soft_union``).
"""

from __future__ import annotations

import torch

from ..geometry.silhouette import orthographic_ellipse, soft_union

__all__ = ["fit_weak_perspective", "weak_perspective_from_depth", "project_masks",
           "DEFAULT_SCALE"]

# [px/m] Placeholder scale of samples whose fit failed (``ok`` False): finite and positive, so
# that downstream projections stay NaN-free; such samples must be masked by the caller.
DEFAULT_SCALE = 1.0
# Fits whose spread sum |xy - mean|^2 is below this [m^2] (all points within ~0.1 mm of each
# other) are degenerate.
_MIN_SPREAD_M2 = 1e-8


def fit_weak_perspective(
    points3d: torch.Tensor, points2d: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares ``s, t`` of ``s * xy + t = uv`` over each sample's valid points.

    points3d (B, P, 3) [m] (only x, y are used: orthographic along the camera z axis),
    points2d (B, P, 2) [px], valid (B, P) bool. Closed form: with the valid-point means
    ``xy_m``, ``uv_m`` and the centred coordinates ``xy_c``, ``uv_c``,

        s = sum <xy_c, uv_c> / sum |xy_c|^2,        t = uv_m - s xy_m.

    Returns ``s`` (B,) [px/m], ``t`` (B, 2) [px] and ``ok`` (B,) bool. ``ok`` is False for
    samples with fewer than 2 valid points, a degenerate spread (all points at one xy) or a
    non-positive scale (a mirrored fit); there ``s = DEFAULT_SCALE`` and ``t`` is the mean of
    the valid 2D points (0 without any), all finite. Invalid or non-finite points are replaced
    before any arithmetic, so NaN in absent annotations never reaches values or gradients.
    Differentiable, although the losses use it on ground truth only.
    """
    if points3d.dim() != 3 or points3d.shape[-1] != 3 or points2d.shape != (*points3d.shape[:2], 2):
        raise ValueError(f"fit_weak_perspective: points3d must be (B, P, 3) and points2d "
                         f"(B, P, 2), got {tuple(points3d.shape)} and {tuple(points2d.shape)}")
    if valid.shape != points3d.shape[:2]:
        raise ValueError(f"fit_weak_perspective: valid must be {tuple(points3d.shape[:2])}, got "
                         f"{tuple(valid.shape)}")
    ok_pt = (valid.bool() & torch.isfinite(points3d[..., :2]).all(-1)
             & torch.isfinite(points2d).all(-1))
    w = ok_pt.to(points2d.dtype)[..., None]  # (B, P, 1)
    xy = torch.where(ok_pt[..., None], points3d[..., :2], 0.0).to(points2d.dtype)
    uv = torch.where(ok_pt[..., None], points2d, 0.0)
    n = w.sum(1)  # (B, 1)
    n_safe = n.clamp(min=1.0)
    xy_m, uv_m = xy.sum(1) / n_safe, uv.sum(1) / n_safe  # (B, 2)
    xy_c = (xy - xy_m[:, None]) * w
    uv_c = (uv - uv_m[:, None]) * w
    spread = xy_c.square().sum((1, 2))  # (B,)
    cross = (xy_c * uv_c).sum((1, 2))
    degenerate = spread <= _MIN_SPREAD_M2
    s = cross / torch.where(degenerate, 1.0, spread)
    ok = (n[:, 0] >= 2) & ~degenerate & (s > 0) & torch.isfinite(s)
    s = torch.where(ok, s, DEFAULT_SCALE)
    t = torch.where(ok[:, None], uv_m - s[:, None] * xy_m, uv_m)
    return s, t, ok


def weak_perspective_from_depth(
    K: torch.Tensor, depth: torch.Tensor, origin_px: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The weak-perspective camera tangent to the pinhole K at a reference point.

    K (B, 3, 3) crop intrinsics [px]; depth (B,) [m], the reference point's camera z;
    origin_px (B, 2) [px], its image. For coordinates relative to that point (it is the frame's
    origin): ``s = (fx + fy) / 2 / depth`` and ``t = origin_px``. Returns ``s`` (B,), ``t``
    (B, 2) and ``ok`` (B,) (finite inputs and depth > 0); failed samples get
    ``s = DEFAULT_SCALE``, ``t = 0``, finite.
    """
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    ok = (torch.isfinite(depth) & (depth > 0) & torch.isfinite(f) & (f > 0)
          & torch.isfinite(origin_px).all(-1))
    s = torch.where(ok, f / torch.where(ok, depth, 1.0), DEFAULT_SCALE)
    t = torch.where(ok[:, None], origin_px, 0.0)
    return s, t, ok


def project_masks(
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    s: torch.Tensor,
    t: torch.Tensor,
    size: int = 64,
    image_size: int = 256,
    sigma: float = 0.5,
    *,
    weights: torch.Tensor | None = None,
    chunk: int | None = 4,
) -> torch.Tensor:
    """Soft union mask (B, size, size) in [0, 1] of ellipsoids under ``(u, v) = s xy + t``.

    centres (B, E, 3) [m], radii (B, E, 3) [m], rotations (B, E, 3, 3) local-to-frame, in a
    frame with the camera's axes (e.g. palm-relative); s (B,) [px/m], t (B, 2) [crop px].
    The silhouettes are exact ellipses (``orthographic_ellipse``) drawn on the downsampled
    grid, i.e. with scale ``s / f`` and offset ``(t + 0.5) / f - 0.5`` (``f = image_size /
    size``), so pixel ``(i, j)`` of the result is the coverage of the crop's ``f x f`` block
    ``(i, j)``, matching GT masks downsampled by averaging. ``sigma`` [grid px] is the width of
    the soft edge (0.5 level set = the exact ellipse). ``weights`` (B, E) or (E,) select
    ellipsoids (0 drops one); ``chunk`` ellipsoids are rasterised at a time with
    checkpointing (memory ~ B x chunk x size^2 per intermediate, see ``soft_union``).
    Differentiable in the ellipsoids (and in s, t).
    """
    if centres.dim() != 3:
        raise ValueError(f"project_masks: centres must be (B, E, 3), got {tuple(centres.shape)}")
    if s.shape != centres.shape[:1] or t.shape != (centres.shape[0], 2):
        raise ValueError(f"project_masks: s must be (B,) and t (B, 2) for B = {centres.shape[0]}, "
                         f"got {tuple(s.shape)} and {tuple(t.shape)}")
    f = image_size / size
    s = s.to(centres.dtype)
    t = t.to(centres.dtype)
    m, S = orthographic_ellipse(centres, radii, rotations, scale=(s / f)[:, None],
                                offset=((t + 0.5) / f - 0.5)[:, None, :])
    return soft_union(m, S, size, size, sigma=sigma, weights=weights, chunk=chunk)
