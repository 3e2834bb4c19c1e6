"""What ``python train.py`` does, from its Hydra configuration (see ``conf/``).

- ``task=train``: the data (the synthetic default is generated on first use), the frozen joint
  regressor (fitted on first use when its file is missing), the Lightning module of ``stage``,
  its loggers and callbacks, then ``Trainer.fit``. Stage 2 starts from ``stage.init_from``: a
  checkpoint path or "latest" (the stage-1 run that finished last; later unfinished runs are
  named). ``resume`` continues an
  interrupted run of the same stage in its own folder, at the sample of the epoch's order it
  stopped at (:class:`~hoe_train.data.datamodule.ResumableLoader`).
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

import datetime
import functools
import logging
import os
import signal
import sys
import warnings
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf

from ..atomic import write_text
from ..config_schema import ConfigError, leaves
from .folders import (
    NoRunError,
    latest_run,
    passed_over,
    read_status,
    record_save,
    remove_failed_start,
    run_of,
    write_status,
)
from .schema import SCHEMA, problems

__all__ = ["main", "ConfigError"]

log = logging.getLogger("train")

# Lightning's start-up lines that say nothing about this run (rank_zero_info), and warnings
# about what is meant so: the frozen joint regressor and hand model stay in eval mode; a
# resumed run's checkpoint folder is not empty; Lightning's own pytree deprecation; a run
# shorter than log_every_n_steps (StepLog logs its first and last steps).
_NOISE = ("TPU available", "HPU available", "💡 Tip", "`Trainer(limit_val_batches=1.0)`",
          "`Trainer(val_check_interval=1.0)`", "Loading `train_dataloader` to estimate")
_WARNINGS = (r"Found \d+ module\(s\) in eval mode", r"Checkpoint directory .* exists and is not",
             r".*isinstance\(treespec, LeafSpec\)",
             r"The number of training batches \(\d+\) is smaller than the logging interval")


def _child_rank() -> bool:
    """Whether this process is a rank other than zero that Lightning (or a cluster) started."""
    return any(os.environ.get(k, "0") != "0" for k in ("LOCAL_RANK", "NODE_RANK", "RANK"))


def _quiet_lightning() -> None:
    """Each Lightning line once: ``import lightning`` gives the ``lightning`` logger a console
    handler of its own besides propagating to the root, where Hydra's console and train.log
    handlers already are; and no start-up lines that say nothing about the run."""
    if logging.getLogger().handlers:
        lg = logging.getLogger("lightning")
        for h in list(lg.handlers):
            lg.removeHandler(h)

    def keep(record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_NOISE)

    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(keep)
    for pattern in _WARNINGS:
        warnings.filterwarnings("ignore", message=pattern)


def regressor_report(metrics: dict) -> str:
    """The joint regressor's held-out error in words: poses drawn apart from its fit, errors
    in mm with two significant digits (the linear part is exact to float32 rounding, so the
    error is micrometres, not zero)."""
    return (f"joint regressor: error on {metrics['n_val']:,} held-out poses (not used in the "
            f"fit) mean {metrics['val_mpjpe_m'] * 1000:.2g} mm, max "
            f"{metrics['val_max_error_m'] * 1000:.2g} mm")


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
    log.info(f"fitting the joint regressor J(beta, theta) ({jr.steps} steps) -> {path}")
    model, metrics = fit_joint_regressor(steps=int(jr.steps), batch=int(jr.batch),
                                         lr=float(jr.lr), seed=int(cfg.seed))
    save_joint_regressor(model, path)
    log.info(regressor_report(metrics))
    return model


def _sources(cfg: DictConfig):
    from ..data.datamodule import Source
    from ..data.default import ensure_synthetic

    d = cfg.data
    kw = {"workers": int(d.workers), "hand_only": float(d.hand_only),
          "object_only": float(d.object_only), "device": str(d.device),
          "batch_size": int(d.gen_batch_size)}
    train = ensure_synthetic(d.cache_dir, int(d.n), int(d.seed), **kw)
    val = ensure_synthetic(d.cache_dir, int(d.val_n), int(d.val_seed), **kw)
    return [Source("synthetic", str(train), str(val), float(d.weight))]


def _init_checkpoint(cfg: DictConfig) -> Path | None:
    """``stage.init_from``: None, a path (checked by the schema), or the last.ckpt of the
    stage-1 run that finished last (:func:`~hoe_train.training.folders.latest_run`)."""
    value = cfg.stage.init_from
    if value != "latest":
        return None if value is None else Path(value)
    try:
        run, skipped = latest_run(cfg.paths.output_dir, "s1", "stage.init_from=latest",
                                  finished=True)
    except NoRunError as exc:
        raise ConfigError(str(exc)) from exc
    note = passed_over("stage.init_from=latest", run, skipped)
    if note:
        log.warning(note)
    return run.checkpoint


def _resume(cfg: DictConfig, run_dir: Path) -> Path | None:
    """The checkpoint ``resume`` continues from, in ``run_dir`` (the folder Hydra was given by
    :func:`~hoe_train.training.folders.run_folder`), or None."""
    value = cfg.resume
    if value is None:
        return None
    if value == "latest":
        ckpt = run_dir / "checkpoints" / "last.ckpt"
        if not ckpt.is_file() or run_of(ckpt) is None:
            try:  # no run at all (run_folder gave a new folder): the resolver's message
                latest_run(cfg.paths.output_dir, cfg.stage.name, "resume=latest")
            except NoRunError as exc:
                raise ConfigError(str(exc)) from exc
            raise ConfigError(f"resume=latest: {run_dir} has no checkpoints/last.ckpt")
        return ckpt
    ckpt = Path(value)
    run = run_of(ckpt)
    if run is None:
        raise ConfigError(f"resume={value!r}: not a checkpoint of a run folder (expected "
                          "RUN/checkpoints/NAME.ckpt beside RUN/config.yaml)")
    if run.resolve() != run_dir.resolve():
        raise ConfigError(f"resume={value!r}: its run {run} is not this session's folder "
                          f"{run_dir} (give hydra.run.dir only with a new run)")
    return ckpt


def _given(overrides) -> list[tuple[str, str]]:
    """(key, override) of each command-line override that sets a key or a group."""
    out = []
    for item in overrides:
        key = item.partition("=")[0].strip().lstrip("+~")
        if key and key != "resume" and not key.startswith("hydra"):
            out.append((key, item))
    return out


def _resumed_config(cfg: DictConfig, run_dir: Path, ckpt: Path, overrides) -> tuple[
        DictConfig, dict]:
    """The configuration of a resumed run: its saved ``config.yaml``, with the keys given on
    this command line (``overrides``) on top (and today's defaults for any setting the saved
    file predates). Returns it and ``{key: {"was", "now"}}`` for every value that changed.
    model.*, stage.* and config groups cannot change: the checkpoint fixes them."""
    saved = leaves(OmegaConf.load(run_dir / "config.yaml"))
    given = _given(overrides)
    for key, item in given:
        if "." not in key and OmegaConf.is_dict(cfg.get(key)) and key != "stage":
            raise ConfigError(f"{item}: a config group cannot change on resume; give the keys "
                              f"to change instead ({key}.KEY=VALUE)")
    effective = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    changed = {}
    for key in SCHEMA:
        mine = any(key == g or key.startswith(g + ".") for g, _ in given)
        if key == "resume" or key not in saved:
            continue
        if not mine:
            OmegaConf.update(effective, key, saved[key], merge=False)
            continue
        now = OmegaConf.select(effective, key)
        now = OmegaConf.to_container(now) if OmegaConf.is_config(now) else now
        if now != saved[key]:
            if key.split(".")[0] in ("model", "stage"):
                raise ConfigError(f"{key}={now}: cannot change on resume (the run of {ckpt} has "
                                  f"{saved[key]}; start a new run instead)")
            changed[key] = {"was": saved[key], "now": now}
    effective.resume = str(ckpt)
    found = problems(effective)
    if found:
        raise ConfigError("\n".join(f"resuming {run_dir}: {p}" for p in found))
    return effective, changed


def _startup_sigterm(signum, frame):
    raise SystemExit(128 + signum)  # before fit: stop, so that a failed start is cleaned up


def main(cfg: DictConfig, run_dir: Path, overrides=()) -> int:
    """Run ``train.py`` with the composed ``cfg`` in Hydra's ``run_dir``; ``overrides``: the
    command line's (for a resume). Returns the exit code: 0, 2 for a configuration error (the
    message names the key, the value and what was expected; nothing is started), 130 / 143
    after Ctrl-C / SIGTERM (checkpoints/last.ckpt written, resume=latest continues). A run
    stopped before its first checkpoint leaves no folder."""
    run_dir = Path(run_dir)
    child = _child_rank()
    resumed, code = False, 1
    try:
        signal.signal(signal.SIGTERM, _startup_sigterm)
    except ValueError:  # not the main thread
        pass
    try:
        found = problems(cfg)
        if found:
            raise ConfigError("\n".join(found))
        if cfg.task == "joint_regressor":
            _joint_regressor(cfg, refit=True)
            code = 0
            return code
        resume = _resume(cfg, run_dir)
        changed = {}
        if resume is not None:
            resumed = True
            cfg, changed = _resumed_config(cfg, run_dir, resume, overrides)
        init = _init_checkpoint(cfg) if resume is None else None
        code = _train(cfg, run_dir, resume, init, child, overrides, changed)
        return code
    except ConfigError as exc:
        for line in str(exc).splitlines():
            print(f"train.py: {line}", file=sys.stderr)
        code = 2
        return code
    except KeyboardInterrupt:
        print("train.py: interrupted before training started", file=sys.stderr)
        code = 130
        return code
    finally:
        if code != 0 and not resumed and not child and remove_failed_start(run_dir) \
                and code != 2:
            print(f"train.py: no checkpoint was written; removed {run_dir}", file=sys.stderr)


def _trainer_args(cfg: DictConfig, gpu: bool) -> dict:
    t = cfg.trainer
    sync_bn = t.sync_batchnorm
    if sync_bn == "auto":
        sync_bn = gpu
    elif sync_bn and not gpu:
        raise ConfigError("trainer.sync_batchnorm=true: SyncBatchNorm needs CUDA devices; "
                          "use auto or false on the CPU")
    precision = ("bf16-mixed" if gpu else "32-true") if t.precision == "auto" else t.precision
    return dict(
        accelerator=t.accelerator, devices=t.devices, strategy=t.strategy,
        sync_batchnorm=sync_bn, use_distributed_sampler=False,  # the loaders shard themselves
        max_epochs=int(t.max_epochs), max_steps=int(t.max_steps), max_time=t.max_time,
        precision=precision, gradient_clip_val=float(t.gradient_clip_val),
        log_every_n_steps=int(t.log_every_n_steps), val_check_interval=t.val_check_interval,
        limit_val_batches=t.limit_val_batches, num_sanity_val_steps=int(t.num_sanity_val_steps),
        deterministic=t.deterministic, enable_model_summary=False)


def _stage_command(cfg: DictConfig) -> str:
    return f"python train.py stage={cfg.stage.number} resume=latest"


def _train(cfg: DictConfig, run_dir: Path, resume: Path | None, init: Path | None,
           child: bool, overrides, changed: dict) -> int:
    import lightning as L
    import torch
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import TensorBoardLogger
    from lightning.pytorch.utilities.exceptions import MisconfigurationException

    from ..data.augment import AugmentConfig
    from ..data.datamodule import HOEDataModule
    from ..losses.objective import LossWeights
    from ..models.network import NetConfig
    from .callbacks import (
        CtrlCStops,
        KeptRowsCSVLogger,
        LastCheckpoint,
        RichBar,
        StepLog,
        TQDMBar,
        step_logger,
    )
    from .module import HOEModule, OptimConfig, RankedData

    _quiet_lightning()
    stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    start_step = 0
    if resume is not None:
        start_step = int(torch.load(resume, map_location="cpu", mmap=True,
                                    weights_only=False)["global_step"])
    if not child:
        if resume is None:
            write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        else:  # config.yaml stays the run's own; what this session changed goes beside it
            record = {"checkpoint": str(resume), "global_step": start_step,
                      "overrides": [o for _, o in _given(overrides)], "changed": changed}
            write_text(run_dir / f"resume-{stamp}.yaml", yaml.safe_dump(record, sort_keys=False))
            was = read_status(run_dir).get("state", "of unknown state")
            log.info(f"resuming {run_dir} ({was}) at step {start_step}"
                     + (f"; changed: {', '.join(changed)}" if changed else ""))
            if was == "running":
                log.warning(f"{run_dir}/status.yaml says running: its process ended without "
                            "recording it (killed), or it still runs; if it does, stop this "
                            "one (two runs would write one folder)")
        write_status(run_dir, "running", global_step=start_step)

    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    gpu = torch.cuda.is_available() and cfg.trainer.accelerator in ("auto", "gpu", "cuda")
    t = cfg.trainer
    channels_last = gpu if t.channels_last == "auto" else bool(t.channels_last)
    optim = OptimConfig(**OmegaConf.to_container(t.optim), lr_scaling=str(t.lr_scaling))
    augment_on = cfg.data.augment_on
    if augment_on == "auto":  # on a GPU the warps would cap the loader workers
        augment_on = "device" if gpu else "loader"
    trainer_args = _trainer_args(cfg, gpu)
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
                       batch_size=int(cfg.data.batch_size), compile=t.compile,
                       compile_mode=t.compile_mode, compile_backend=t.compile_backend)
    if init is not None:
        state = torch.load(init, map_location="cpu", weights_only=False)["state_dict"]
        missing, unexpected = module.load_state_dict(state, strict=False)
        bad = [k for k in missing if not k.startswith(("joint_regressor.", "hand_model."))]
        if bad or unexpected:
            raise ConfigError(f"stage.init_from={str(init)!r}: checkpoint does not fit the "
                              f"model (missing {bad[:5]}, unexpected {list(unexpected)[:5]})")
        log.info(f"stage {cfg.stage.number} starts from {init}")

    d = cfg.data
    dm = HOEDataModule(_sources(cfg), batch_size=int(d.batch_size),
                       workers=int(d.loader_workers), epoch_size=d.epoch_size,
                       augment=AugmentConfig(**OmegaConf.to_container(d.augment)),
                       seed=int(cfg.seed), pin_memory=gpu, augment_on=augment_on)

    c = cfg.callbacks
    ckpt_dir = run_dir / "checkpoints"
    stop = CtrlCStops()
    callbacks = [
        ModelCheckpoint(dirpath=ckpt_dir, monitor=c.checkpoint.monitor, mode=c.checkpoint.mode,
                        save_top_k=int(c.checkpoint.save_top_k), filename="best-{epoch:03d}"),
        LastCheckpoint(ckpt_dir, int(c.checkpoint.every_n_steps),
                       on_saved=None if child else functools.partial(record_save, run_dir)),
        stop, StepLog(step_logger(console=c.progress == "none"))]
    if c.progress == "rich":
        callbacks.append(RichBar())
    elif c.progress == "tqdm":
        callbacks.append(TQDMBar())
    loggers = []
    purge = start_step if resume is not None else None
    if cfg.logger.tensorboard:  # purge_step: TensorBoard hides the interrupted session's tail
        loggers.append(TensorBoardLogger(save_dir=str(run_dir), name="", version="tensorboard",
                                         purge_step=purge))
    if cfg.logger.csv:
        loggers.append(KeptRowsCSVLogger(save_dir=str(run_dir), name="", version="csv",
                                         purge_step=purge,
                                         flush_logs_every_n_steps=int(t.log_every_n_steps)))
    if c.lr_monitor and loggers:
        callbacks.append(LearningRateMonitor(logging_interval="step"))
    try:
        trainer = L.Trainer(**trainer_args, default_root_dir=str(run_dir),
                            logger=loggers or False, callbacks=callbacks,
                            enable_progress_bar=c.progress != "none")
    except (MisconfigurationException, ValueError) as exc:
        raise ConfigError(f"trainer: {exc}") from exc
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # Lightning's handler takes over in fit
    try:
        trainer.fit(module, datamodule=RankedData(dm),
                    ckpt_path=str(resume) if resume is not None else None)
    except SystemExit as exc:  # Lightning's answer to Ctrl-C (exit 1) or SIGTERM
        ctrl_c = stop.pressed or exc.code == 1
        if trainer.is_global_zero:
            saved = (ckpt_dir / "last.ckpt").is_file()
            write_status(run_dir, "interrupted", global_step=trainer.global_step,
                         resume=_stage_command(cfg) if saved else None)
            log.warning(f"stopped at step {trainer.global_step} by "
                        f"{'Ctrl-C' if ctrl_c else 'SIGTERM'}"
                        + (f"; continue with `{_stage_command(cfg)}`" if saved else ""))
        return 130 if ctrl_c else 143
    except BaseException as exc:
        if trainer.is_global_zero:
            write_status(run_dir, "failed", global_step=trainer.global_step,
                         error=f"{type(exc).__name__}: {exc}"[:500],
                         resume=_stage_command(cfg)
                         if (ckpt_dir / "last.ckpt").is_file() else None)
        raise
    if trainer.is_global_zero:
        write_status(run_dir, "finished", global_step=trainer.global_step)
        log.info(f"stage {cfg.stage.number} finished at step {trainer.global_step}; "
                 f"checkpoints in {ckpt_dir}")
    return 0
