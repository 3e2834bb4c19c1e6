"""Helpers the benchmark scripts share (imported as ``_common``, from the bench folder)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def git_commit(root: Path = ROOT) -> str:
    """The short HEAD commit of the checkout at ``root`` (default: this one). A folder that is
    not the top of a checkout (a ``git archive`` unpacked inside this one) names its commit in a
    ``COMMIT`` file; "?" where neither says."""
    root = Path(root).resolve()
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root,
                             capture_output=True, text=True, timeout=10).stdout.strip()
        if top and Path(top).resolve() == root:
            return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                                  capture_output=True, text=True,
                                  timeout=10).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        pass
    marker = root / "COMMIT"
    return marker.read_text().strip()[:12] or "?" if marker.is_file() else "?"


def run_logged(cmd: list[str], env: dict, log: Path, timeout: float, *,
               header: str | None = None, cwd: Path = ROOT) -> int | None:
    """``cmd`` in a subprocess of its own process group (in folder ``cwd``), stdout and stderr
    into ``log`` (after ``header``, when given); its exit code, or None when it ran past
    ``timeout`` seconds. The
    whole group (the child's own workers or DDP ranks too) is killed on a timeout, Ctrl-C or
    SIGTERM (with :func:`on_sigterm` installed)."""
    with open(log, "w") as fh:
        if header is not None:
            fh.write(header)
            fh.flush()
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def print_log_tail(label, why: str, log: Path, lines: int = 25) -> None:
    """``# label: why; last lines of LOG:`` and the log's last ``lines`` lines, on stderr."""
    print(f"# {label}: {why}; last lines of {log}:", file=sys.stderr)
    for line in log.read_text(errors="replace").strip().splitlines()[-lines:]:
        print(f"#   {line}", file=sys.stderr)


def on_sigterm(signum, frame):
    """A SIGTERM handler: unwinds through :func:`run_logged`'s wait, which kills its group."""
    raise SystemExit(128 + signum)


def sync(device) -> None:
    """Wait for ``device``'s queued work (CUDA); nothing on the CPU."""
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def seconds_per_call(fn, calls: int, device, *, warmup: int = 3) -> float:
    """Mean wall seconds of ``fn()`` over ``calls`` calls after ``warmup`` untimed ones, the
    device's queue drained before and after the timed calls."""
    import time

    for _ in range(warmup):
        fn()
    sync(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    sync(device)
    return (time.perf_counter() - t0) / calls


def cost_diff(costs: list, base: list) -> tuple[float, list[str]]:
    """Two runs' refined costs (per scene, in the same order): the largest |cost - base cost|
    over the scenes (inf where only one of the two is finite; a cost the JSON holds as null is
    a NaN: every rollout failed) and the indices of the scenes that differ by more than 1e-9
    relative."""
    worst, differ = 0.0, []
    for i, (a, b) in enumerate(zip(costs, base, strict=True)):
        a = math.nan if a is None else float(a)
        b = math.nan if b is None else float(b)
        if math.isfinite(a) and math.isfinite(b):
            d = abs(a - b)
        else:
            d = 0.0 if math.isfinite(a) == math.isfinite(b) else math.inf
        worst = max(worst, d)
        if d > 1e-9 * max(abs(b) if math.isfinite(b) else 0.0, 1.0):
            differ.append(str(i))
    return worst, differ
