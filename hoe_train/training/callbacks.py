"""The Lightning callbacks and loggers of ``train.py``: resumable checkpoints, Ctrl-C as a
clean stop, loss lines in ``train.log``, progress bars with a real rate, and a CSV logger that
keeps a resumed run's earlier rows.

- :class:`LastCheckpoint`: Lightning's ``ModelCheckpoint`` writing ``last.ckpt`` only, every
  ``every_n_steps`` optimiser steps, at every epoch's end (after its validation) and at the
  end of the run, and on an exception inside ``fit`` (SIGTERM, Ctrl-C, an error).
- :class:`CtrlCStops`: the first Ctrl-C inside ``fit`` is handled as SIGTERM is by Lightning
  (the loop stops at the end of the step, ``SIGTERMException``, so the checkpoint is that of a
  whole step; under DDP every rank stops at the same step); a second Ctrl-C interrupts at once.
- :class:`StepLog`: the train losses as one line in ``train.log`` every ``log_every_n_steps``
  steps and at a session's first and last step (also as logger rows there when Lightning's
  interval would skip them, so a run shorter than the interval still logs its losses), and
  the validation values after each validation.
"""

from __future__ import annotations

import csv
import logging
import os
import signal
from datetime import timedelta

from lightning.pytorch import Callback
from lightning.pytorch.callbacks import ModelCheckpoint, RichProgressBar, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment

from ..atomic import atomic_open

__all__ = ["LastCheckpoint", "CtrlCStops", "StepLog", "RichBar", "TQDMBar", "KeptRowsCSVLogger",
           "step_logger"]

log = logging.getLogger("train")


class LastCheckpoint(ModelCheckpoint):
    """``dirpath/last.ckpt`` every ``every_n_steps`` optimiser steps, at the end of every
    training epoch and of training, and on an exception inside ``fit`` (on one process; under
    DDP only on SIGTERM or Ctrl-C, where every rank stops at the same step: a save after an
    error on one rank would wait for the others forever). Always overwritten in place.
    on_saved: called with the global step on rank zero after each save (train.py records it
    in status.yaml)."""

    def __init__(self, dirpath, every_n_steps: int, on_saved=None):
        super().__init__(dirpath=dirpath, save_top_k=0, save_last=True,
                         every_n_train_steps=int(every_n_steps), enable_version_counter=False)
        self._on_saved = on_saved

    def _save_last_checkpoint(self, trainer, monitor_candidates) -> None:
        super()._save_last_checkpoint(trainer, monitor_candidates)  # it always writes
        if self._on_saved is not None and trainer.is_global_zero:
            self._on_saved(trainer.global_step)

    def _save_now(self, trainer) -> None:
        if not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._save_now(trainer)

    def on_train_end(self, trainer, pl_module) -> None:
        self._save_now(trainer)

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        from lightning.pytorch.utilities.exceptions import SIGTERMException

        if trainer.sanity_checking or trainer.global_step == 0:
            return
        if trainer.world_size > 1 and not isinstance(exception, SIGTERMException):
            return
        self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))


class CtrlCStops(Callback):
    """During ``fit``, the first Ctrl-C (SIGINT) raises SIGTERM in this process, which
    Lightning handles: the loop ends after the current step (or validation batch) with
    ``SIGTERMException``, and :class:`LastCheckpoint` saves. A second Ctrl-C raises
    ``KeyboardInterrupt`` at once. ``pressed``: whether Ctrl-C stopped the run."""

    def __init__(self):
        self.pressed = False
        self._previous = None
        self._pid = os.getpid()

    def _handler(self, signum, frame) -> None:
        if os.getpid() != self._pid:  # a forked DataLoader worker: the main process decides
            return
        signal.signal(signal.SIGINT, signal.default_int_handler)  # the next one: at once
        if not self.pressed:
            self.pressed = True
            log.warning("Ctrl-C: stopping after this step, then writing checkpoints/last.ckpt "
                        "(Ctrl-C again stops at once)")
            os.kill(os.getpid(), signal.SIGTERM)

    def on_fit_start(self, trainer, pl_module) -> None:
        self._pid = os.getpid()
        try:
            self._previous = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread: leave Ctrl-C alone
            self._previous = None

    def _restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def on_fit_end(self, trainer, pl_module) -> None:
        self._restore()

    def on_exception(self, trainer, pl_module, exception) -> None:
        self._restore()


def step_logger(console: bool) -> logging.Logger:
    """The ``train.steps`` logger of :class:`StepLog`: into the root's log files (Hydra's
    ``train.log``), and onto its console too when ``console`` (no progress bar)."""
    logger = logging.getLogger("train.steps")
    logger.propagate = False
    logger.setLevel(logging.INFO)
    for h in list(logger.handlers):
        logger.removeHandler(h)
    for h in logging.getLogger().handlers:
        if isinstance(h, logging.FileHandler) or console:
            logger.addHandler(h)
    return logger


def _format(values: dict) -> str:
    return " ".join(f"{k} {v:.4g}" for k, v in values.items())


