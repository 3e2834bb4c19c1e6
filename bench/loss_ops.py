"""Benchmark: how many kernels one stage-2 loss evaluation (joint regressor and every term,
forward and backward) launches, eager against ``torch.compile``.

    python bench/loss_ops.py [--device cpu|cuda] [--batch 8] [--no-compile]

Eager, every aten operation that is not a view (views launch no kernel) is one kernel launch on
a GPU; compiled, the count is the kernels inductor generates for the graph (C++ loops on the
CPU, Triton kernels on CUDA) plus the operations it leaves as library calls (matmuls, the Warp
penetration op). Also times the loss's forward and backward per call both ways. On a GPU the
train step's loss is launch-bound (bench/RESULTS.md), so the launch count is what the
compilation buys there; on a 2-core CPU the time is compute-bound and changes little.
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import seconds_per_call, sync  # noqa: E402


class _Count(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        # A view returns an alias it does not write (in-place and out= ops write theirs).
        view = any(r.alias_info is not None and not r.alias_info.is_write
                   for r in func._schema.returns)
        if not view:
            self.ops[str(func.overloadpacket.__name__)] += 1
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args()
    device = torch.device(args.device)

    from hoe_train.data.datamodule import TrainingSamples, collate
    from hoe_train.data.synth_cli import write_synthetic
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    with tempfile.TemporaryDirectory() as tmp:
        # generated on the benchmarked device: a GPU machine may lack Warp's CPU compiler
        write_synthetic(Path(tmp) / "d", args.batch, seed=3, batch_size=args.batch,
                        progress=False, device=str(device))
        ds = TrainingSamples(Path(tmp) / "d")
        batch = collate([ds[i] for i in range(len(ds))])
    batch = {k: v.to(device) for k, v in batch.items()}
    module = HOEModule(stage=2, net=NetConfig(), weights=LossWeights(),
                       joint_regressor=fit_joint_regressor(steps=0)[0]).to(device)
    with torch.no_grad():
        out = module(batch["image"])
    out = {k: v.detach().requires_grad_() for k, v in out.items()}
    leaves = list(out.values())

    def step(fn):
        _, total, _ = fn(out, batch)
        torch.autograd.grad(total, leaves, allow_unused=True)

    print(f"# loss-ops bench: {device}, batch {args.batch}, stage 2, torch {torch.__version__}")
    eager_ms = seconds_per_call(lambda: step(module._losses), 5, device, warmup=1) * 1e3
    with _Count() as count:
        step(module._losses)
    print(f"eager   : {sum(count.ops.values()):6d} kernel-launching aten ops per loss forward "
          f"+ backward; {eager_ms:8.2f} ms")
    print("          most frequent: " + ", ".join(f"{k} {n}" for k, n in
                                                  count.ops.most_common(8)))
    if args.no_compile:
        return
    from torch._inductor import metrics

    compiled = torch.compile(module._losses)
    metrics.reset()
    t0 = time.perf_counter()
    step(compiled)
    sync(device)
    compile_s = time.perf_counter() - t0
    kernels = metrics.generated_kernel_count
    compiled_ms = seconds_per_call(lambda: step(compiled), 5, device, warmup=1) * 1e3
    # What the compiled graphs still call as aten operations (matmuls, the custom op's own
    # allocations, ...): the profiler's outermost aten events. (A dispatch mode, as used for
    # eager, would make torch.compile fall back to eager.)
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step(compiled)
    calls = collections.Counter()
    for e in prof.events():
        parent = e.cpu_parent
        while parent is not None and not parent.name.startswith("aten::"):
            parent = parent.cpu_parent
        if e.name.startswith("aten::") and parent is None and e.name not in _VIEWS:
            calls[e.name[6:]] += 1
    print(f"compiled: {kernels:6d} generated kernels + {sum(calls.values())} aten calls; "
          f"{compiled_ms:8.2f} ms (compilation {compile_s:.0f} s)")
    print("          aten calls: " + ", ".join(f"{k} {n}" for k, n in calls.most_common(8)))


_VIEWS = {f"aten::{n}" for n in ("view", "reshape", "as_strided", "expand", "permute",
                                 "transpose", "select", "slice", "unsqueeze", "squeeze",
                                 "_reshape_alias", "alias", "t", "detach", "empty_strided",
                                 "empty", "lift_fresh", "resolve_conj", "resolve_neg")}


if __name__ == "__main__":
    main()
