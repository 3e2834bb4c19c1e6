"""Workers die with their parent (:mod:`hoe_train.process_guard`).

``hoe-convert`` with two workers, killed with SIGKILL while both are inside a frame, leaves no
process behind (its pool workers and multiprocessing's resource tracker, all in the process
group it was started in), a caller reading its stdout / stderr gets EOF, and its output lists
no unfinished shard; likewise hoe-refine's workers (physics.shard.run_workers). Linux only (it
reads /proc).
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hoe_train.data.convert import DatasetParser

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

_STARTUP_S = 300  # spawning two workers that import torch, on a loaded 2-core machine
_AFTER_KILL_S = 10  # PDEATHSIG is immediate; the tracker exits on its pipe's EOF


class SlowParser(DatasetParser):
    """Four frames whose ``load`` marks that it started (ROOT/started-ID-PID) and then sleeps
    for ten minutes, so the workers are busy when the parent is killed. Not registered: used
    as ``hoe-convert test_process_guard:SlowParser``."""

    name = "slow-test"
    layout = "ROOT/slow.txt"

    def check_root(self) -> None:
        if not (self.root / "slow.txt").is_file():
            raise self.root_error(f"no slow.txt in {self.root}")

    def frame_ids(self) -> list[str]:
        return [f"f{i}" for i in range(4)]

    def load(self, frame_id: str):
        (self.root / f"started-{frame_id}-{os.getpid()}").touch()
        time.sleep(600)
        raise RuntimeError("the test should have killed this worker")


def _processes() -> dict[int, tuple[int, int, str]]:
    """pid -> (ppid, process group, command line) of every live (not zombie) process."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:  # gone meanwhile
            continue
        state, ppid, pgrp = stat[stat.rindex(")") + 2:].split()[:3]
        if state != "Z":
            out[int(d)] = (int(ppid), int(pgrp), cmd)
    return out


def _marked(markers: Path):
    """Workers that wrote their marker markers/started-ID-PID: a ``workers`` callable."""
    return lambda proc, procs: {int(m.name.rsplit("-", 1)[1]) for m in markers.glob("started-*")}


