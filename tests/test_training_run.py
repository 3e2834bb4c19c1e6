"""`python train.py` as a user meets it: Ctrl-C inside the loop stops at the step's end with a
last.ckpt, `resume=latest` continues in the same folder (config.yaml kept, the resume's overrides
beside it, metrics.csv and train.log appended), each log line once, losses in train.log, and
training rows for a run shorter than log_every_n_steps."""

import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.n=12", "data.val_n=4", "data.batch_size=4", "data.loader_workers=2",
        "model.joint_regressor.steps=30", "trainer.max_epochs=2", "trainer.max_steps=6",
        "data.epoch_size=12", "callbacks.progress=none", "callbacks.checkpoint.every_n_steps=100",
        "trainer.log_every_n_steps=10"]


def _env(tmp_path):
    return dict(os.environ, HOE_ROOT=str(tmp_path), PYTHONUNBUFFERED="1")


def _interrupted(tmp_path, *args):
    """train.py in a process group of its own, sent SIGINT as a terminal's Ctrl-C is (the whole
    group, DataLoader workers included) once its first step is logged."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args], cwd=tmp_path,
                            env=_env(tmp_path), stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    lines, sent = [], False
    try:
        for line in proc.stderr:
            lines.append(line)
            if not sent and line.startswith("step 1/"):
                os.killpg(proc.pid, signal.SIGINT)
                sent = True
        code = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert sent, "".join(lines)
    return code, "".join(lines)


def _rows(run):
    with open(run / "csv" / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_ctrl_c_then_resume_latest_continues_the_run_in_its_folder(tmp_path):
    import torch

    code, err = _interrupted(tmp_path, "stage=1", *TINY)
    assert code == 130, err
    runs = list((tmp_path / "outputs" / "train" / "s1").iterdir())
    assert len(runs) == 1, runs
    run = runs[0]
    ckpt = run / "checkpoints" / "last.ckpt"
    assert ckpt.is_file(), err
    stopped = torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"]
    assert 1 <= stopped < 6
    status = yaml.safe_load((run / "status.yaml").read_text())
    assert status["state"] == "interrupted" and status["global_step"] == stopped
    assert status["saved_step"] == stopped and status["saved"]  # what "latest" orders by
    assert "resume=latest" in err and "Traceback" not in err
    config = (run / "config.yaml").read_bytes()
    first = _rows(run)
    # shorter than log_every_n_steps=10, yet its first step is a row (and a train.log line)
    assert [r["step"] for r in first if r.get("train/total")][0] == "0"
    log1 = (run / "train.log").read_text()
    assert "step 1/6 (epoch 0) | total " in log1

    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "resume=latest", *TINY,
                           "trainer.log_every_n_steps=4"], cwd=tmp_path, env=_env(tmp_path),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-5000:]
    assert list((tmp_path / "outputs" / "train" / "s1").iterdir()) == [run]  # no new folder
    assert "resume=latest" not in (run / ".hydra" / "overrides.yaml").read_text()  # the start's
    assert (run / "config.yaml").read_bytes() == config
    record = yaml.safe_load(next(run.glob("resume-*.yaml")).read_text())
    assert record["checkpoint"] == str(ckpt) and record["global_step"] == stopped
    assert record["changed"] == {"trainer.log_every_n_steps": {"was": 10, "now": 4}}
    status = yaml.safe_load((run / "status.yaml").read_text())
    assert status["state"] == "finished" and status["saved_step"] == 6
    assert f"resuming {run} (interrupted) at step {stopped}" in proc.stderr
    assert torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"] == 6
    rows = _rows(run)
    assert rows[:len(first)] == [{k: r.get(k, "") for k in rows[0]} for r in first]
    steps = [int(r["step"]) for r in rows if r.get("train/total")]
    assert steps[0] == 0 and steps[-1] == 5 and stopped in steps  # the resume's first step
    assert any(r.get("val/mpjpe_rr_mm") for r in rows)
    assert len(list((run / "tensorboard").glob("events.out.tfevents.*"))) == 2
    log = (run / "train.log").read_text()
    assert log.startswith(log1) and "step 6/6 (epoch 1) | total " in log
    assert "validation after step 6 (epoch 1): " in log
    # one line per message, no start-up noise
    both = proc.stdout + proc.stderr
    assert both.count("`Trainer.fit` stopped: `max_steps=6` reached.") == 1, both
    assert both.count("Restored all states from the checkpoint") == 1, both
    for noise in ("Warp CUDA warning", "TPU available", "Tip:", "LeafSpec", "in eval mode"):
        assert noise not in both, noise
