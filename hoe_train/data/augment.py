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
network, not for the physics sampler, and a rolled sample loses its simulation verdict (flag
``simulation`` cleared, ``held`` False, ``sim_displacement`` and ``stability_cost`` NaN), which
was of the unrolled scene.

Drawing and applying are separate: :func:`draw_augmentation` draws one sample's parameters
(cheap, in a loader worker, from the draw's own generator), :func:`apply_augmentation` applies
a batch's parameters in one go on whatever device the batch is on. On a GPU this moves the
warps off the loader workers, where they cost about 10 ms per sample on one core and capped
eight workers near 900 samples/s (bench/RESULTS.md); :func:`augment_sample` is the two in one
for a single sample. The parameters travel with the sample under the ``aug_*`` keys
(:data:`AUG_KEYS`), which :func:`apply_augmentation` removes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from .schema import FLAGS

__all__ = ["AUG_KEYS", "AugmentConfig", "apply_augmentation", "augment_sample",
           "draw_augmentation", "has_pending_augmentation"]

# Per sample: geometric part applied (bool), roll alpha [rad], scale k, shift d (2,) [px],
# brightness, contrast and saturation factors (3,).
AUG_KEYS = ("aug_geometric", "aug_alpha", "aug_scale", "aug_shift", "aug_colour")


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


def draw_augmentation(cfg: AugmentConfig, rng: np.random.Generator) -> dict:
    """One sample's augmentation parameters (the :data:`AUG_KEYS`, as tensors: bool (),
    float32 (), (), (2,), (3,)). Without the geometric part the roll is 0, the scale 1 and the
    shift 0, the identity map."""
    geometric = bool(rng.random() < cfg.p_geometric)
    alpha, k, d = 0.0, 1.0, np.zeros(2)
    if geometric:
        alpha = float(rng.uniform(-cfg.rotation, cfg.rotation))
        k = float(np.exp(rng.uniform(-math.log(cfg.scale), math.log(cfg.scale))))
        d = rng.uniform(-cfg.shift, cfg.shift, 2)
    colour = [rng.uniform(1 - cfg.brightness, 1 + cfg.brightness),
              rng.uniform(1 - cfg.contrast, 1 + cfg.contrast),
              rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)]
    f32 = torch.float32
    return {"aug_geometric": torch.tensor(geometric), "aug_alpha": torch.tensor(alpha, dtype=f32),
            "aug_scale": torch.tensor(k, dtype=f32),
            "aug_shift": torch.as_tensor(d, dtype=f32),
            "aug_colour": torch.tensor(colour, dtype=f32)}


def has_pending_augmentation(batch: dict) -> bool:
    """Whether ``batch`` carries augmentation parameters not yet applied."""
    return AUG_KEYS[0] in batch


def _warp(img: torch.Tensor, inv: torch.Tensor, mode: str) -> torch.Tensor:
    """img (B, C, H, W) float; inv (B, 3, 3) maps output pixels to input pixels."""
    _, _, h, w = img.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=img.dtype, device=img.device),
                          torch.arange(w, dtype=img.dtype, device=img.device), indexing="ij")
    pix = torch.stack((u, v, torch.ones_like(u)), -1).reshape(1, h * w, 3)
    src = (pix @ inv.transpose(1, 2)).reshape(-1, h, w, 3)
    grid = torch.stack((2 * src[..., 0] / (w - 1) - 1, 2 * src[..., 1] / (h - 1) - 1), -1)
    return F.grid_sample(img, grid, mode=mode, padding_mode="zeros", align_corners=True)


_SIMULATION = FLAGS.index("simulation")


def _rz(alpha: torch.Tensor) -> torch.Tensor:
    """(B,) roll angles -> (B, 3, 3) rotations about the optical axis."""
    c, s = torch.cos(alpha), torch.sin(alpha)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack((c, -s, z, s, c, z, z, z, o), -1).view(-1, 3, 3)


def apply_augmentation(batch: dict, rest_palm: torch.Tensor) -> dict:
    """Apply a batch's augmentation parameters (the :data:`AUG_KEYS`, as
    :func:`draw_augmentation` gives them, stacked to (B, ...)) to the batch, on the batch's
    device, and return it without those keys (a new dict; the inputs are not modified).

    batch: image (B, 3, H, W) uint8, hand_mask / object_mask (B, H, W) bool, K (B, 3, 3) [px],
    joints_2d (B, 21, 2) and object_centre_2d (B, 2) [px], joints_3d (B, 21, 3),
    object_centre_3d, palm_centre (B, 3) and centres (B, 17, 3) [m, camera frame], rotations
    (B, 17, 3, 3), object_rotation (B, 3, 3), theta (B, 16, 3) [rad]; absent annotations are
    NaN and stay so. Other keys pass through. rest_palm (3, 3): the hand template's palm rest
    rotation (``HandModel().rest_rotations[0]``), which carries the global orientation
    theta[0] along with the roll.
    """
    # In float32 whatever autocast the caller runs under (a bf16 matmul would move a 3D joint
    # at 0.5 m by about 2 mm).
    device_type = batch["image"].device.type
    if device_type == "meta":  # no autocast there (the tests trace steps on it)
        return _apply(batch, rest_palm)
    with torch.autocast(device_type, enabled=False):
        return _apply(batch, rest_palm)