def _kill_parent_and_check(cmd: list[str], workers, tmp_path: Path) -> None:
    """Start ``cmd`` in its own process group with piped stdout / stderr, wait until
    ``workers(proc, processes)`` names two busy worker processes, SIGKILL the parent, then:
    both pipes reach EOF and no process of the group (or child of the parent) is left, each
    within _AFTER_KILL_S."""
    here = Path(__file__).parent
    # multiprocessing's temporary folder (pymp-*) of a parent killed with SIGKILL is never
    # removed: keep it in tmp_path rather than in the machine's /tmp.
    env = {**os.environ, "TMPDIR": str(tmp_path), "PYTHONPATH": os.pathsep.join(
        [str(here.parent), str(here), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            cwd=tmp_path, start_new_session=True)
    pgid = proc.pid  # its own session and process group
    try:
        deadline = time.monotonic() + _STARTUP_S
        while len(busy := workers(proc, _processes())) < 2:
            assert proc.poll() is None, proc.communicate()[1].decode()
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.2)
        before = {pid: p for pid, p in _processes().items() if p[1] == pgid or p[0] == proc.pid}
        assert busy <= set(before) and len(busy) == 2, (busy, before)
        assert any("resource_tracker" in cmd for *_, cmd in before.values()), before
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        try:  # EOF on both pipes: nothing holds them any more
            proc.communicate(timeout=_AFTER_KILL_S)
        except subprocess.TimeoutExpired:
            pytest.fail("a child still holds the parent's stdout / stderr after SIGKILL")
        deadline = time.monotonic() + _AFTER_KILL_S
        while left := {pid: p for pid, p in _processes().items()
                       if pid in before or p[1] == pgid}:
            assert time.monotonic() < deadline, f"left running after SIGKILL: {left}"
            time.sleep(0.1)
    finally:
        for pid, p in _processes().items():  # on failure: what this test started, one by one
            if p[1] == pgid:
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def test_sigkill_of_hoe_convert_takes_its_workers_and_tracker_along(tmp_path):
    from hoe_train.mano.fake import fake_mano_raw

    root, mano, out = tmp_path / "slow", tmp_path / "mano", tmp_path / "out"
    root.mkdir()
    mano.mkdir()
    (root / "slow.txt").write_text("")
    with open(mano / "MANO_RIGHT.pkl", "wb") as f:
        pickle.dump(fake_mano_raw(0, "right"), f, protocol=2)
    _kill_parent_and_check(
        [sys.executable, "-m", "hoe_train.data.convert.cli", "test_process_guard:SlowParser",
         "--root", str(root), "--mano", str(mano), "--out", str(out), "--workers", "2",
         "--shard-frames", "1"], _marked(root), tmp_path)
    # the interrupted run left nothing that looks complete: no published shard
    index = json.loads((out / "index.json").read_text())
    assert index["shards"] == [] and index["convert"]["chunks"] == {}
    assert not [p.name for p in out.iterdir() if p.name.startswith("shard-")]


def slow_refine_worker(job, events) -> None:
    """hoe-refine's worker entry point (refine.workers.worker_main) with a refine_job that
    marks its start (job.markers/started-WORKER-PID) and sleeps ten minutes."""
    from hoe_train.refine import workers

    def refine_job(job, progress=None):
        (Path(job.markers) / f"started-{job.worker}-{os.getpid()}").touch()
        time.sleep(600)

    workers.refine_job = refine_job
    workers.worker_main(job, events)


def test_sigkill_of_a_refine_parent_takes_its_workers_along(tmp_path):
    """hoe-refine's worker processes (refine.workers.run_workers, ctx.Process with spawn)."""
    code = ("import types; from hoe_train.refine.workers import run_workers; "
            "from test_process_guard import slow_refine_worker as w; "
            "spec = types.SimpleNamespace(cuda_visible=None, label='cpu'); "
            f"jobs = [types.SimpleNamespace(worker=k, spec=spec, markers={str(tmp_path)!r}) "
            "for k in (0, 1)]; run_workers(jobs, target=w)")
    _kill_parent_and_check([sys.executable, "-c", code], _marked(tmp_path), tmp_path)


def test_sigkill_of_hoe_synth_takes_its_workers_along(tmp_path):
    """hoe-synth's pool workers, forked by multiprocessing's fork server, each in a batch of
    1200 samples (about a minute of work on 2 cores: without the guard they would run on, and
    so would the fork server, which waits for them)."""
    started: dict[int, float] = {}

    def workers(proc, procs):  # the fork server's children, 3 s after they appeared
        server = {pid for pid, (ppid, _, cmd) in procs.items()
                  if ppid == proc.pid and "forkserver" in cmd}
        now = time.monotonic()
        for pid, (ppid, *_) in procs.items():
            if ppid in server:
                started.setdefault(pid, now)
        return {pid for pid, t in started.items() if pid in procs and now - t > 3.0}

    _kill_parent_and_check(
        [sys.executable, "-m", "hoe_train.data.synth_cli", "--out", str(tmp_path / "out"),
         "--n", "2400", "--batch-size", "1200", "--workers", "2"], workers, tmp_path)


def test_die_with_parent_arms_the_signal_and_exits_when_already_orphaned():
    """The guard is armed (PR_GET_PDEATHSIG reads SIGKILL back) and the race is closed: a
    process whose parent is not the one it was started by (parent_pid) exits at once."""
    code = ("import ctypes, signal; from hoe_train.process_guard import die_with_parent; "
            "die_with_parent(); sig = ctypes.c_int(); "
            "ctypes.CDLL(None).prctl(2, ctypes.byref(sig), 0, 0, 0); "  # PR_GET_PDEATHSIG
            "print(sig.value == signal.SIGKILL)")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=60)
    assert (run.returncode, run.stdout.strip()) == (0, "True"), run.stderr
    orphan = ("from hoe_train.process_guard import die_with_parent; "
              "die_with_parent(parent_pid=-1); print('still running')")
    run = subprocess.run([sys.executable, "-c", orphan], capture_output=True, text=True,
                         env=env, timeout=60)
    assert (run.returncode, run.stdout) == (1, ""), run.stderr
