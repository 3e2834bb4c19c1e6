"""The Lightning module of two-stage training (paper Sec. 3.1, Eqs. 3-4).

Per batch: images (uint8 on the device) are normalised, the network regresses the pixel heads
and (beta, theta, phi), the frozen joint regressor gives X = J(beta, theta), and
:class:`~hoe_train.losses.objective.StageLoss` computes every term of L_S1 (stage 1) or L_S2
(stage 2), each logged on its own. Validation reports root-relative MPJPE [mm] (joints relative
to the wrist), hand and object mask IoU of the pixel heads, the object-centre error [mm] of the
regressed state, and writes a grid of predictions as a PNG (and to TensorBoard when it logs).

Under DDP (``Trainer.world_size`` ranks, each with its own share of the data, see
:mod:`hoe_train.data.datamodule`): the logged per-step train terms are their mean over the
ranks (one all-reduce per step), i.e. the objective whose gradient DDP averages; validation
sums every term and metric with its sample count on each rank and all-reduces the sums once per
epoch, so the logged values are exact means over the whole validation set (whichever rank saw
which sample, and also when a rank saw none) and equal on every rank (``ModelCheckpoint``
monitors them); the prediction grid is written by rank zero only, from its
own share of the validation set. The learning rate is
``optim.lr`` scaled to the global batch (``world_size * batch_size``) by
``optim.lr_scaling`` (:func:`scaled_lr`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import signal
import sys
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F

from ..atomic import atomic_open
from ..data.augment import apply_augmentation, has_pending_augmentation
from ..data.schema import FLAGS
from ..hand.model import HandModel
from ..losses.objective import LossWeights, StageLoss
from ..models.joint_regressor import JointRegressor
from ..models.network import HOENet, NetConfig, normalise
from .schema import COMPILE, LR_SCALING, VAL_METRICS

__all__ = ["COMPILE", "HOEModule", "LR_SCALING", "OptimConfig", "RankedData", "lr_factor",
           "scaled_lr"]

_HAS = {f: i for i, f in enumerate(FLAGS)}
_VAL_METRICS = VAL_METRICS


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with a linear warm-up then cosine decay to ``lr * final_ratio`` over the run.

    "The run" ends at whichever limit comes first: the trainer's estimated steps
    (``max_steps`` or ``max_epochs``), or its ``max_time`` (the decay then follows the training
    time spent, see :func:`lr_factor`), so a time-limited run anneals before it is stopped.

    lr is the learning rate for a global batch of ``reference_batch`` samples; the run uses
    ``scaled_lr(lr, lr_scaling, global_batch, reference_batch)`` (``lr_scaling`` "none": lr
    as given, whatever the batch)."""

    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_ratio: float = 0.05
    lr_scaling: str = "none"
    reference_batch: int = 32

    def __post_init__(self):
        if self.lr_scaling not in LR_SCALING:
            raise ValueError(f"lr_scaling={self.lr_scaling!r}: expected one of {LR_SCALING}")
        if not int(self.reference_batch) > 0:
            raise ValueError(f"reference_batch={self.reference_batch!r}: must be positive")


def lr_factor(step: int, total: int, warm: int, final_ratio: float,
              time_fraction: float | None = None) -> float:
    """The learning-rate multiplier after ``step`` optimiser steps: linear warm-up over the
    first ``warm`` steps, then cosine decay from 1 to ``final_ratio`` as the run's progress goes
    from 0 to 1. Progress is the larger of the steps done after warm-up over the ``total -
    warm`` planned, and ``time_fraction`` (the share of ``max_time`` spent; None when the run
    has no time limit), clipped to 1."""
    if step < warm:
        return (step + 1) / warm
    t = (step - warm) / max(total - warm, 1)
    if time_fraction is not None:
        t = max(t, time_fraction)
    t = min(t, 1.0)
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * t))


