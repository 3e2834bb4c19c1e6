"""The run folders of ``train.py``: where a run writes, which runs ``resume=latest`` and
``stage.init_from=latest`` mean, a run's ``status.yaml``, and the removal of a failed start.

A run folder is ``OUTPUT_DIR/train/<stage>/<time>/`` with ``config.yaml`` (the resolved
configuration it was started with, never rewritten), ``checkpoints/last.ckpt``, and
``status.yaml``: ``state`` (running, interrupted, failed or finished), ``global_step`` and, once
stopped early, the command that resumes it. Hydra's run folder comes from :func:`run_folder`
(registered as the ``hoe_run_dir`` resolver of ``conf/config.yaml``), so a resumed run logs into
its own folder from the first line. Light: pathlib, yaml and OmegaConf only.
"""

from __future__ import annotations

import datetime
import shutil
from pathlib import Path

import yaml
from omegaconf import OmegaConf

from ..atomic import write_text

__all__ = ["STATES", "latest_checkpoint", "run_of", "run_folder", "hydra_subdir",
           "register_resolvers", "read_status", "write_status", "remove_failed_start"]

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


def write_status(run, state: str, **info) -> None:
    """Write ``RUN/status.yaml`` (atomically): ``state`` (one of :data:`STATES`), the time,
    and ``info`` (plain values)."""
    if state not in STATES:
        raise ValueError(f"write_status: state={state!r}: expected one of {STATES}")
    data = {"state": state, "updated": datetime.datetime.now().isoformat(timespec="seconds"),
            **info}
    write_text(Path(run) / "status.yaml", yaml.safe_dump(data, sort_keys=False))


def latest_checkpoint(output_dir, stage_name: str, *, finished: bool = False) -> Path | None:
    """The newest ``last.ckpt`` under ``output_dir/train/<stage_name>/*/checkpoints``;
    ``finished``: of a run whose ``status.yaml`` says finished (a run from before status files
    counts as finished)."""
    runs = sorted(Path(output_dir).glob(f"train/{stage_name}/*/checkpoints/last.ckpt"),
                  key=lambda p: p.stat().st_mtime, reverse=True)
    for ckpt in runs:
        if not finished or read_status(ckpt.parent.parent).get("state", "finished") == "finished":
            return ckpt
    return None


def run_folder(output_dir, task, stage_name, resume) -> str:
    """Hydra's run folder: the folder of the run that ``resume`` continues (``latest``: the
    newest run of ``stage_name`` with a last.ckpt; a path: that checkpoint's run) when there is
    one, else a new ``output_dir/task/stage_name/<time>`` (``_2``, ``_3``, ... appended when
    that exists). Whatever ``resume`` names that is no run is left for ``train.py`` to report."""
    if resume is not None and task == "train":
        ckpt = latest_checkpoint(output_dir, stage_name) if resume == "latest" else Path(resume)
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
