"""A grid of validation predictions for people to look at (one tile per sample).

Each tile is the input crop with the predicted hand mask tinted red and the object mask blue
(pixel heads, threshold 0.5), the outline of the regressed ellipsoid state projected into the
crop (weak perspective fitted to the ground-truth joints, the paper's Pi) in yellow, the
predicted 2D joints (soft-argmax of the heatmaps) as white dots and the ground-truth joints as
green dots. Images are uint8 RGB; coordinates are crop pixels (OpenCV convention).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["draw_dots", "mask_outline", "prediction_grid"]


def draw_dots(img: np.ndarray, uv: np.ndarray, colour, r: int = 2) -> None:
    """Paint (2r+1)-pixel squares of ``colour`` into ``img`` (H, W, 3) uint8 at ``uv`` (N, 2)
    [px]; non-finite or out-of-image points are skipped or clipped."""
    h, w = img.shape[:2]
    for u, v in uv:
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        u, v = int(round(u)), int(round(v))
        img[max(v - r, 0):min(v + r + 1, h), max(u - r, 0):min(u + r + 1, w)] = colour


def mask_outline(mask: np.ndarray) -> np.ndarray:
    """The boundary pixels of a (H, W) bool mask (mask pixels with an outside 4-neighbour)."""
    inner = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    edge = mask.copy()
    edge[1:-1, 1:-1] &= ~inner
    return edge


@torch.no_grad()
def prediction_grid(batch: dict, out: dict, *, columns: int = 4) -> np.ndarray:
    """batch: canonical-format tensors of n samples; out: the network outputs for them.
    Returns (rows * 256, columns * 256, 3) uint8."""
    from ..hand.model import HandModel
    from ..losses.projection import fit_weak_perspective, project_masks
    from ..losses.targets import soft_argmax_2d

    images = batch["image"].detach().cpu()
    n, _, h, w = images.shape
    masks = {k: (F.interpolate(out[f"{k}_mask"].float(), size=(h, w), mode="bilinear",
                               align_corners=False)[:, 0] > 0).cpu().numpy()
             for k in ("hand", "object")}
    pred2d = soft_argmax_2d(out["heatmaps"].float(), image_size=h).cpu().numpy()
    state = HandModel().to(out["beta"].device)(out["beta"].float(), out["theta"].float(),
                                               out["phi"].float())
    gt3d = (batch["joints_3d"] - batch["palm_centre"][:, None]).float()
    valid = torch.isfinite(gt3d).all(-1) & torch.isfinite(batch["joints_2d"]).all(-1)
    fit = fit_weak_perspective(torch.nan_to_num(gt3d), torch.nan_to_num(batch["joints_2d"]),
                               valid)
    s, t = fit[0], fit[1]
    proj = project_masks(state.centres, state.radii, state.rotations, s, t, size=h,
                         image_size=h).cpu().numpy() > 0.5
    tiles = []
    for i in range(n):
        img = images[i].permute(1, 2, 0).numpy().astype(np.float32)
        img[masks["hand"][i]] = 0.6 * img[masks["hand"][i]] + 0.4 * np.array([255, 0, 0])
        img[masks["object"][i]] = 0.6 * img[masks["object"][i]] + 0.4 * np.array([0, 80, 255])
        img = img.astype(np.uint8)
        if bool(valid[i].sum() >= 2):
            img[mask_outline(proj[i])] = (255, 230, 0)
        draw_dots(img, batch["joints_2d"][i].cpu().numpy(), (0, 255, 0))
        draw_dots(img, pred2d[i, :21], (255, 255, 255), r=1)
        tiles.append(img)
    rows = -(-n // columns)
    grid = np.zeros((rows * h, columns * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        grid[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return grid
