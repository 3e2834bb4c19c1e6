"""Every setting of ``python train.py``: its accepted values and what it does.

The defaults live in ``conf/*.yaml`` only; :func:`problems` checks a composed configuration
against :data:`SCHEMA` (and the rules across keys) before any heavy import, and
:func:`train_help` writes ``train.py --help``. Light: imports OmegaConf only.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from omegaconf import DictConfig

from ..config_schema import (
    BOOL,
    NULL,
    Setting,
    check,
    choice,
    help_text,
    integer,
    integer_list,
    number,
    text,
)

__all__ = ["SCHEMA", "COMPILE", "COMPILE_MODES", "LR_SCALING", "AUGMENT_ON", "VAL_METRICS",
           "monitor_keys", "problems", "train_help"]

COMPILE = ("none", "loss", "step")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
LR_SCALING = ("none", "linear", "sqrt")
AUGMENT_ON = ("loader", "device")
# Validation metrics besides the loss terms (hoe_train.training.module logs them as val/NAME).
VAL_METRICS = ("mpjpe_rr_mm", "hand_iou", "object_iou", "object_centre_mm")
_STAGE2_ONLY = ("phi", "projection")  # loss terms of L_S2 only (hoe_train.losses.objective)

_FOLDER = text("a folder path")
_SEED = integer(0)
_CKPT = text("the path of an existing checkpoint file", lambda v: Path(v).is_file())
_DEVICE = text("auto, cpu, cuda or cuda:N",
               lambda v: re.fullmatch(r"auto|cpu|cuda(:\d+)?", v) is not None)
_TIME = text("a duration DD:HH:MM:SS",
             lambda v: re.fullmatch(r"\d+:\d{1,2}:\d{1,2}:\d{1,2}", v) is not None)
_COLOUR = number(0, 1, hi_open=True)
_WEIGHT = number(0)


def _s(check_, doc: str) -> Setting:
    return Setting(check_, doc)


SCHEMA: dict[str, Setting] = {
    "task": _s(choice("train", "joint_regressor"),
               "train: train the network of the stage; joint_regressor: refit J(beta, theta) alone "
               "and save it to model.joint_regressor.path"),
    "seed": _s(_SEED, "seed of the initialisation, the data order and the augmentation"),
    "resume": _s(NULL | choice("latest") | _CKPT,
                 "continue an interrupted run in its own folder: latest (the run of this "
                 "stage that saved its checkpoints/last.ckpt last, whatever its state) or a "
                 "checkpoint path; keys given "
                 "with it override the run's saved config.yaml (model.* and stage.* cannot "
                 "change)"),
    # paths
    "paths.root_dir": _s(_FOLDER, "base folder of data/ and outputs/ (environment HOE_ROOT, "
                                  "else the current folder)"),
    "paths.data_dir": _s(_FOLDER, "generated data and the joint regressor"),
    "paths.output_dir": _s(_FOLDER, "runs: OUTPUT_DIR/train/<stage>/<time>/"),
    # data
    "data.name": _s(choice("synthetic"), "the training source (the built-in synthetic set)"),
    "data.cache_dir": _s(_FOLDER, "where the synthetic sets are generated on first use"),
    "data.n": _s(integer(1), "training samples of the synthetic set"),
    "data.seed": _s(_SEED, "seed of the synthetic training set"),
    "data.val_n": _s(integer(1), "validation samples (unseen grasps and object sizes)"),
    "data.val_seed": _s(_SEED, "seed of the validation set"),
    "data.hand_only": _s(number(0, 1), "share of hand-only samples"),
    "data.object_only": _s(number(0, 1), "share of object-only samples"),
    "data.workers": _s(integer(1), "generation processes (first use only)"),
    "data.device": _s(_DEVICE, "generation device (auto: CUDA when present)"),
    "data.gen_batch_size": _s(integer(1), "generation batch; part of the cache key (256 is "
                                          "several times faster on a GPU)"),
    "data.loader_workers": _s(integer(0), "DataLoader processes per rank"),
    "data.batch_size": _s(integer(1), "training batch per rank (the global batch is "
                                      "ranks x batch_size)"),
    "data.epoch_size": _s(NULL | integer(1), "samples drawn per epoch (null: the training "
                                             "set's size)"),
    "data.weight": _s(number(0, lo_open=True), "mixing weight of this source"),
    "data.augment_on": _s(choice("auto", *AUGMENT_ON),
                          "where augmentation runs: loader (DataLoader workers), device (batched "
                          "on the training device), auto (device on a GPU, loader on the CPU)"),
    "data.augment.rotation": _s(number(0, math.pi), "in-plane roll [rad], uniform in +-"),
    "data.augment.scale": _s(number(1), "zoom, log-uniform in [1/scale, scale]"),
    "data.augment.shift": _s(number(0), "shift [px] per axis, uniform in +-"),
    "data.augment.brightness": _s(_COLOUR, "brightness factor, uniform in 1 +- this"),
    "data.augment.contrast": _s(_COLOUR, "contrast factor, uniform in 1 +- this"),
    "data.augment.saturation": _s(_COLOUR, "saturation factor, uniform in 1 +- this"),
    "data.augment.p_geometric": _s(number(0, 1), "probability of the geometric part"),
    # model
    "model.heatmap_size": _s(integer(1), "side [px] of the pixel-wise outputs"),
    "model.pretrained": _s(NULL | text("an existing file", lambda v: Path(v).is_file()),
                           "a local torchvision resnet18 state_dict for the encoder (nothing is "
                           "downloaded; null: random initialisation)"),
    "model.decoder_channels": _s(integer_list(1, 3), "channels of the three decoder stages"),
    "model.head_hidden": _s(integer(1), "hidden width of the parameter head"),
    "model.dropout": _s(number(0, 1, hi_open=True), "dropout before the last parameter layer"),
    "model.joint_regressor.path": _s(text("a file path"),
                                     "the frozen joint regressor J(beta, theta), fitted on "
                                     "first use when missing"),
    "model.joint_regressor.steps": _s(integer(0), "MLP steps of its fit"),
    "model.joint_regressor.batch": _s(integer(1), "batch of its fit"),
    "model.joint_regressor.lr": _s(number(0, lo_open=True), "learning rate of its fit"),
    # losses
    "losses.penetration": _s(BOOL, "compute the penetration term L_in at all"),
    **{f"losses.weights.{k}": _s(_WEIGHT, f"weight of the {k} term (0: off)")
       for k in ("beta", "theta", "joints", "heatmaps", "zmaps", "masks", "penetration")},
    "losses.weights.phi": _s(_WEIGHT, "weight of the phi term (stage 2; 0: off)"),
    "losses.weights.projection": _s(_WEIGHT, "weight of the mask projection term (stage 2; "
                                             "0: off)"),
    # trainer
    "trainer.accelerator": _s(choice("auto", "cpu", "gpu", "cuda", "mps"),
                              "Lightning accelerator"),
    "trainer.devices": _s(choice("auto") | choice(-1) | integer(1) | integer_list(0),
                          "devices: a count, -1 (all), auto or a list of indices"),
    "trainer.strategy": _s(choice("auto", "ddp"), "auto (one process) or ddp (one per GPU)"),
    "trainer.max_epochs": _s(choice(-1) | integer(1), "epochs (-1: no limit)"),
    "trainer.max_steps": _s(choice(-1) | integer(1), "optimiser steps (-1: no limit)"),
    "trainer.max_time": _s(NULL | _TIME, "stop after this wall time"),
    "trainer.precision": _s(choice("auto", "32-true", "bf16-mixed", "16-mixed", "bf16-true",
                                   "16-true", "64-true"),
                            "auto: bf16-mixed on a GPU, 32-true on the CPU"),
    "trainer.channels_last": _s(choice("auto") | BOOL, "NHWC images and weights (auto: on a "
                                                       "GPU)"),
    "trainer.gradient_clip_val": _s(number(0), "gradient norm clip (0: off)"),
    "trainer.log_every_n_steps": _s(integer(1), "a logged row (CSV, TensorBoard, train.log) "
                                                "every N steps, and at the first and last"),
    "trainer.val_check_interval": _s(number(0, 1, lo_open=True) | integer(1),
                                     "validate every this share of an epoch, or every N "
                                     "steps"),
    "trainer.limit_val_batches": _s(number(0, 1) | integer(0),
                                    "share (or number) of validation batches"),
    "trainer.num_sanity_val_steps": _s(integer(-1), "validation batches before training "
                                                    "(-1: all)"),
    "trainer.deterministic": _s(BOOL | choice("warn"), "deterministic algorithms only"),
    "trainer.sync_batchnorm": _s(choice("auto") | BOOL,
                                 "SyncBatchNorm over the ranks (auto: on GPUs under DDP)"),
    "trainer.compile": _s(choice(*COMPILE), "torch.compile of the losses (loss) or of the "
                                            "whole step (step)"),
    "trainer.compile_mode": _s(NULL | choice(*COMPILE_MODES), "torch.compile mode (null: its "
                                                              "default)"),
    "trainer.compile_backend": _s(choice("inductor", "aot_eager", "eager", "cudagraphs"),
                                  "torch.compile backend"),
    "trainer.lr_scaling": _s(choice(*LR_SCALING), "scale optim.lr to the global batch: none, "
                                                  "linear or sqrt"),
    "trainer.optim.lr": _s(number(0, lo_open=True), "AdamW learning rate for a global batch "
                                                    "of optim.reference_batch"),
    "trainer.optim.weight_decay": _s(number(0), "AdamW weight decay"),
    "trainer.optim.warmup_steps": _s(integer(0), "linear warm-up steps (at most a tenth of the "
                                                 "run)"),
    "trainer.optim.final_ratio": _s(number(0, 1), "the cosine decay ends at lr x this"),
    "trainer.optim.reference_batch": _s(integer(1), "the global batch optim.lr is meant for"),
    # callbacks, loggers
    "callbacks.checkpoint.monitor": _s(text("val/TERM or val/METRIC"),
                                       "validation value of best-*.ckpt: val/total, a loss term "
                                       "or " + ", ".join(f"val/{m}" for m in VAL_METRICS)),
    "callbacks.checkpoint.mode": _s(choice("min", "max"), "best is the min or the max"),
    "callbacks.checkpoint.save_top_k": _s(integer(-1), "best checkpoints kept (-1: all)"),
    "callbacks.checkpoint.every_n_steps": _s(integer(1),
                                             "write checkpoints/last.ckpt every N optimiser "
                                             "steps (also at each epoch's end, at the end, and "
                                             "on Ctrl-C or SIGTERM)"),
    "callbacks.progress": _s(choice("rich", "tqdm", "none"), "progress bar"),
    "callbacks.lr_monitor": _s(BOOL, "log the learning rate"),
    "logger.tensorboard": _s(BOOL, "TensorBoard events in RUN/tensorboard/"),
    "logger.csv": _s(BOOL, "a CSV of every logged value in RUN/csv/metrics.csv"),
    # stage
    "stage.name": _s(choice("s1", "s2"), "set by stage=1|2"),
    "stage.number": _s(choice(1, 2), "set by stage=1|2"),
    "stage.init_from": _s(NULL | choice("latest") | _CKPT,
                          "the checkpoint stage 2 starts from: latest (the stage-1 run that "
                          "finished last) or a path; null: from scratch"),
}


def monitor_keys(stage: int, terms) -> list[str]:
    """The values ``callbacks.checkpoint.monitor`` can name in ``stage`` (``terms``: the loss
    weights' names)."""
    own = [t for t in terms if stage == 2 or t not in _STAGE2_ONLY]
    return [f"val/{k}" for k in (*own, "total", *VAL_METRICS)]


def problems(cfg: DictConfig) -> list[str]:
    """What is wrong with a composed ``train.py`` configuration, one line per problem."""
    found = check(cfg, SCHEMA)
    if found:
        return found
    extra = []
    d, stage = cfg.data, cfg.stage
    if (stage.name, stage.number) not in (("s1", 1), ("s2", 2)):
        extra.append(f"stage.name={stage.name}, stage.number={stage.number}: expected s1 "
                     "with 1 or s2 with 2 (give stage=1 or stage=2)")
    if d.hand_only + d.object_only > 1:
        extra.append(f"data.hand_only={d.hand_only}, data.object_only={d.object_only}: "
                     "expected a sum <= 1")
    per_epoch, name = (d.epoch_size, "data.epoch_size") if d.epoch_size else (d.n, "data.n")
    if per_epoch < d.batch_size:
        extra.append(f"{name}={per_epoch}: expected at least data.batch_size={d.batch_size} "
                     "samples per epoch (an incomplete batch is dropped)")
    allowed = monitor_keys(int(stage.number), list(cfg.losses.weights))
    if cfg.callbacks.checkpoint.monitor not in allowed:
        extra.append(f"callbacks.checkpoint.monitor={cfg.callbacks.checkpoint.monitor}: "
                     f"expected one of {', '.join(allowed)}")
    return extra


ABOUT = """\
Trains the network (paper Sec. 3.1) of stage 1 (L_S1, semi-supervised pre-training) or stage 2
(L_S2, from the last finished stage-1 run), on the built-in synthetic data by default. A run
writes OUTPUT_DIR/train/<stage>/<time>/: checkpoints/ (last.ckpt, best-*.ckpt), csv/metrics.csv,
tensorboard/, val_grid/, train.log, config.yaml and status.yaml.

Ctrl-C or SIGTERM stops at the end of the current step and writes checkpoints/last.ckpt (a second
Ctrl-C stops at once); resume=latest then continues the run in its folder.

Run it inside the project's virtual environment: .venv/bin/python train.py KEY=VALUE ...
(make venv creates it; or run source .venv/bin/activate first). Values are YAML: null, true, 1e-3,
[1,2]. --hydra-help lists Hydra's own options (-m, --cfg job, ...)."""

GROUPS = {
    "stage=1|2 (default 1)": "stage 1 or stage 2 (conf/stage/s1.yaml, s2.yaml)",
    "trainer=default|ddp": "one process, or DDP on every visible GPU (conf/trainer/ddp.yaml: "
                           "devices=-1, strategy=ddp, lr_scaling=linear, sync_batchnorm=auto)",
}


def train_help(cfg: DictConfig) -> str:
    """The text of ``train.py --help`` for the composed ``cfg`` (its defaults shown)."""
    return help_text(cfg, SCHEMA, usage="train.py [GROUP=OPTION ...] [KEY=VALUE ...]",
                     about=ABOUT, groups=GROUPS)
