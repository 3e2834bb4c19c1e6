"""What ``python train.py`` does, from its Hydra configuration (see ``conf/``).

- ``task=train``: the data (the synthetic default is generated on first use), the frozen joint
  regressor (fitted on first use when its file is missing), the Lightning module of ``stage``,
  its loggers and callbacks, then ``Trainer.fit``. Stage 2 starts from ``stage.init_from``: a
  checkpoint path or "latest" (the newest stage-1 run with a last.ckpt). ``resume`` continues an
  interrupted run of the same stage in its own folder.
- ``task=joint_regressor``: fits J(beta, theta) on the hand model and saves it.

Several GPUs: ``python train.py stage=2 trainer=ddp`` (``conf/trainer/ddp.yaml``) trains on all
visible GPUs with Lightning's DDP strategy. Lightning starts the other ranks by running the same
command again (with the parent's Hydra run folder), so every rank builds the same module from
the same seed (``seed_everything`` just before the module; DDP also broadcasts rank zero's
weights); rank zero alone generates missing data and fits a missing joint regressor, since the
other ranks start only when it reaches ``Trainer.fit``. Each rank loads its own disjoint share
of every epoch's draws and of the validation set (:mod:`hoe_train.data.datamodule`; Lightning's
sampler replacement is off), so:

- ``data.batch_size`` is per rank (Lightning's convention) and the global batch is
  ``world_size x data.batch_size``; an epoch is still ``data.epoch_size`` draws in all, so it has
  ``world_size`` times fewer steps, and ``data.loader_workers`` is per rank.
- ``trainer.optim.lr`` is the learning rate for a global batch of
  ``trainer.optim.reference_batch`` samples (default 32, the default ``data.batch_size``);
  ``trainer.lr_scaling`` scales it to the actual global batch: ``none`` (the default on one
  process), ``linear`` (lr x global / reference; the default of ``trainer=ddp``) or ``sqrt``.
  The scaled rate is printed once at the start; warm-up and cosine decay apply to it. A resumed
  run keeps the rates of its checkpoint.
- ``trainer.sync_batchnorm``: ``auto`` (``trainer=ddp``: SyncBatchNorm on GPUs, so BatchNorm
  sees the global batch as one process would) or true / false. SyncBatchNorm needs CUDA; on the
  CPU every rank normalises with its own shard's statistics.
- Logging and checkpoints: Lightning's loggers and ``ModelCheckpoint`` write on rank zero only;
  the logged train losses are means over the ranks, the validation metrics exact means over the
  whole validation set; ``config.yaml`` and the prediction grid are written by rank zero.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ..atomic import write_text

__all__ = ["main", "latest_checkpoint", "ConfigError"]


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the key."""


def latest_checkpoint(output_dir, stage_name: str) -> Path | None:
    """The newest ``last.ckpt`` under ``output_dir/train/<stage_name>/*/checkpoints``."""
    runs = sorted(Path(output_dir).glob(f"train/{stage_name}/*/checkpoints/last.ckpt"),
                  key=lambda p: p.stat().st_mtime)
    return runs[-1] if runs else None


def _joint_regressor(cfg: DictConfig, *, refit: bool = False):
    from ..models.joint_regressor import (
        fit_joint_regressor,
        load_joint_regressor,
        save_joint_regressor,
    )

    jr = cfg.model.joint_regressor
    path = Path(jr.path)
    if path.is_file() and not refit:
        return load_joint_regressor(path)
    print(f"train.py: fitting the joint regressor J(beta, theta) ({jr.steps} steps) -> {path}",
          file=sys.stderr)
    model, metrics = fit_joint_regressor(steps=int(jr.steps), batch=int(jr.batch),
                                         lr=float(jr.lr), seed=int(cfg.seed))
    save_joint_regressor(model, path)
    print(f"train.py: joint regressor held-out error {metrics['val_mpjpe_m'] * 1000:.2f} mm",
          file=sys.stderr)
    return model


def _sources(cfg: DictConfig):
    from ..data.datamodule import Source
    from ..data.default import ensure_synthetic

    d = cfg.data
    if d.name != "synthetic":
        raise ConfigError(f"data.name={d.name!r}: only the built-in 'synthetic' source exists "
                          "so far (the converters add the public datasets)")
    kw = {"workers": int(d.workers), "hand_only": float(d.hand_only),
          "object_only": float(d.object_only), "device": str(d.get("device", "auto")),
          "batch_size": int(d.get("gen_batch_size", 32))}
    train = ensure_synthetic(d.cache_dir, int(d.n), int(d.seed), **kw)
    val = ensure_synthetic(d.cache_dir, int(d.val_n), int(d.val_seed), **kw)
    return [Source("synthetic", str(train), str(val), float(d.weight))]


