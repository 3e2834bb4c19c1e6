"""The image-to-state network of paper Sec. 3.1 ("Network architecture").

An encoder-decoder: a ResNet18 encoder (torchvision layout, ``conv1`` .. ``layer4``) with skip
connections into a U-Net-like decoder that goes back up to stride 4 (64 x 64 for a 256 x 256
crop). Pixel-wise heads (1 x 1 convolutions) on the decoded features give the 2D supervision the
paper uses to keep the network's attention on the hand-object region:

- ``heatmaps``    (B, 22, H, W): raw (not softmaxed, not sigmoided) heatmap values of the 21 hand
  joints in OpenPose order followed by the object centre;
- ``zmaps``       (B, 22, H, W) [m]: each point's depth relative to the palm centre (camera z),
  to be read at that point's heatmap location;
- ``hand_mask``   (B, 1, H, W): logits;
- ``object_mask`` (B, 1, H, W): logits.

"Those encoded features are then encoded again and concatenated with the previous features to
predict our state parameters": the decoded features together with the head outputs are
re-encoded by a small strided-convolution encoder, pooled to a vector, concatenated with the
pooled ``layer4`` features and mapped by an MLP to

- ``beta``  (B, 16, 3): per-link log-radius offsets (``hoe_train.hand.model``);
- ``theta`` (B, 16, 3) [rad]: per-link axis-angle offsets, ``theta[:, 0]`` the hand's global
  orientation in the camera frame;
- ``phi``   (B, 9): the object ellipsoid relative to the palm.

The last parameter layer starts at zero weights and bias, so an untrained network predicts the
template state (beta = theta = phi = 0) exactly; training starts from a valid hand instead of a
random tangle of ellipsoids. (A consequence: at initialisation no gradient flows from the
parameter outputs past that layer; it does after the first optimiser step.)

Input: (B, 3, 256, 256) float32 RGB, ImageNet-normalised (:func:`normalise`). The module uses no
dtype checks, so it runs under ``torch.autocast`` (bf16) and with ``channels_last`` tensors.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from ..constant_cache import constant_cache
from ..hand.model import PHI_DIM
from ..hand.topology import N_LINKS

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "N_POINTS",
    "NetConfig",
    "HOENet",
    "OUTPUT_KEYS",
    "load_encoder_weights",
    "normalise",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

N_POINTS = 22  # 21 hand joints (OpenPose order) + the object centre
OUTPUT_KEYS = ("heatmaps", "zmaps", "hand_mask", "object_mask", "beta", "theta", "phi")

_ENCODER_CHANNELS = (64, 128, 256, 512)  # layer1 .. layer4 of ResNet18 (strides 4, 8, 16, 32)
_N_PARAMS = N_LINKS * 3 * 2 + PHI_DIM  # beta, theta, phi flattened: 48 + 48 + 9 = 105


@constant_cache(maxsize=8)
def _imagenet_stats(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.tensor(IMAGENET_MEAN, device=device).view(3, 1, 1),
            torch.tensor(IMAGENET_STD, device=device).view(3, 1, 1))


def normalise(images: torch.Tensor) -> torch.Tensor:
    """RGB images -> ImageNet-normalised float32 (B, 3, H, W) network input.

    ``images``: uint8 in [0, 255] or floating point in [0, 1]; (B, 3, H, W) or (B, H, W, 3)
    (the dataset's layout), or the same without the batch dimension. A tensor whose dim -3 is 3
    is taken as channel-first. Returns a new tensor on the input's device.
    """
    if images.ndim not in (3, 4):
        raise ValueError(f"normalise: expected (B, 3, H, W) or (B, H, W, 3) images, "
                         f"got shape {tuple(images.shape)}")
    x = images
    if x.shape[-3] != 3:
        if x.shape[-1] != 3:
            raise ValueError(f"normalise: no channel dimension of size 3 in {tuple(x.shape)}")
        x = x.movedim(-1, -3)
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    elif x.is_floating_point():
        x = x.float()
    else:
        raise ValueError(f"normalise: images must be uint8 or floating point, got {x.dtype}")
    mean, std = _imagenet_stats(x.device)
    return ((x - mean) / std).contiguous()


@dataclasses.dataclass
class NetConfig:
    """Hyper-parameters of :class:`HOENet`.

    heatmap_size: side [px] of the pixel-wise outputs; the decoder ends at stride 4 and its
        features are resampled (bilinear) only if that size differs (64 for 256 x 256 input).
    pretrained: path to a local torchvision ``resnet18`` state_dict file (``torch.save`` of
        ``resnet18().state_dict()``; the ``fc.*`` classifier keys are ignored) loaded into the
        encoder; None: random initialisation. Nothing is ever downloaded.
    decoder_channels: output channels of the three decoder stages (strides 16, 8, 4).
    head_hidden: hidden width of the parameter MLP.
    dropout: dropout probability before the last parameter layer.
    """

    heatmap_size: int = 64
    pretrained: str | None = None
    decoder_channels: tuple = (256, 128, 64)
    head_hidden: int = 512
    dropout: float = 0.0


class _Encoder(nn.Module):
    """ResNet18 without its classifier; attribute names match torchvision's state_dict keys."""

    def __init__(self) -> None:
        super().__init__()
        net = torchvision.models.resnet18(weights=None)
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = (
            net.layer1, net.layer2, net.layer3, net.layer4)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, H, W) -> features at strides 4, 8, 16, 32 (64, 128, 256, 512 channels)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            feats.append(x)
        return feats


