"""Benchmark: one full training step (network, every loss term, optimiser), images per second.

    python bench/train_step.py [--device cuda|cpu] [--batch 64] [--stage 2] [--steps 30]
                               [--precision bf16|fp32] [--no-channels-last]
                               [--loader-seconds 0] [--workers 8] [--compile none|loss|step]
                               [--compile-mode reduce-overhead] [--augment-on device|loader]

The batch is real synthetic data (generated once into a temporary folder, then repeated), moved
to the device per step as training does. Rows: the bare ResNet18 encoder step (forward,
backward, Adam) as the anchor, then the full stage-1 or stage-2 step of ``HOEModule``. With
``--loader-seconds S`` it also runs the real DataLoader (workers, augmentation) for S seconds
feeding the full step, and reports the GPU's busy share: the time inside the step over the
wall time, so a value below 0.9 means the data pipeline is the bottleneck. ``--augment-on``
(default: device on a GPU, as ``train.py``'s ``data.augment_on=auto``) says whether the
augmentation runs in the loader workers or batched inside the step.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import seconds_per_call, sync  # noqa: E402

from hoe_train.data.datamodule import AUGMENT_ON  # noqa: E402
from hoe_train.training.module import COMPILE  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--stage", type=int, default=2, choices=(1, 2))
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--precision", choices=("bf16", "fp32"), default=None)
    ap.add_argument("--no-channels-last", action="store_true")
    ap.add_argument("--loader-seconds", type=float, default=0.0)
    ap.add_argument("--augment-on", choices=AUGMENT_ON, default=None,
                    help="default: device on a GPU, loader on the CPU")
    ap.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1))
    ap.add_argument("--compile", choices=COMPILE, default="none",
                    help="HOEModule's torch.compile of the loss (or the whole step)")
    ap.add_argument("--compile-mode", default=None, help="torch.compile mode, e.g. "
                    "reduce-overhead (CUDA graphs)")
    args = ap.parse_args()
    device = torch.device(args.device)
    precision = args.precision or ("bf16" if device.type == "cuda" else "fp32")
    channels_last = device.type == "cuda" and not args.no_channels_last
    torch.backends.cudnn.benchmark = True

    import torchvision

    from hoe_train.data.datamodule import HOEDataModule, Source, TrainingSamples, collate
    from hoe_train.data.synth_cli import write_synthetic
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    tmp = Path(tempfile.mkdtemp(prefix="hoe_train_step_"))
    n = max(args.batch, 64)
    write_synthetic(tmp / "d", n, seed=3, batch_size=32, progress=False, device=args.device)
    ds = TrainingSamples(tmp / "d")
    host = collate([ds[i % len(ds)] for i in range(args.batch)])
    card = (torch.cuda.get_device_name(device) if device.type == "cuda"
            else f"{os.cpu_count()} cpus")
    print(f"# train-step bench: {device} ({card}), batch {args.batch}, stage {args.stage}, "
          f"{precision}, channels_last={channels_last}, torch {torch.__version__}")
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

    enc = torchvision.models.resnet18(weights=None).to(device)
    if channels_last:
        enc = enc.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(enc.parameters(), lr=1e-4)
    x = torch.randn(args.batch, 3, 256, 256, device=device)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)

    def enc_step():
        with amp:
            loss = enc(x).float().square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t = seconds_per_call(enc_step, args.steps, device)
    print(f"bare ResNet18 step      : {t * 1e3:8.2f} ms  {args.batch / t:8.0f} images/s")

    reg = fit_joint_regressor(steps=0)[0]
    module = HOEModule(stage=args.stage, net=NetConfig(), weights=LossWeights(),
                       joint_regressor=reg, channels_last=channels_last, compile=args.compile,
                       compile_mode=args.compile_mode).to(device)
    mopt = torch.optim.AdamW(module.net.parameters(), lr=1e-4)

    def full_step(batch):
        b = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        with amp:
            _, _, total, _ = module._shared(b)
        mopt.zero_grad(set_to_none=True)
        total.backward()
        mopt.step()

    if args.compile != "none":
        t0 = time.perf_counter()
        full_step(host)
        sync(device)
        print(f"compilation (compile={args.compile}, mode={args.compile_mode}): "
              f"{time.perf_counter() - t0:.1f} s")
    t = seconds_per_call(lambda: full_step(host), args.steps, device)
    print(f"full stage-{args.stage} step      : {t * 1e3:8.2f} ms  {args.batch / t:8.0f} images/s"
          f"  (compile={args.compile})")

    if args.loader_seconds > 0:
        from hoe_train.data.augment import AugmentConfig

        augment_on = args.augment_on or ("device" if device.type == "cuda" else "loader")
        dm = HOEDataModule([Source("s", str(tmp / "d"), None)], batch_size=args.batch,
                           workers=args.workers, epoch_size=10**7,
                           pin_memory=device.type == "cuda", augment=AugmentConfig(),
                           augment_on=augment_on)
        busy, seen, t0 = 0.0, 0, time.perf_counter()
        for batch in dm.train_dataloader():
            s0 = time.perf_counter()
            full_step(batch)
            sync(device)
            busy += time.perf_counter() - s0
            seen += args.batch
            if time.perf_counter() - t0 > args.loader_seconds:
                break
        wall = time.perf_counter() - t0
        print(f"with the DataLoader ({args.workers} workers, augmentation on the {augment_on}): "
              f"{seen / wall:8.0f} images/s, "
              f"step busy share {busy / wall:.2f} over {wall:.0f} s")


if __name__ == "__main__":
    main()
