"""A grid of validation predictions for people to look at (one tile per sample).

Each tile is the input crop with the predicted hand mask tinted red and the object mask blue
(pixel heads, threshold 0.5), the outline of the regressed ellipsoid state projected into the
crop (weak perspective fitted to the ground-truth joints, the paper's Pi) in yellow, the
predicted 2D joints (soft-argmax of the heatmaps) as white dots and the ground-truth joints as
green dots. A legend strip below the tiles says so (:data:`LEGEND`, drawn by :func:`legend`).
Images are uint8 RGB; coordinates are crop pixels (OpenCV convention).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["LEGEND", "draw_dots", "legend", "mask_outline", "prediction_grid"]

# What each colour of a tile means: the one home of the grid's colours, drawn as its legend.
HAND, OBJECT, STATE, GT_JOINTS, PRED_JOINTS = (
    (255, 0, 0), (0, 80, 255), (255, 230, 0), (0, 255, 0), (255, 255, 255))
LEGEND: tuple[tuple[tuple[int, int, int], str], ...] = (
    (HAND, "hand mask (predicted, tint)"),
    (OBJECT, "object mask (predicted, tint)"),
    (STATE, "ellipsoid state (predicted; camera fitted to GT joints)"),
    (GT_JOINTS, "2D joints, ground truth"),
    (PRED_JOINTS, "2D joints, predicted"),
)
_LEGEND_BACKGROUND, _LEGEND_TEXT = (40, 40, 40), (235, 235, 235)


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


def legend(width: int, entries=LEGEND, *, font_size: int = 14) -> tuple[np.ndarray, list]:
    """A legend strip (h, width, 3) uint8: per entry of ``entries`` ((colour, label) pairs) a
    swatch of the colour and its label, laid out left to right and wrapped at ``width``.
    Returns the strip and per entry its swatch box (x0, y0, x1, y1) [px, exclusive ends]."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=font_size)
    pad, sw, line = 8, font_size, font_size + 10
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    x, y, boxes, places = pad, pad, [], []
    for _, label in entries:
        item = sw + 6 + int(np.ceil(probe.textlength(label, font=font))) + 3 * pad
        if x > pad and x + item > width:
            x, y = pad, y + line
        boxes.append((x, y + (line - sw) // 2 - 4, x + sw, y + (line - sw) // 2 - 4 + sw))
        places.append((x + sw + 6, y))
        x += item
    strip = Image.new("RGB", (width, y + line + pad // 2), _LEGEND_BACKGROUND)
    draw = ImageDraw.Draw(strip)
    for (colour, label), box, place in zip(entries, boxes, places, strict=True):
        draw.rectangle([box[0], box[1], box[2] - 1, box[3] - 1], fill=tuple(colour))
        draw.text(place, label, fill=_LEGEND_TEXT, font=font)
    return np.asarray(strip).copy(), boxes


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
        img[masks["hand"][i]] = 0.6 * img[masks["hand"][i]] + 0.4 * np.array(HAND)
        img[masks["object"][i]] = 0.6 * img[masks["object"][i]] + 0.4 * np.array(OBJECT)
        img = img.astype(np.uint8)
        if bool(valid[i].sum() >= 2):
            img[mask_outline(proj[i])] = STATE
        draw_dots(img, batch["joints_2d"][i].cpu().numpy(), GT_JOINTS)
        draw_dots(img, pred2d[i, :21], PRED_JOINTS, r=1)
        tiles.append(img)
    rows = -(-n // columns)
    grid = np.zeros((rows * h, columns * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        grid[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return np.concatenate([grid, legend(grid.shape[1])[0]])
