"""Label-consistent augmentation of canonical samples: in-plane rotation, scale, shift, colour.

A crop is re-rendered through the pixel map ``p' = c + k R(alpha) (p - c) + d`` about the
principal point ``c`` of K. For square pixels (fx = fy, as the synthetic camera and the public
datasets' are to 0.1 %) that map is exactly what a camera rolled by ``alpha`` about its optical
axis, with its focal length times ``k`` and its principal point moved by ``d``, would see, so
every label follows in closed form:

- 3D (camera frame): points and centres ``x -> Rz(alpha) x``, rotations ``R -> Rz(alpha) R``,
  the hand's global orientation theta[0] so that ``rest_0 exp(theta_0)`` is rotated the same way;
  beta and phi (palm-relative) do not change;
- 2D: joints and object centre through the pixel map; K: ``fx, fy`` times ``k``, ``c + d``;
- masks: warped with nearest sampling; pixels that come from outside the crop are black and
  unmasked.

Colour: brightness, contrast and saturation jitter on the image only. Gravity stays +Y of the
*new* camera frame, so a rolled sample is a different physical scene: augmentation is for the
network, not for the physics sampler.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["AugmentConfig", "augment_sample"]


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """rotation [rad] (uniform in +-), scale (log-uniform in [1/s, s]), shift [px] (uniform in
    +-, per axis), brightness / contrast / saturation (factors uniform in [1 - x, 1 + x]),
    probability of applying the geometric part."""

    rotation: float = math.pi / 6
    scale: float = 1.15
    shift: float = 16.0
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    p_geometric: float = 0.8

    def __post_init__(self):
        if not (0 <= self.rotation <= math.pi and self.scale >= 1 and self.shift >= 0
                and 0 <= self.p_geometric <= 1):
            raise ValueError(f"AugmentConfig out of range: {self}")
        for k in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, k) < 1:
                raise ValueError(f"AugmentConfig.{k} must be in [0, 1), got {getattr(self, k)}")


def _rz(alpha: float) -> torch.Tensor:
    c, s = math.cos(alpha), math.sin(alpha)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _warp(img: torch.Tensor, inv: torch.Tensor, mode: str) -> torch.Tensor:
    """img (C, H, W) float; inv (3, 3) maps output pixels to input pixels."""
    _, h, w = img.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                          torch.arange(w, dtype=torch.float32), indexing="ij")
    src = torch.stack((u, v, torch.ones_like(u)), -1) @ inv.T  # (H, W, 3)
    grid = torch.stack((2 * src[..., 0] / (w - 1) - 1, 2 * src[..., 1] / (h - 1) - 1), -1)
    return F.grid_sample(img[None], grid[None], mode=mode, padding_mode="zeros",
                         align_corners=True)[0]


def augment_sample(s: dict, cfg: AugmentConfig, rng: np.random.Generator,
                   rest_palm: torch.Tensor) -> dict:
    """Augment one sample of tensors (as the training dataset yields them: image (3, H, W)
    uint8, masks (H, W) bool, float32 fields of the canonical format) in place and return it.

    rest_palm (3, 3): the hand template's palm rest rotation (``HandModel().rest_rotations[0]``),
    needed to carry the global orientation theta[0] along with the camera roll.
    """
    if rng.random() < cfg.p_geometric:
        alpha = float(rng.uniform(-cfg.rotation, cfg.rotation))
        k = float(np.exp(rng.uniform(-math.log(cfg.scale), math.log(cfg.scale))))
        d = rng.uniform(-cfg.shift, cfg.shift, 2).astype(np.float32)
        K = s["K"]
        c = K[:2, 2].clone()
        ca, sa = math.cos(alpha), math.sin(alpha)
        a2 = k * torch.tensor([[ca, -sa], [sa, ca]])
        fwd = torch.eye(3)
        fwd[:2, :2] = a2
        fwd[:2, 2] = c + torch.as_tensor(d) - a2 @ c
        inv = torch.linalg.inv(fwd)
        s["image"] = _warp(s["image"].float(), inv, "bilinear").round().clamp(0, 255).to(
            torch.uint8)
        for m in ("hand_mask", "object_mask"):
            s[m] = _warp(s[m][None].float(), inv, "nearest")[0] > 0.5
        for key in ("joints_2d", "object_centre_2d"):
            p = s[key]
            s[key] = p @ a2.T + fwd[:2, 2]
        K = K.clone()
        K[0, 0] *= k
        K[1, 1] *= k
        K[:2, 2] = c + torch.as_tensor(d)
        s["K"] = K
        rz = _rz(alpha)
        for key in ("joints_3d", "object_centre_3d", "palm_centre", "centres"):
            s[key] = s[key] @ rz.T
        s["rotations"] = rz @ s["rotations"]
        s["object_rotation"] = rz @ s["object_rotation"]
        theta0 = s["theta"][0].double()
        if torch.isfinite(theta0).all():
            rest = rest_palm.double()
            new = rest.T @ rz.double() @ rest @ axis_angle_to_matrix(theta0)
            theta = s["theta"].clone()
            theta[0] = matrix_to_axis_angle(new).float()
            s["theta"] = theta
    img = s["image"].float() / 255.0
    img = img * float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness))
    mean = img.mean()
    img = (img - mean) * float(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)) + mean
    grey = img.mean(0, keepdim=True)
    img = (img - grey) * float(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)) + grey
    s["image"] = (img.clamp(0, 1) * 255).round().to(torch.uint8)
    return s
