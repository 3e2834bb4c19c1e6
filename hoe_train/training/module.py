"""The Lightning module of two-stage training (paper Sec. 3.1, Eqs. 3-4).

Per batch: images (uint8 on the device) are normalised, the network regresses the pixel heads
and (beta, theta, phi), the frozen joint regressor gives X = J(beta, theta), and
:class:`~hoe_train.losses.objective.StageLoss` computes every term of L_S1 (stage 1) or L_S2
(stage 2), each logged on its own. Validation reports root-relative MPJPE [mm] (joints relative
to the wrist), hand and object mask IoU of the pixel heads, the object-centre error [mm] of the
regressed state, and writes a grid of predictions as a PNG (and to TensorBoard when it logs).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F

from ..data.schema import FLAGS
from ..hand.model import HandModel
from ..losses.objective import LossWeights, StageLoss
from ..models.joint_regressor import JointRegressor
from ..models.network import HOENet, NetConfig, normalise

__all__ = ["HOEModule", "OptimConfig"]

_HAS = {f: i for i, f in enumerate(FLAGS)}


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with a linear warm-up then cosine decay to ``lr * final_ratio`` over the run."""

    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_ratio: float = 0.05


class HOEModule(L.LightningModule):
    """stage 1 or 2; net: :class:`NetConfig`; weights: :class:`LossWeights`; joint_regressor:
    a trained :class:`JointRegressor` (frozen here); channels_last: NHWC images and weights
    (faster convolutions on GPUs); grid_every: write the validation grid every n epochs."""

    def __init__(self, *, stage: int, net: NetConfig, weights: LossWeights,
                 joint_regressor: JointRegressor, optim: OptimConfig | None = None,
                 channels_last: bool = False, penetration: bool = True, grid_samples: int = 8):
        super().__init__()
        self.optim = optim or OptimConfig()
        # Plain dicts: the checkpoint records the configuration readably (and loggers need it so).
        self.save_hyperparameters({
            "stage": int(stage), "net": dataclasses.asdict(net),
            "weights": dataclasses.asdict(weights), "optim": dataclasses.asdict(self.optim),
            "channels_last": channels_last, "penetration": penetration})
        self.stage = int(stage)
        self.net = HOENet(net)
        self.joint_regressor = joint_regressor.eval().requires_grad_(False)
        self.loss = StageLoss(self.stage, weights, heatmap_size=net.heatmap_size,
                              penetration=penetration)
        self.channels_last = channels_last
        self.hand_model = HandModel()
        self.grid_samples = grid_samples
        self._grid_batch = None
        if channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)

    # -- steps -------------------------------------------------------------------------------

    def forward(self, images_uint8: torch.Tensor) -> dict:
        x = normalise(images_uint8)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.net(x)

    def _shared(self, batch: dict):
        out = self(batch["image"])
        joints = self.joint_regressor(out["beta"].float(), out["theta"].float())
        total, terms = self.loss({k: v.float() for k, v in out.items()}, batch, joints)
        return out, joints, total, terms

    def training_step(self, batch: dict, batch_idx: int):
        _, _, total, terms = self._shared(batch)
        bs = batch["image"].shape[0]
        self.log_dict({f"train/{k}": v.detach() for k, v in terms.items()}, batch_size=bs,
                      on_step=True, on_epoch=False)
        self.log("train/loss", total.detach(), prog_bar=True, batch_size=bs, on_step=True)
        return total

    def validation_step(self, batch: dict, batch_idx: int):
        out, joints, total, terms = self._shared(batch)
        bs = batch["image"].shape[0]
        self.log_dict({f"val/{k}": v for k, v in terms.items()}, batch_size=bs, sync_dist=True)
        for name, (value, n) in self._metrics(batch, out, joints).items():
            if n > 0:
                self.log(f"val/{name}", value, batch_size=n, sync_dist=True,
                         prog_bar=name == "mpjpe_rr_mm")
        if batch_idx == 0 and self.grid_samples:
            self._grid_batch = ({k: v[:self.grid_samples].detach() for k, v in batch.items()},
                                {k: v[:self.grid_samples].detach().float()
                                 for k, v in out.items()})

    # -- metrics -----------------------------------------------------------------------------

    def _metrics(self, batch: dict, out: dict, joints: torch.Tensor) -> dict:
        has = batch["has"]
        m = {}
        sel = has[:, _HAS["hand_3d"]]
        if sel.any():
            pred = joints[sel] - joints[sel][:, :1]
            gt = batch["joints_3d"][sel] - batch["joints_3d"][sel][:, :1]
            m["mpjpe_rr_mm"] = ((pred - gt).norm(dim=-1).mean() * 1000, int(sel.sum()))
        else:
            m["mpjpe_rr_mm"] = (torch.zeros(()), 0)
        for part in ("hand", "object"):
            sel = has[:, _HAS[f"{part}_mask"]]
            if sel.any():
                logits = F.interpolate(out[f"{part}_mask"][sel].float(),
                                       size=batch[f"{part}_mask"].shape[-2:], mode="bilinear",
                                       align_corners=False)[:, 0]
                pred, gt = logits > 0, batch[f"{part}_mask"][sel]
                inter = (pred & gt).flatten(1).sum(1).float()
                union = (pred | gt).flatten(1).sum(1).float().clamp_min(1)
                m[f"{part}_iou"] = ((inter / union).mean(), int(sel.sum()))
            else:
                m[f"{part}_iou"] = (torch.zeros(()), 0)
        sel = has[:, _HAS["object_pose"]] & has[:, _HAS["hand_ellipsoids"]]
        if sel.any():
            st = self.hand_model(out["beta"][sel].float(), out["theta"][sel].float(),
                                 out["phi"][sel].float())
            gt = batch["object_centre_3d"][sel] - batch["palm_centre"][sel]
            m["object_centre_mm"] = ((st.centres[:, 0] - gt).norm(dim=-1).mean() * 1000,
                                     int(sel.sum()))
        else:
            m["object_centre_mm"] = (torch.zeros(()), 0)
        return m

    def on_validation_epoch_end(self) -> None:
        if self._grid_batch is None or self.trainer.sanity_checking:
            return
        from .grid import prediction_grid

        batch, out = self._grid_batch
        img = prediction_grid(batch, out)
        log_dir = Path(self.trainer.default_root_dir)  # the run folder
        path = log_dir / "val_grid" / f"epoch{self.current_epoch:03d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        from PIL import Image

        Image.fromarray(img).save(path)
        for logger in self.loggers:
            exp = getattr(logger, "experiment", None)
            if hasattr(exp, "add_image"):
                exp.add_image("val/predictions", img, self.global_step, dataformats="HWC")
        self._grid_batch = None

    # -- optimiser ---------------------------------------------------------------------------

    def configure_optimizers(self):
        o = self.optim
        params = [p for p in self.net.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay)
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        warm = min(o.warmup_steps, max(total // 10, 1))

        def factor(step: int) -> float:
            if step < warm:
                return (step + 1) / warm
            t = min((step - warm) / max(total - warm, 1), 1.0)
            return o.final_ratio + (1 - o.final_ratio) * 0.5 * (1 + torch.cos(
                torch.tensor(t * torch.pi)).item())

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