def _checkpoint(value, key: str, output_dir, stage_name: str, label: str, hint: str
                ) -> Path | None:
    """A checkpoint setting: None, "latest" (the newest ``stage_name`` run's last.ckpt) or a
    path; ``key``, ``label`` and ``hint`` make the error say which setting failed and what to
    do."""
    if value is None:
        return None
    if value == "latest":
        found = latest_checkpoint(output_dir, stage_name)
        if found is None:
            raise ConfigError(f"{key}=latest: no {label} run with a last.ckpt under "
                              f"{Path(output_dir) / 'train' / stage_name}{hint}")
        return found
    path = Path(value)
    if not path.is_file():
        raise ConfigError(f"{key}={value!r}: no such checkpoint file")
    return path


def _init_checkpoint(cfg: DictConfig) -> Path | None:
    return _checkpoint(cfg.stage.init_from, "stage.init_from", cfg.paths.output_dir, "s1",
                       "stage-1",
                       "; run `python train.py stage=1` first or give stage.init_from=PATH")


def _resume(cfg: DictConfig) -> Path | None:
    return _checkpoint(cfg.resume, "resume", cfg.paths.output_dir, cfg.stage.name,
                       cfg.stage.name, "")


def _compile_args(t: DictConfig) -> dict:
    from .module import COMPILE

    value = str(t.get("compile", "none"))
    if value not in COMPILE:
        raise ConfigError(f"trainer.compile={value!r}: expected one of {COMPILE}")
    mode = t.get("compile_mode", None)
    modes = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
    if mode not in modes:
        raise ConfigError(f"trainer.compile_mode={mode!r}: expected null or one of {modes[1:]}")
    return {"compile": value, "compile_mode": mode,
            "compile_backend": str(t.get("compile_backend", "inductor"))}


