"""The run folders of ``train.py``: where a run writes, which run ``latest`` means (for
``resume``, ``stage.init_from`` and ``eval.py checkpoint``), a run's ``status.yaml``, and the
removal of a failed start.

A run folder is ``OUTPUT_DIR/train/<stage>/<time>/`` with ``config.yaml`` (the resolved
configuration it was started with, never rewritten), ``checkpoints/last.ckpt``, and
``status.yaml``: ``state`` (running, interrupted, failed or finished), ``global_step``, once
stopped early the command that resumes it, and ``saved`` / ``saved_step``: when last.ckpt was
last written and at which step. "latest" is the run that saved last (:func:`latest_run`).
Hydra's run folder comes from :func:`run_folder` (registered as the ``hoe_run_dir`` resolver
of ``conf/config.yaml``), so a resumed run logs into its own folder from the first line.
Light: pathlib, yaml and OmegaConf only.
"""

from __future__ import annotations

import dataclasses
import datetime
import shutil
from collections.abc import Callable
from pathlib import Path

import yaml
from omegaconf import OmegaConf

from ..atomic import write_text

__all__ = ["STATES", "Run", "NoRunError", "runs", "latest_run", "passed_over", "run_of",
           "run_folder", "hydra_subdir", "register_resolvers", "read_status", "write_status",
           "record_save", "remove_failed_start"]

STATES = ("running", "interrupted", "failed", "finished")
_TIME = "%Y-%m-%d_%H-%M-%S"


def run_of(checkpoint) -> Path | None:
    """The run folder of a checkpoint ``RUN/checkpoints/NAME.ckpt`` (RUN holding its
    ``config.yaml``), or None for a checkpoint outside a run folder."""
    path = Path(checkpoint)
    run = path.parent.parent
    if path.parent.name != "checkpoints" or not (run / "config.yaml").is_file():
        return None
    return run