def _apply(batch: dict, rest_palm: torch.Tensor) -> dict:
    # Every sample goes through the warp; those without the geometric part carry the identity
    # map and are kept by torch.where. Branching on them would read a value back from the
    # device (a stream synchronisation per step).
    out = {k: v for k, v in batch.items() if k not in AUG_KEYS}
    geo = batch["aug_geometric"].bool()
    alpha, k = batch["aug_alpha"].float(), batch["aug_scale"].float()
    d, colour = batch["aug_shift"].float(), batch["aug_colour"].float()
    n = geo.shape[0]
    K = batch["K"]
    c = K[:, :2, 2]
    ca, sa = torch.cos(alpha), torch.sin(alpha)
    rot2 = torch.stack((ca, -sa, sa, ca), -1).view(n, 2, 2)
    a2 = k[:, None, None] * rot2
    t = c + d - (a2 @ c[..., None])[..., 0]
    # The inverse in closed form (a2^-1 = R^T / k): torch.linalg.inv checks for singular input,
    # which reads a value back from the device.
    a2_inv = rot2.transpose(1, 2) / k[:, None, None]
    inv = torch.zeros(n, 3, 3, dtype=a2.dtype, device=a2.device)
    inv[:, :2, :2] = a2_inv
    inv[:, :2, 2] = -(a2_inv @ t[..., None])[..., 0]
    inv[:, 2, 2] = 1.0
    g4 = geo.view(n, 1, 1, 1)
    image = _warp(batch["image"].float(), inv, "bilinear").round().clamp(0, 255)
    out["image"] = torch.where(g4, image.to(torch.uint8), batch["image"])
    masks = torch.stack((batch["hand_mask"], batch["object_mask"]), 1)
    masks = torch.where(g4, _warp(masks.float(), inv, "nearest") > 0.5, masks)
    out["hand_mask"], out["object_mask"] = masks[:, 0], masks[:, 1]
    out["joints_2d"] = batch["joints_2d"] @ a2.transpose(1, 2) + t[:, None]
    out["object_centre_2d"] = (a2 @ batch["object_centre_2d"][..., None])[..., 0] + t
    K = K.clone()
    K[:, 0, 0] *= k
    K[:, 1, 1] *= k
    K[:, :2, 2] = c + d
    out["K"] = K
    rz = _rz(alpha)
    out["joints_3d"] = batch["joints_3d"] @ rz.transpose(1, 2)
    out["centres"] = batch["centres"] @ rz.transpose(1, 2)
    for key in ("object_centre_3d", "palm_centre"):
        out[key] = (rz @ batch[key][..., None])[..., 0]
    out["rotations"] = rz[:, None] @ batch["rotations"]
    out["object_rotation"] = rz @ batch["object_rotation"]
    theta0 = batch["theta"][:, 0].double()
    rest = rest_palm.to(theta0)
    new = rest.T @ rz.double() @ rest @ axis_angle_to_matrix(theta0)
    turn = geo & torch.isfinite(theta0).all(-1)
    theta = batch["theta"].clone()
    theta[:, 0] = torch.where(turn[:, None], matrix_to_axis_angle(new).to(theta.dtype),
                              theta[:, 0])
    out["theta"] = theta
    if "has" in batch:  # a roll turns gravity in the scene: the verdict was of the unrolled one
        rolled = geo & (alpha != 0)
        has = batch["has"].clone()
        has[:, _SIMULATION] &= ~rolled
        out["has"] = has
        if "held" in batch:
            out["held"] = batch["held"] & ~rolled
        for key in ("sim_displacement", "stability_cost"):
            if key in batch:
                out[key] = torch.where(rolled, torch.full_like(batch[key], float("nan")),
                                       batch[key])
    # colour, on every sample (from the warped uint8 image, as a loader would store it)
    b, con, sat = (colour[:, i].view(n, 1, 1, 1) for i in range(3))
    img = out["image"].float() / 255.0 * b
    mean = img.mean((1, 2, 3), keepdim=True)
    img = (img - mean) * con + mean
    grey = img.mean(1, keepdim=True)
    img = (img - grey) * sat + grey
    out["image"] = (img.clamp(0, 1) * 255).round().to(torch.uint8)
    return out


def augment_sample(s: dict, cfg: AugmentConfig, rng: np.random.Generator,
                   rest_palm: torch.Tensor) -> dict:
    """Augment one sample of tensors (as the training dataset yields them: image (3, H, W)
    uint8, masks (H, W) bool, float32 fields of the canonical format) in place and return it:
    :func:`draw_augmentation` then :func:`apply_augmentation` on a batch of one.

    rest_palm (3, 3): the hand template's palm rest rotation (``HandModel().rest_rotations[0]``),
    needed to carry the global orientation theta[0] along with the camera roll.
    """
    one = {k: v[None] for k, v in {**s, **draw_augmentation(cfg, rng)}.items()}
    s.update({k: v[0] for k, v in apply_augmentation(one, rest_palm).items()})
    return s