def _time_fraction(trainer) -> float | None:
    """The share of ``Trainer(max_time=...)`` spent in training so far (Lightning's Timer
    callback, which also restores the time spent before a resume), or None without a limit."""
    from lightning.pytorch.callbacks import Timer

    for cb in trainer.callbacks:
        if isinstance(cb, Timer) and cb.time_remaining() is not None:
            spent = cb.time_elapsed()
            return min(spent / max(spent + cb.time_remaining(), 1e-9), 1.0)
    return None


def scaled_lr(lr: float, rule: str, global_batch: int, reference_batch: int) -> float:
    """``lr`` (tuned for ``reference_batch``) for ``global_batch``: "none" keeps it, "linear"
    multiplies it by ``global_batch / reference_batch`` (Goyal et al. 2017), "sqrt" by the
    square root of that ratio (the rule often preferred for Adam-type optimisers)."""
    ratio = int(global_batch) / int(reference_batch)
    if rule == "none":
        return float(lr)
    if rule == "linear":
        return float(lr) * ratio
    if rule == "sqrt":
        return float(lr) * math.sqrt(ratio)
    raise ValueError(f"lr_scaling={rule!r}: expected one of {LR_SCALING}")


def _worker_ignores_stop_signals(worker_id: int, *, rank: int, then=None) -> None:
    """A DataLoader worker's start: SIGINT and SIGTERM are left to the main process (a
    terminal's Ctrl-C or a job's SIGTERM reaches the whole process group; a worker killed by it
    would fail the main process's next step or its last checkpoint), which stops the workers
    itself; then ``then(worker_id)``, or Lightning's worker seeding when it is on."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if then is not None:
        then(worker_id)
    elif os.environ.get("PL_SEED_WORKERS") == "1":  # what Lightning would have set
        from lightning.fabric.utilities.seed import pl_worker_init_function

        pl_worker_init_function(worker_id, rank=rank)


class RankedData(L.LightningDataModule):
    """A :class:`~hoe_train.data.datamodule.HOEDataModule` behind Lightning's datamodule hooks,
    which Lightning calls once the processes are set up: the loaders get this rank's share
    (``Trainer.global_rank`` of ``Trainer.world_size``), and their workers leave SIGINT and
    SIGTERM to the main process. Use with ``Trainer(use_distributed_sampler=False)``: the
    loaders shard themselves."""

    def __init__(self, data):
        super().__init__()
        self.data = data

    def _own(self, loader):
        if isinstance(loader, torch.utils.data.DataLoader) and loader.num_workers > 0:
            loader.worker_init_fn = functools.partial(
                _worker_ignores_stop_signals, rank=self.trainer.global_rank,
                then=loader.worker_init_fn)
        return loader

    def train_dataloader(self):
        return self._own(self.data.train_dataloader(rank=self.trainer.global_rank,
                                                    world_size=self.trainer.world_size))

    def val_dataloader(self):
        return self._own(self.data.val_dataloader(rank=self.trainer.global_rank,
                                                  world_size=self.trainer.world_size))


class HOEModule(L.LightningModule):
    """stage 1 or 2; net: :class:`NetConfig`; weights: :class:`LossWeights`; joint_regressor:
    a trained :class:`JointRegressor` (frozen here); channels_last: NHWC images and weights
    (faster convolutions on GPUs); grid_samples: validation samples in the prediction grid
    (0: none); batch_size: the training batch per rank, for ``optim.lr_scaling``.

    compile: ``"none"`` (eager), ``"loss"`` (``torch.compile`` of the joint regressor and every
    loss term, forward and backward: in eager mode they are thousands of small kernels, see
    bench/RESULTS.md) or ``"step"`` (the network too); compile_mode: ``torch.compile``'s mode
    (None: its default; ``"reduce-overhead"`` adds CUDA graphs); compile_backend: its backend
    (``"inductor"``; ``"aot_eager"`` traces without generating code, for tests). Compiled and
    eager steps give the same losses up to float rounding (tested). The first steps of each
    batch shape pay the compilation (minutes on a CPU)."""

    def __init__(self, *, stage: int, net: NetConfig, weights: LossWeights,
                 joint_regressor: JointRegressor, optim: OptimConfig | None = None,
                 channels_last: bool = False, penetration: bool = True, grid_samples: int = 8,
                 batch_size: int | None = None, compile: str = "none",
                 compile_mode: str | None = None, compile_backend: str = "inductor"):
        super().__init__()
        if compile not in COMPILE:
            raise ValueError(f"HOEModule: compile={compile!r}: expected one of {COMPILE}")
        if isinstance(optim, dict):  # as load_from_checkpoint passes the saved hparams
            optim = OptimConfig(**optim)
        self.optim = optim or OptimConfig()
        if self.optim.lr_scaling != "none" and batch_size is None:
            raise ValueError(f"HOEModule: lr_scaling={self.optim.lr_scaling!r} needs the "
                             "per-rank batch_size")
        # Plain dicts: the checkpoint records the configuration readably (and loggers need it so).
        self.save_hyperparameters({
            "stage": int(stage), "net": dataclasses.asdict(net),
            "weights": dataclasses.asdict(weights), "optim": dataclasses.asdict(self.optim),
            "channels_last": channels_last, "penetration": penetration,
            "batch_size": batch_size, "compile": compile, "compile_mode": compile_mode,
            "compile_backend": compile_backend})
        self.stage = int(stage)
        self.net = HOENet(net)
        self.joint_regressor = joint_regressor.eval().requires_grad_(False)
        self.loss = StageLoss(self.stage, weights, heatmap_size=net.heatmap_size,
                              penetration=penetration)
        self.channels_last = channels_last
        self.hand_model = HandModel()
        self.grid_samples = grid_samples
        self.batch_size = batch_size
        self._grid_batch = None
        self._val_keys = [*(f"val/{k}" for k in (*self.loss.terms, "total")),
                          *(f"val/{k}" for k in _VAL_METRICS)]
        self._val_sums = None
        self.compile_target = compile  # not self.compile: that is nn.Module's compile method
        self.compile_mode = compile_mode
        self.compile_backend = compile_backend
        self._compiled = None  # made on first use (torch.compile wraps lazily anyway)
        if channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)

    # -- steps -------------------------------------------------------------------------------

    def forward(self, images_uint8: torch.Tensor) -> dict:
        x = normalise(images_uint8)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.net(x)

    def _losses(self, out: dict, batch: dict):
        joints = self.joint_regressor(out["beta"].float(), out["theta"].float())
        total, terms = self.loss({k: v.float() for k, v in out.items()}, batch, joints)
        return joints, total, terms

    def _step(self, batch: dict):
        out = self(batch["image"])
        return (out, *self._losses(out, batch))

    def _shared(self, batch: dict):
        if has_pending_augmentation(batch):  # HOEDataModule(augment_on="device")
            # the palm's rest rotation from the module's own hand model, already on the device
            batch = apply_augmentation(batch, self.hand_model.rest_rotations[0].float())
        if self.compile_target == "none" or not torch.is_grad_enabled():
            # Validation and inference run eagerly: Lightning validates under inference mode,
            # which would make torch.compile trace the graphs a second time (a minute or more
            # per process on a GPU) for a small share of the time.
            return self._step(batch)
        if self._compiled is None:
            fn = self._step if self.compile_target == "step" else self._losses
            self._compiled = torch.compile(fn, mode=self.compile_mode,
                                           backend=self.compile_backend)
        if self.compile_target == "step":
            return self._compiled(batch)
        out = self(batch["image"])
        return (out, *self._compiled(out, batch))

    def __getstate__(self):  # the compiled wrapper does not pickle; it is rebuilt on use
        state = super().__getstate__()
        state["_compiled"] = None
        return state

    def training_step(self, batch: dict, batch_idx: int):
        _, _, total, terms = self._shared(batch)
        bs = batch["image"].shape[0]
        names = list(terms)
        # Mean over the ranks (one all-reduce; a no-op on one process): the loss of the global
        # batch, as one process with it would log.
        values = torch.stack([terms[k].detach().float() for k in names])
        if self.trainer.world_size > 1:
            values = self.trainer.strategy.reduce(values, reduce_op="mean")
        logged = dict(zip(names, values, strict=True))
        total_logged = logged.pop("total")
        self.log_dict({f"train/{k}": v for k, v in logged.items()}, batch_size=bs,
                      on_step=True, on_epoch=False)
        self.log("train/total", total_logged, prog_bar=True, batch_size=bs, on_step=True,
                 on_epoch=False)
        return total

    def on_validation_epoch_start(self) -> None:
        # Per key: sum of value x samples, and samples (all-reduced at the epoch's end).
        self._val_sums = torch.zeros(2, len(self._val_keys), device=self.device)

    def validation_step(self, batch: dict, batch_idx: int):
        out, joints, total, terms = self._shared(batch)
        bs = batch["image"].shape[0]
        pairs = {f"val/{k}": (v, bs) for k, v in terms.items()}
        for name, (value, n) in self._metrics(batch, out, joints).items():
            pairs[f"val/{name}"] = (value, n)
        if self._val_sums is None:  # validation_step called outside a Trainer's loop
            self.on_validation_epoch_start()
        values = torch.stack([pairs[k][0].detach().float().to(self.device)
                              for k in self._val_keys])
        counts = values.new_tensor([float(pairs[k][1]) for k in self._val_keys])
        self._val_sums += torch.stack([values * counts, counts])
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
        if self._val_sums is not None:
            sums = self._val_sums
            if self.trainer.world_size > 1:
                sums = self.trainer.strategy.reduce(sums, reduce_op="sum")
            self._val_sums = None
            for key, (total, n) in zip(self._val_keys, sums.T.tolist(), strict=True):
                if n > 0:  # a metric no validation sample has is left out, as before
                    # Already the global value on every rank: "max" over equal values keeps it
                    # exactly (and keeps Lightning from asking for sync_dist).
                    self.log(key, total / n, prog_bar=key == "val/mpjpe_rr_mm",
                             sync_dist=True, reduce_fx="max")
        grid, self._grid_batch = self._grid_batch, None
        if grid is None or self.trainer.sanity_checking or not self.trainer.is_global_zero:
            return
        from .grid import prediction_grid

        batch, out = grid
        img = prediction_grid(batch, out)
        log_dir = Path(self.trainer.default_root_dir)  # the run folder
        path = log_dir / "val_grid" / f"epoch{self.current_epoch:03d}.png"
        from PIL import Image

        with atomic_open(path, "wb") as f:
            Image.fromarray(img).save(f, format="PNG")
        for logger in self.loggers:
            exp = getattr(logger, "experiment", None)
            if hasattr(exp, "add_image"):
                exp.add_image("val/predictions", img, self.global_step, dataformats="HWC")

    # -- optimiser ---------------------------------------------------------------------------

    def configure_optimizers(self):
        o = self.optim
        world = int(self.trainer.world_size)
        lr = o.lr
        if o.lr_scaling != "none":
            global_batch = world * int(self.batch_size)
            lr = scaled_lr(o.lr, o.lr_scaling, global_batch, o.reference_batch)
            if self.trainer.is_global_zero:
                print(f"HOEModule: learning rate {lr:.4g} = {o.lr:g} scaled {o.lr_scaling} to "
                      f"the global batch {global_batch} ({world} rank(s) x {self.batch_size}; "
                      f"reference batch {o.reference_batch})", file=sys.stderr)
        params = [p for p in self.net.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=lr, weight_decay=o.weight_decay)
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        warm = min(o.warmup_steps, max(total // 10, 1))

        trainer = self.trainer

        def factor(step: int) -> float:
            return lr_factor(step, total, warm, o.final_ratio, _time_fraction(trainer))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
