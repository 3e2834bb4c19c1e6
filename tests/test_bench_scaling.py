"""The multi-GPU scaling benchmarks' CPU smoke modes (``bench/ddp_scaling.py``,
``bench/refine_scaling.py``): each runs as a script in a subprocess and must print its Markdown
table with one row per count and finite figures. Behaviour tests of the scripts, not
benchmarks: the numbers themselves are not checked."""

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("LOCAL_RANK", None)
    env.setdefault("MPLCONFIGDIR", "/tmp/mpl")
    return subprocess.run([sys.executable, str(ROOT / "bench" / name), *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)


def _rows(stdout: str) -> dict[int, list[str]]:
    """The table's data rows by their first cell (the count)."""
    rows = {}
    for line in stdout.splitlines():
        m = re.match(r"^\| (\d+) \|(.*)\|$", line)
        if m:
            rows[int(m.group(1))] = [c.strip() for c in m.group(2).split("|")]
    return rows


def _finite(cell: str) -> float:
    value = float(cell)
    assert math.isfinite(value) and value > 0, cell
    return value


@pytest.mark.slow
def test_ddp_scaling_cpu_smoke(tmp_path):
    proc = _script("ddp_scaling.py", "--device", "cpu", "--gpus", "1", "2", "--batch", "2",
                   "--steps", "3", "--tiny", "--work-dir", str(tmp_path))
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    assert "| CPU processes | global batch | ms per step | images/s | scaling efficiency |" \
        in proc.stdout
    rows = _rows(proc.stdout)
    assert sorted(rows) == [1, 2], proc.stdout
    for n, (global_batch, ms, ips, eff) in rows.items():
        assert int(global_batch) == 2 * n
        _finite(ms)
        _finite(ips)
        _finite(eff)
    assert float(rows[1][3]) == 1.0
    assert "target (>= 0.85 of linear scaling at 4 GPUs): not assessed (a CPU run)" in proc.stdout
    # the second count ran as two gloo ranks
    log = (tmp_path / "log_cpu_2.txt").read_text()
    assert "distributed_backend=gloo" in log and "MEMBER: 2/2" in log


@pytest.mark.slow
def test_refine_scaling_cpu_smoke(tmp_path):
    proc = _script("refine_scaling.py", "--backend", "mujoco", "--workers-list", "1", "2",
                   "--scenes", "4", "--iterations", "1", "--samples", "4", "--steps", "10",
                   "--data-dir", str(tmp_path / "data"), "--out-dir", str(tmp_path / "out"))
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    rows = _rows(proc.stdout)
    assert sorted(rows) == [1, 2], proc.stdout
    for n, (procs, scenes, wall, sps, worker_s, sps_workers, eff, diff) in rows.items():
        assert int(procs) == n and int(scenes) == 4
        _finite(wall)
        _finite(sps)
        lo, hi = map(_finite, worker_s.split("-"))
        assert lo <= hi
        _finite(sps_workers)
        _finite(eff)
        # MuJoCo C is deterministic and a scene's result does not depend on its worker or
        # batch (this caught the shared-MjData bug of MujocoBackend.rollout): exactly 0.
        assert float(diff) == 0.0, proc.stdout
    assert float(rows[1][6]) == 1.0
    assert (tmp_path / "out" / "refine_mujoco_2.json").is_file()


@pytest.mark.parametrize("script, args", [
    ("ddp_scaling.py", ["--device", "cuda", "--gpus", "999"]),
    ("refine_scaling.py", ["--backend", "warp", "--gpus", "999"]),
])
def test_counts_above_the_visible_gpus_are_skipped_aloud(script, args):
    proc = _script(script, *args, timeout=120)
    assert proc.returncode == 1
    assert re.search(r"# note: skipping 999 GPUs: torch\.cuda\.device_count\(\) is \d+",
                     proc.stdout), proc.stdout
    assert "# nothing to measure" in proc.stdout