def _conv_bn_relu(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class _UpBlock(nn.Module):
    """x2 bilinear upsampling, concatenation with the encoder's skip, two 3 x 3 conv-BN-ReLU."""

    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(_conv_bn_relu(c_in + c_skip, c_out), _conv_bn_relu(c_out, c_out))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.convs(torch.cat((x, skip.to(x.dtype)), 1))


def load_encoder_weights(encoder: nn.Module, path: str | Path) -> None:
    """Load a torchvision resnet18 state_dict file into ``encoder`` (strictly, ``fc.*`` ignored).

    Raises FileNotFoundError if ``path`` does not exist, ValueError naming the file if it cannot
    be read as a state_dict or its keys or shapes do not match (listing the missing and
    unexpected keys).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained encoder weights: no such file {str(path)!r}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle, zip and torch errors alike
        raise ValueError(f"pretrained encoder weights {str(path)!r}: not a readable torch file "
                         f"({type(exc).__name__}: {exc})") from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"pretrained encoder weights {str(path)!r}: expected a resnet18 "
                         f"state_dict (a dict of tensors), got {type(state).__name__}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"pretrained encoder weights {str(path)!r} do not match torchvision "
                         f"resnet18: missing keys {_short(missing)}, unexpected keys "
                         f"{_short(unexpected)}")
    wrong = [f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in state.items()
             if v.shape != own[k].shape]
    if wrong:
        raise ValueError(f"pretrained encoder weights {str(path)!r}: shape mismatch "
                         f"(file vs resnet18) for {_short(wrong)}")
    encoder.load_state_dict(state, strict=True)


def _short(items: list[str], limit: int = 8) -> str:
    more = f" ... (+{len(items) - limit} more)" if len(items) > limit else ""
    return "[" + ", ".join(items[:limit]) + more + "]" if items else "[]"


class HOENet(nn.Module):
    """ResNet18 encoder-decoder with pixel heads and (beta, theta, phi) regression (Sec. 3.1).

    ``forward(images)``: images (B, 3, H, W) float, ImageNet-normalised, H = W = 256 nominal
    (any multiple of 32 works). Returns a dict with exactly :data:`OUTPUT_KEYS`: ``heatmaps``
    (B, 22, S, S) raw values, ``zmaps`` (B, 22, S, S) [m] palm-relative depth, ``hand_mask`` and
    ``object_mask`` (B, 1, S, S) logits, S = ``cfg.heatmap_size``; ``beta`` (B, 16, 3),
    ``theta`` (B, 16, 3) [rad, axis-angle], ``phi`` (B, 9). Outputs follow the autocast dtype.
    """

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or NetConfig()
        if len(cfg.decoder_channels) != 3:
            raise ValueError(f"NetConfig.decoder_channels: expected three stage widths "
                             f"(strides 16, 8, 4), got {cfg.decoder_channels}")
        if cfg.heatmap_size < 1:
            raise ValueError(f"NetConfig.heatmap_size must be positive, got {cfg.heatmap_size}")
        self.encoder = _Encoder()
        if cfg.pretrained is not None:
            load_encoder_weights(self.encoder, cfg.pretrained)

        d16, d8, d4 = (int(c) for c in cfg.decoder_channels)
        e4, e8, e16, e32 = _ENCODER_CHANNELS
        self.up16 = _UpBlock(e32, e16, d16)
        self.up8 = _UpBlock(d16, e8, d8)
        self.up4 = _UpBlock(d8, e4, d4)

        self.heatmap_head = nn.Conv2d(d4, N_POINTS, 1)
        self.zmap_head = nn.Conv2d(d4, N_POINTS, 1)
        self.hand_mask_head = nn.Conv2d(d4, 1, 1)
        self.object_mask_head = nn.Conv2d(d4, 1, 1)
        for head in (self.heatmap_head, self.zmap_head, self.hand_mask_head,
                     self.object_mask_head):
            nn.init.zeros_(head.bias)
        with torch.no_grad():  # depths are a few cm: start the z-maps near zero
            self.zmap_head.weight.mul_(0.1)

        # Re-encoding of the decoded features and the head outputs: three stride-2 stages
        # (stride 4 -> 32, the resolution of layer4), then global average pooling.
        c_re = d4 + 2 * N_POINTS + 2
        self.reencoder = nn.Sequential(
            _conv_bn_relu(c_re, 128, 2), _conv_bn_relu(128, 256, 2), _conv_bn_relu(256, 256, 2))
        self.param_mlp = nn.Sequential(
            nn.Linear(256 + e32, cfg.head_hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.head_hidden, _N_PARAMS),
        )
        nn.init.zeros_(self.param_mlp[-1].weight)
        nn.init.zeros_(self.param_mlp[-1].bias)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"HOENet: images must have shape (B, 3, H, W), "
                             f"got {tuple(images.shape)}")
        f4, f8, f16, f32 = self.encoder(images)
        x = self.up4(self.up8(self.up16(f32, f16), f8), f4)  # (B, d4, H/4, W/4)
        size = self.cfg.heatmap_size
        if tuple(x.shape[-2:]) != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        heatmaps = self.heatmap_head(x)
        zmaps = self.zmap_head(x)
        hand_mask = self.hand_mask_head(x)
        object_mask = self.object_mask_head(x)

        pix = torch.cat((x, heatmaps, zmaps, hand_mask, object_mask), 1)
        again = self.reencoder(pix).mean((-2, -1))  # (B, 256)
        feats = torch.cat((again, f32.mean((-2, -1)).to(again.dtype)), 1)  # (B, 256 + 512)
        params = self.param_mlp(feats)
        batch = params.shape[0]
        n = N_LINKS * 3
        return {
            "heatmaps": heatmaps,
            "zmaps": zmaps,
            "hand_mask": hand_mask,
            "object_mask": object_mask,
            "beta": params[:, :n].reshape(batch, N_LINKS, 3),
            "theta": params[:, n:2 * n].reshape(batch, N_LINKS, 3),
            "phi": params[:, 2 * n:],
        }