def read_status(run) -> dict:
    """``RUN/status.yaml`` as a dict ({} when missing or unreadable)."""
    try:
        data = yaml.safe_load((Path(run) / "status.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return {}
    return data if isinstance(data, dict) else {}


_SAVED = ("saved", "saved_step")  # kept by write_status: they describe the checkpoint


def _now(timespec: str = "seconds") -> str:
    return datetime.datetime.now().isoformat(timespec=timespec)


def write_status(run, state: str, **info) -> None:
    """Write ``RUN/status.yaml`` (atomically): ``state`` (one of :data:`STATES`), the time,
    the file's ``saved`` / ``saved_step`` (see :func:`record_save`), and ``info`` (plain
    values)."""
    if state not in STATES:
        raise ValueError(f"write_status: state={state!r}: expected one of {STATES}")
    old = read_status(run)
    data = {"state": state, "updated": _now(), **{k: old[k] for k in _SAVED if k in old},
            **info}
    write_text(Path(run) / "status.yaml", yaml.safe_dump(data, sort_keys=False))


def record_save(run, global_step: int) -> None:
    """Note in ``RUN/status.yaml`` that ``checkpoints/last.ckpt`` was just written at
    ``global_step``: ``saved`` (the local time, ISO 8601 to the millisecond) and
    ``saved_step``; the rest of the file stays."""
    data = read_status(run) or {"state": "running"}
    data.update(saved=_now("milliseconds"), saved_step=int(global_step))
    write_text(Path(run) / "status.yaml", yaml.safe_dump(data, sort_keys=False))


@dataclasses.dataclass(frozen=True)
class Run:
    """A run folder with a ``checkpoints/last.ckpt``. state: its ``status.yaml``'s (finished
    for a run from before status files); step: the checkpoint's global step (None when
    unknown); saved: when last.ckpt was written (``status.yaml``'s ``saved``, else the file's
    modification time), seconds since the epoch."""

    folder: Path
    state: str
    step: int | None
    saved: float

    @property
    def checkpoint(self) -> Path:
        return self.folder / "checkpoints" / "last.ckpt"

    def __str__(self) -> str:
        return f"{self.folder} ({self.state}" + (
            f" at step {self.step})" if self.step is not None else ")")


class NoRunError(ValueError):
    """No run is what ``latest`` asks for; the message names what was looked for."""


def _saved_time(status: dict, ckpt: Path) -> float:
    try:
        return datetime.datetime.fromisoformat(str(status["saved"])).timestamp()
    except (KeyError, ValueError):
        return ckpt.stat().st_mtime


def runs(output_dir, stage_name: str) -> list[Run]:
    """Every run of ``output_dir/train/<stage_name>/`` with a last.ckpt, the one that saved
    last first (ties: the later folder name first)."""
    found = []
    for ckpt in Path(output_dir).glob(f"train/{stage_name}/*/checkpoints/last.ckpt"):
        folder = ckpt.parent.parent
        status = read_status(folder)
        state = status.get("state", "unreadable status.yaml" if
                           (folder / "status.yaml").exists() else "finished")
        step = status.get("saved_step", status.get("global_step"))
        found.append(Run(folder, str(state),
                         step if isinstance(step, int) else None, _saved_time(status, ckpt)))
    return sorted(found, key=lambda r: (r.saved, r.folder.name), reverse=True)


def _stage_words(stage_name: str) -> str:
    return f"stage-{stage_name[1:]}" if stage_name[1:].isdigit() else stage_name


def latest_run(output_dir, stage_name: str, said: str, *, finished: bool = False,
               accept: Callable[[Run], bool] | None = None, wanted: str = "",
               train: str = "") -> tuple[Run, list[Run]]:
    """The run ``said`` (e.g. ``"checkpoint=latest"``) means: the run of ``stage_name`` (that
    ``accept`` takes, described by ``wanted``, e.g. "trained with X") that saved last;
    ``finished``: the last one that finished. Returns it and the runs that saved later but were
    passed over for their state (running, interrupted, failed), which the caller must name
    (:func:`passed_over`). Raises :class:`NoRunError` when there is none, naming the folder,
    what was looked for and the unfinished runs, with the command that finishes one or
    (``train``: the overrides it needs) trains one."""
    candidates = [r for r in runs(output_dir, stage_name) if accept is None or accept(r)]
    skipped = []
    for run in candidates:
        if not finished or run.state == "finished":
            return run, skipped
        skipped.append(run)
    where = Path(output_dir) / "train" / stage_name
    key = said.partition("=")[0]
    stage = f"python train.py stage={stage_name[1:]}"
    what = (f"{said}: no {'finished ' if finished else ''}{_stage_words(stage_name)} run"
            f"{' ' + wanted if wanted else ''} with a checkpoints/last.ckpt under {where}")
    if not skipped:
        raise NoRunError(f"{what}; train one with `{stage}{' ' + train if train else ''}` or "
                         f"give {key}=PATH")
    raise NoRunError(f"{what}; not finished: {', '.join(map(str, skipped))}; finish it with "
                     f"`{stage} resume={skipped[0].checkpoint}` or give {key}=PATH")


def passed_over(said: str, chosen: Run, skipped: list[Run]) -> str | None:
    """The line that names the later runs ``said`` (e.g. ``"checkpoint=latest"``) passed over
    for ``chosen`` (None when none)."""
    if not skipped:
        return None
    return (f"{said}: {chosen}, the last finished run; passed over the later unfinished "
            f"{', '.join(map(str, skipped))}")


def run_folder(output_dir, task, stage_name, resume) -> str:
    """Hydra's run folder: the folder of the run that ``resume`` continues (``latest``: the
    run of ``stage_name`` that saved last, whatever its state; a path: that checkpoint's run)
    when there is one, else a new ``output_dir/task/stage_name/<time>`` (``_2``, ``_3``, ...
    appended when that exists). Whatever ``resume`` names that is no run is left for
    ``train.py`` to report."""
    if resume is not None and task == "train":
        if resume == "latest":
            found = runs(output_dir, stage_name)
            ckpt = found[0].checkpoint if found else None
        else:
            ckpt = Path(resume)
        run = run_of(ckpt) if ckpt is not None and ckpt.is_file() else None
        if run is not None:
            return str(run)
    base = Path(output_dir) / str(task) / str(stage_name) / datetime.datetime.now().strftime(_TIME)
    folder, n = base, 1
    while folder.exists():
        n += 1
        folder = base.with_name(f"{base.name}_{n}")
    return str(folder)


def hydra_subdir(resume) -> str | None:
    """Hydra's ``output_subdir``: ``.hydra`` for a new run; none for a resumed one, whose
    ``.hydra/`` stays that of its start (the resume's overrides go to ``resume-<time>.yaml``)."""
    return ".hydra" if resume is None else None


def register_resolvers() -> None:
    """Register ``hoe_run_dir`` and ``hoe_hydra_subdir`` (cached: one answer per process, as
    Hydra reads the run folder more than once)."""
    for name, fn in (("hoe_run_dir", run_folder), ("hoe_hydra_subdir", hydra_subdir)):
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=True)


def remove_failed_start(run_dir) -> bool:
    """Remove ``run_dir`` if the run never wrote a checkpoint (a failed or interrupted start:
    what Hydra made for it is all it holds). Returns whether it was removed."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or any((run_dir / "checkpoints").glob("*.ckpt")):
        return False
    shutil.rmtree(run_dir, ignore_errors=True)
    for parent in (run_dir.parent, run_dir.parent.parent):  # <stage>/, <task>/ when empty
        try:
            parent.rmdir()
        except OSError:
            break
    return True