class StepLog(Callback):
    """Train losses and validation values into ``logger`` (see :func:`step_logger`): a line
    every ``trainer.log_every_n_steps`` steps and at the first and the last step of a session;
    at those two also logger rows (CSV, TensorBoard) where Lightning's interval skips them."""

    def __init__(self, logger: logging.Logger):
        self.logger = logger
        self._first = None

    def on_train_start(self, trainer, pl_module) -> None:
        self._first = trainer.global_step + 1  # the first step of this session (resumes too)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step  # optimiser steps done, this one included
        every = max(int(trainer.log_every_n_steps), 1)
        last = step >= trainer.estimated_stepping_batches or trainer.should_stop
        lightning_logs = step % every == 0  # Lightning's row of this step comes after this hook
        if not (lightning_logs or last or step == self._first):
            return
        values = {k.removeprefix("train/"): float(v) for k, v in trainer.callback_metrics.items()
                  if k.startswith("train/")}
        if not values:
            return
        if not lightning_logs and trainer.is_global_zero:
            row = {f"train/{k}": v for k, v in values.items()}
            row["epoch"] = trainer.current_epoch
            for lg in trainer.loggers:
                lg.log_metrics(row, step=step - 1)  # Lightning's row index of this step
        lr = trainer.optimizers[0].param_groups[0]["lr"] if trainer.optimizers else None
        total = values.pop("total", None)
        head = f"step {step}/{trainer.estimated_stepping_batches} (epoch {trainer.current_epoch})"
        parts = [head, f"total {total:.4g}" if total is not None else "", _format(values)]
        if lr is not None:
            parts.append(f"lr {lr:.3g}")
        if trainer.is_global_zero:
            self.logger.info(" | ".join(p for p in parts if p))

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        values = {k.removeprefix("val/"): float(v) for k, v in trainer.callback_metrics.items()
                  if k.startswith("val/")}
        if values:
            self.logger.info(f"validation after step {trainer.global_step} (epoch "
                             f"{trainer.current_epoch}): {_format(values)}")


def _no_version(items: dict) -> dict:
    items.pop("v_num", None)  # the loggers' version ("tensorboard_csv"), no information
    return items


class _Pace:
    """Steps per second of a rich task since the first completed step it was shown with (so
    the start-up before the first step, and a resumed epoch's jump, are not counted)."""

    def __init__(self):
        self._first: dict = {}

    def rate(self, task) -> float | None:
        if not task.completed or task.elapsed is None:
            return None
        first = self._first.get(task.id)
        if first is None or first[1] > task.completed:
            self._first[task.id] = (task.elapsed, task.completed)
            return None
        dt, dn = task.elapsed - first[0], task.completed - first[1]
        return dn / dt if dt > 0 and dn > 0 else None


class RichBar(RichProgressBar):
    """Lightning's rich bar with the rate averaged since the first step (rich's own estimate
    looks back 30 s only, so steps slower than that showed 0.00it/s and no ETA), an ETA from
    it, and no ``v_num``."""

    def configure_columns(self, trainer) -> list:
        from rich.progress import ProgressColumn
        from rich.text import Text

        pace, theme = _Pace(), self.theme

        class Rate(ProgressColumn):
            def render(self, task):
                r = pace.rate(task)
                shown = "-" if r is None else f"{r:.2f} it/s" if r >= 1 else f"{1 / r:.1f} s/it"
                return Text(shown, style=theme.processing_speed)

        class Times(ProgressColumn):
            max_refresh = 0.5

            def render(self, task):
                elapsed = task.finished_time if task.finished else task.elapsed
                r = pace.rate(task)
                left = None
                if r and task.total not in (None, float("inf")):
                    left = max(task.total - task.completed, 0) / r
                show = [("-:--:--" if t is None else str(timedelta(seconds=int(t))))
                        for t in (elapsed, left)]
                return Text(f"{show[0]} • {show[1]}", style=theme.time)

        columns = super().configure_columns(trainer)
        return [*columns[:3], Times(), Rate()]

    def get_metrics(self, trainer, pl_module):
        return _no_version(super().get_metrics(trainer, pl_module))


class TQDMBar(TQDMProgressBar):
    """Lightning's tqdm bar without ``v_num``."""

    def get_metrics(self, trainer, pl_module):
        return _no_version(super().get_metrics(trainer, pl_module))


class _KeptRows(ExperimentWriter):
    """Lightning's CSV writer, except that an existing ``metrics.csv`` is kept (Lightning
    deletes it when the folder is not empty): a resumed run appends to it, less the rows of
    steps >= ``purge_step`` (those the resumed run logs again)."""

    def __init__(self, log_dir: str, purge_step: int | None):
        self._purge_step = purge_step
        super().__init__(log_dir)

    def _check_log_dir_exists(self) -> None:  # called by __init__ instead of the deletion
        path = self.metrics_file_path
        if not os.path.isfile(path):
            return
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows, header = list(reader), list(reader.fieldnames or [])
        self.metrics_keys = header
        if self._purge_step is None:
            return
        kept = [r for r in rows if not r.get("step") or int(r["step"]) < self._purge_step]
        if len(kept) != len(rows):
            with atomic_open(path, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=header)
                writer.writeheader()
                writer.writerows(kept)


class KeptRowsCSVLogger(CSVLogger):
    """``CSVLogger`` whose ``metrics.csv`` survives a resume (see :class:`_KeptRows`);
    ``purge_step``: the resumed checkpoint's global step (rows from it on are dropped)."""

    def __init__(self, *args, purge_step: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._purge_step = purge_step

    @property
    @rank_zero_experiment
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _KeptRows(self.log_dir, self._purge_step)
        return self._experiment
