"""Warp's start-up: on a machine where torch sees no CUDA device, Warp's native "could not find
or load the NVIDIA CUDA driver" line is dropped (CPU kernels are all there is); every other line
native code writes meanwhile still reaches stderr."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_native_lines_pass_except_the_named_ones(capfd):
    from hoe_train.warp_runtime import _without_native_lines

    with _without_native_lines(("drop me",)):
        os.write(2, b"keep 1\ndrop me: a warning\nkeep 2\n")
    assert capfd.readouterr().err == "keep 1\nkeep 2\n"


def test_warp_start_up_says_nothing_without_a_gpu():
    code = ("import torch\n"
            "from hoe_train.warp_runtime import warp\n"
            "wp = warp()\n"
            "print(torch.cuda.is_available(), wp.is_cuda_available())\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert run.returncode == 0, run.stderr
    if run.stdout.split()[0] == "False":  # no GPU for torch: Warp's driver line is noise
        assert "Warp CUDA warning" not in run.stderr, run.stderr