def _train(cfg: DictConfig, run_dir: Path) -> None:
    import lightning as L
    import torch
    from lightning.pytorch.callbacks import (
        LearningRateMonitor,
        ModelCheckpoint,
        RichProgressBar,
        TQDMProgressBar,
    )
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from ..data.augment import AugmentConfig
    from ..data.datamodule import AUGMENT_ON, HOEDataModule
    from ..losses.objective import LossWeights
    from ..models.network import NetConfig
    from .module import HOEModule, OptimConfig, RankedData

    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    resume = _resume(cfg)
    if resume is not None:
        run_dir = resume.parent.parent  # continue in the interrupted run's folder
    init = _init_checkpoint(cfg) if resume is None else None
    gpu = torch.cuda.is_available() and cfg.trainer.accelerator in ("auto", "gpu", "cuda")
    t = cfg.trainer
    precision = ("bf16-mixed" if gpu else "32-true") if t.precision == "auto" else t.precision
    channels_last = gpu if t.channels_last == "auto" else bool(t.channels_last)
    sync_bn = t.get("sync_batchnorm", False)
    if sync_bn == "auto":
        sync_bn = gpu
    elif not isinstance(sync_bn, bool):
        raise ConfigError(f"trainer.sync_batchnorm={sync_bn!r}: expected auto, true or false")
    elif sync_bn and not gpu:
        raise ConfigError("trainer.sync_batchnorm=true: SyncBatchNorm needs CUDA devices; "
                          "use auto or false on the CPU")
    try:
        optim = OptimConfig(**OmegaConf.to_container(t.optim),
                            lr_scaling=str(t.get("lr_scaling", "none")))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"trainer.lr_scaling / trainer.optim: {exc}") from exc
    compile_args = _compile_args(t)
    augment_on = str(cfg.data.get("augment_on", "auto"))
    if augment_on not in ("auto", *AUGMENT_ON):
        raise ConfigError(f"data.augment_on={augment_on!r}: expected auto, "
                          f"{' or '.join(AUGMENT_ON)}")
    if augment_on == "auto":  # on a GPU the warps would cap the loader workers
        augment_on = "device" if gpu else "loader"
    regressor = _joint_regressor(cfg)

    net = NetConfig(heatmap_size=int(cfg.model.heatmap_size), pretrained=cfg.model.pretrained,
                    decoder_channels=tuple(cfg.model.decoder_channels),
                    head_hidden=int(cfg.model.head_hidden), dropout=float(cfg.model.dropout))
    weights = LossWeights(**OmegaConf.to_container(cfg.losses.weights))
    # Seeded again here: the initialisation must not depend on whether the joint regressor was
    # fitted (which draws from the global generator) or loaded, so that every rank (and every
    # later run) starts from the same weights.
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    module = HOEModule(stage=int(cfg.stage.number), net=net, weights=weights,
                       joint_regressor=regressor, optim=optim, channels_last=channels_last,
                       penetration=bool(cfg.losses.penetration),
                       batch_size=int(cfg.data.batch_size), **compile_args)
    if init is not None:
        state = torch.load(init, map_location="cpu", weights_only=False)["state_dict"]
        missing, unexpected = module.load_state_dict(state, strict=False)
        bad = [k for k in missing if not k.startswith(("joint_regressor.", "hand_model."))]
        if bad or unexpected:
            raise ConfigError(f"stage.init_from={str(init)!r}: checkpoint does not fit the "
                              f"model (missing {bad[:5]}, unexpected {list(unexpected)[:5]})")
        print(f"train.py: stage {cfg.stage.number} starts from {init}", file=sys.stderr)

    d = cfg.data
    dm = HOEDataModule(_sources(cfg), batch_size=int(d.batch_size),
                       workers=int(d.loader_workers), epoch_size=d.epoch_size,
                       augment=AugmentConfig(**OmegaConf.to_container(d.augment)),
                       seed=int(cfg.seed), pin_memory=gpu, augment_on=augment_on)

    c = cfg.callbacks
    callbacks = [ModelCheckpoint(dirpath=run_dir / "checkpoints", monitor=c.checkpoint.monitor,
                                 mode=c.checkpoint.mode, save_top_k=int(c.checkpoint.save_top_k),
                                 save_last=bool(c.checkpoint.save_last),
                                 filename="best-{epoch:03d}")]
    if c.progress == "rich":
        callbacks.append(RichProgressBar())
    elif c.progress == "tqdm":
        callbacks.append(TQDMProgressBar())
    loggers = []
    if cfg.logger.tensorboard:
        loggers.append(TensorBoardLogger(save_dir=str(run_dir), name="", version="tensorboard"))
    if cfg.logger.csv:
        loggers.append(CSVLogger(save_dir=str(run_dir), name="", version="csv"))
    if c.lr_monitor and loggers:
        callbacks.append(LearningRateMonitor(logging_interval="step"))
    trainer = L.Trainer(
        accelerator=t.accelerator, devices=t.devices, strategy=t.strategy,
        sync_batchnorm=sync_bn, use_distributed_sampler=False,  # the loaders shard themselves
        max_epochs=int(t.max_epochs), max_steps=int(t.max_steps), max_time=t.max_time,
        precision=precision,
        gradient_clip_val=float(t.gradient_clip_val), log_every_n_steps=int(t.log_every_n_steps),
        val_check_interval=t.val_check_interval, limit_val_batches=t.limit_val_batches,
        num_sanity_val_steps=int(t.num_sanity_val_steps), deterministic=bool(t.deterministic),
        default_root_dir=str(run_dir), logger=loggers or False, callbacks=callbacks,
        enable_progress_bar=c.progress != "none", enable_model_summary=False)
    if trainer.is_global_zero:
        write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    trainer.fit(module, datamodule=RankedData(dm),
                ckpt_path=str(resume) if resume is not None else None)
    if trainer.is_global_zero:
        print(f"train.py: stage {cfg.stage.number} finished; checkpoints in "
              f"{run_dir / 'checkpoints'}", file=sys.stderr)


def main(cfg: DictConfig, run_dir: Path) -> int:
    try:
        if cfg.task == "joint_regressor":
            _joint_regressor(cfg, refit=True)
            return 0
        if cfg.task != "train":
            raise ConfigError(f"task={cfg.task!r}: expected 'train' or 'joint_regressor'")
        _train(cfg, run_dir)
        return 0
    except ConfigError as exc:
        print(f"train.py: {exc}", file=sys.stderr)
        return 2

