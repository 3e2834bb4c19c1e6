"""Benchmark: stage-2 training throughput under Lightning DDP on 1, 2, 4, 8 GPUs (images/s).

    python bench/ddp_scaling.py [--gpus 1 2 4 8] [--batch 64] [--warmup 10] [--steps 30]
                                [--device cuda|cpu] [--precision bf16|fp32]
                                [--no-channels-last] [--no-sync-bn] [--tiny]
                                [--work-dir DIR] [--child-timeout 300]

What runs: for each GPU count n, a fresh subprocess (DDP needs a fresh process group) trains
the real stage-2 ``HOEModule`` (network, every loss term of L_S2 including the Warp penetration
loss, AdamW with the warm-up/cosine schedule, gradient clipping at 1.0) with a Lightning
``Trainer`` as ``python train.py stage=2 trainer=ddp`` builds it: ``strategy="ddp"`` on n
GPUs (Lightning starts the other ranks by running this script again), SyncBatchNorm (the
``trainer=ddp`` default on GPUs; ``--no-sync-bn`` drops it), bf16-mixed precision and
channels-last on the GPU, as ``train.py`` uses there; 32-bit and no channels-last on the CPU.
The 1-GPU row is the plain single-process run (``strategy="auto"``, no SyncBatchNorm: what
``python train.py stage=2`` does on one GPU), so the efficiency charges DDP with all of its
overhead. ``--batch`` is per rank (Lightning's convention); the global batch is n x batch.

Data: in-memory synthetic batches, so that the data pipeline is not the bottleneck and the
figure is the step plus DDP's gradient all-reduce. The parent generates a small synthetic
dataset once (``ensure_synthetic``, on the CPU, so that the parent never holds a CUDA context)
and fits the joint regressor once; each rank collates one batch of real samples from it
(``TrainingSamples`` + ``collate``, as ``bench/train_step.py`` does), pins it, and its
DataLoader yields that batch every step; Lightning moves it to the GPU per step (a non-blocking
copy from pinned memory), as training does. The real DataLoader (workers, augmentation) is
``bench/train_step.py --loader-seconds``'s job.

Timing: steady state on rank zero. The first ``--warmup`` steps (cuDNN, NCCL buckets, Warp's
module load) are not timed; then every rank synchronises its CUDA stream and meets at a
barrier, rank zero starts the clock, ``--steps`` steps run, and the same synchronise-and-barrier
stops it. images/s = n x batch x steps / seconds; scaling efficiency = images/s at n /
(n x images/s at 1). Counts above ``torch.cuda.device_count()`` are skipped with a printed note.

CPU smoke test (gloo; a tiny decoder): ``--device cpu --gpus 1 2 --batch 2 --steps 3 --tiny``.
The numbers of that run say nothing about GPUs.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import shlex
import signal
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import git_commit, on_sigterm, print_log_tail, run_logged, sync  # noqa: E402

from hoe_train.refine.workers import available_cores  # noqa: E402

TARGET = 0.85  # scaling efficiency at 4 GPUs (the target)
# NVLink multicast stays off (the GPU machines' rule: it can take shared GPUs out of service);
# these are the machines' own settings, kept where they are set and added where not.
_NO_MULTICAST = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1",
                 "NVSHMEM_DISABLE_NVLS": "1"}
_DIST_ENV = ("LOCAL_RANK", "RANK", "WORLD_SIZE", "NODE_RANK", "LOCAL_WORLD_SIZE", "GROUP_RANK")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4, 8],
                    help="process counts to measure (GPUs; CPU processes with --device cpu)")
    ap.add_argument("--batch", type=int, default=64, help="per-rank batch")
    ap.add_argument("--warmup", type=int, default=None,
                    help="untimed steps first (default 10; 2 with --tiny)")
    ap.add_argument("--steps", type=int, default=30, help="timed steps")
    ap.add_argument("--device", choices=("cuda", "cpu"),
                    default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", choices=("bf16", "fp32"), default=None,
                    help="default: bf16 on cuda, fp32 on cpu (as train.py)")
    ap.add_argument("--no-channels-last", action="store_true")
    ap.add_argument("--no-sync-bn", action="store_true",
                    help="no SyncBatchNorm on GPUs (trainer=ddp uses it)")
    ap.add_argument("--tiny", action="store_true",
                    help="a small decoder and a 4-sample dataset (CPU smoke test)")
    ap.add_argument("--work-dir", default=None,
                    help="dataset, joint regressor, logs (default: a temporary folder)")
    ap.add_argument("--child-timeout", type=float, default=300.0,
                    help="seconds one count may take, start-up included")
    # internal: the subprocess of one count (and the ranks Lightning starts from it)
    ap.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_data", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_regressor", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_result", default=None, help=argparse.SUPPRESS)
    return ap


# -- one count (runs on every rank) -----------------------------------------------------------

def _child(args) -> None:
    import lightning as L

    from hoe_train.data.datamodule import TrainingSamples, collate
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import load_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule, OptimConfig

    n = int(args._child)
    cuda = args.device == "cuda"
    if not cuda:
        torch.set_num_threads(max(1, available_cores() // n))
    precision = args.precision or ("bf16" if cuda else "fp32")
    channels_last = cuda and not args.no_channels_last
    sync_bn = cuda and n > 1 and not args.no_sync_bn
    warmup = args.warmup
    total = warmup + args.steps

    class Batches(L.LightningDataModule):
        """Every step the same pinned batch of this rank's real samples."""

        def train_dataloader(self):
            ds = TrainingSamples(args._data)
            rank = self.trainer.global_rank
            batch = collate([ds[(rank * args.batch + i) % len(ds)] for i in range(args.batch)])
            if cuda:
                batch = {k: v.pin_memory() for k, v in batch.items()}

            class Repeat(torch.utils.data.Dataset):
                def __len__(self):
                    return total

                def __getitem__(self, i):
                    return batch

            return torch.utils.data.DataLoader(Repeat(), batch_size=None, num_workers=0)

    class Timer(L.Callback):
        """Synchronise, barrier, clock: after the warm-up steps and after the timed ones."""

        def __init__(self):
            self.t0 = self.t1 = None

        def _mark(self, trainer, pl_module):
            sync(pl_module.device)
            trainer.strategy.barrier("ddp_scaling")
            sync(pl_module.device)
            return time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if batch_idx == warmup - 1:
                self.t0 = self._mark(trainer, pl_module)
            elif batch_idx == total - 1:
                self.t1 = self._mark(trainer, pl_module)

    L.seed_everything(0, workers=True, verbose=False)
    regressor = load_joint_regressor(args._regressor)
    net = NetConfig(decoder_channels=(32, 16, 8), head_hidden=32) if args.tiny else NetConfig()
    module = HOEModule(stage=2, net=net, weights=LossWeights(), joint_regressor=regressor,
                       optim=OptimConfig(lr_scaling="linear" if n > 1 else "none"),
                       channels_last=channels_last, batch_size=args.batch, grid_samples=0)
    timer = Timer()
    trainer = L.Trainer(
        accelerator="gpu" if cuda else "cpu", devices=n, strategy="ddp" if n > 1 else "auto",
        sync_batchnorm=sync_bn, use_distributed_sampler=False, max_epochs=1, max_steps=total,
        precision="bf16-mixed" if precision == "bf16" else "32-true", gradient_clip_val=1.0,
        logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
        callbacks=[timer])
    trainer.fit(module, datamodule=Batches())
    if not trainer.is_global_zero:
        return
    if timer.t0 is None or timer.t1 is None:
        raise RuntimeError(f"ddp_scaling: the run stopped before step {total} "
                           f"(global step {trainer.global_step})")
    seconds = timer.t1 - timer.t0
    images = n * args.batch * args.steps
    result = dict(
        gpus=n, per_rank_batch=args.batch, global_batch=n * args.batch, steps=args.steps,
        warmup=warmup, seconds=seconds, ms_per_step=seconds / args.steps * 1e3,
        images_per_second=images / seconds, precision=precision, channels_last=channels_last,
        sync_batchnorm=sync_bn, strategy="ddp" if n > 1 else "auto",
        card=torch.cuda.get_device_name(0) if cuda else f"{available_cores()} cpus",
        peak_memory_gib=(torch.cuda.max_memory_allocated() / 2**30) if cuda else None,
        torch=torch.__version__, lightning=L.__version__)
    Path(args._result).write_text(json.dumps(result))


# -- the parent --------------------------------------------------------------------------------

def _prepare(args, work: Path) -> tuple[Path, Path]:
    """The synthetic dataset and the joint regressor every count shares."""
    from hoe_train.data.default import ensure_synthetic
    from hoe_train.models.joint_regressor import fit_joint_regressor, save_joint_regressor

    n = max(args.batch, 4) if args.tiny else max(args.batch, 64)
    data = ensure_synthetic(work / "data", n, seed=3, progress=False, device="cpu")
    reg = work / "joint_regressor.pt"
    if not reg.is_file():
        save_joint_regressor(fit_joint_regressor(steps=0)[0], reg)
    return data, reg


def _run_count(args, n: int, data: Path, reg: Path, work: Path) -> dict | str:
    """One count in its own subprocess (and process group); its result dict, or why not."""
    result = work / f"result_{args.device}_{n}.json"
    result.unlink(missing_ok=True)
    log = work / f"log_{args.device}_{n}.txt"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", str(n),
           "--_data", str(data), "--_regressor", str(reg), "--_result", str(result),
           "--batch", str(args.batch), "--warmup", str(args.warmup), "--steps", str(args.steps),
           "--device", args.device]
    if args.precision:
        cmd += ["--precision", args.precision]
    cmd += [f for f, on in (("--no-channels-last", args.no_channels_last),
                            ("--no-sync-bn", args.no_sync_bn), ("--tiny", args.tiny)) if on]
    env = {k: v for k, v in os.environ.items() if k not in _DIST_ENV}
    env["PYTHONUNBUFFERED"] = "1"
    env.update({k: v for k, v in _NO_MULTICAST.items() if k not in env})
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    if args.device == "cpu":
        env["OMP_NUM_THREADS"] = str(max(1, available_cores() // n))
    t0 = time.perf_counter()
    # On a timeout, Ctrl-C or SIGTERM: the count's process group, its ranks too, is killed.
    rc = run_logged(cmd, env, log, args.child_timeout)
    wall = time.perf_counter() - t0
    if rc == 0 and result.is_file():
        out = json.loads(result.read_text())
        out["wall_seconds"] = wall
        return out
    why = f"timed out after {args.child_timeout:.0f} s" if rc is None else f"exit {rc}"
    print_log_tail(n, why, log)
    return "timed out" if rc is None else f"failed (exit {rc})"


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.warmup is None:
        args.warmup = 2 if args.tiny else 10
    if args.warmup < 1 or args.steps < 1 or args.batch < 1:
        raise SystemExit("ddp_scaling: --warmup, --steps and --batch must be >= 1")
    if args._child is not None:
        _child(args)
        return 0
    signal.signal(signal.SIGTERM, on_sigterm)
    cuda = args.device == "cuda"
    label = "GPUs" if cuda else "CPU processes"
    visible = torch.cuda.device_count() if cuda else None  # no CUDA context in the parent
    counts = []
    for n in dict.fromkeys(args.gpus):
        if n < 1:
            raise SystemExit(f"ddp_scaling: --gpus {n}: counts must be >= 1")
        if cuda and n > visible:
            print(f"# note: skipping {n} GPUs: torch.cuda.device_count() is {visible}")
        else:
            if not cuda and n > available_cores():
                print(f"# note: {n} CPU processes on {available_cores()} cores")
            counts.append(n)
    if not counts:
        print("# nothing to measure")
        return 1
    precision = args.precision or ("bf16" if cuda else "fp32")
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="hoe_ddp_scaling_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"# ddp_scaling: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, commit "
          f"{git_commit()}, torch {torch.__version__}")
    print(f"# command: python bench/ddp_scaling.py {shlex.join(argv or sys.argv[1:])}")
    print(f"# stage 2, per-rank batch {args.batch}, {args.warmup} warm-up + {args.steps} timed "
          f"steps, {precision}, channels_last={cuda and not args.no_channels_last}, "
          f"SyncBatchNorm={cuda and not args.no_sync_bn} (n > 1), "
          f"{'tiny decoder' if args.tiny else 'default net'}, in-memory batches; "
          f"{label}: {', '.join(map(str, counts))}")
    t0 = time.perf_counter()
    data, reg = _prepare(args, work)
    print(f"# data and joint regressor ready in {time.perf_counter() - t0:.1f} s ({work})")
    results: dict[int, dict | str] = {}
    for n in counts:
        results[n] = r = _run_count(args, n, data, reg, work)
        if isinstance(r, dict):
            print(f"# {n}: {r['images_per_second']:.1f} images/s, {r['ms_per_step']:.1f} ms "
                  f"per step ({r['card']}; {r['wall_seconds']:.0f} s with start-up)")
    cards = {r["card"] for r in results.values() if isinstance(r, dict)}
    print(f"\n{label} ({', '.join(sorted(cards)) or '?'}):\n")
    print(f"| {label} | global batch | ms per step | images/s | scaling efficiency |")
    print("|---|---|---|---|---|")
    base = results.get(1)
    base_ips = base["images_per_second"] if isinstance(base, dict) else None
    eff = {}
    for n, r in results.items():
        if isinstance(r, str):
            print(f"| {n} | {n * args.batch} | {r} | | |")
            continue
        e = r["images_per_second"] / (n * base_ips) if base_ips else math.nan
        eff[n] = e
        print(f"| {n} | {r['global_batch']} | {r['ms_per_step']:.1f} | "
              f"{r['images_per_second']:.1f} | {'n/a' if math.isnan(e) else f'{e:.2f}'} |")
    print()
    if not cuda:
        print(f"target (>= {TARGET} of linear scaling at 4 GPUs): not assessed (a CPU run)")
    elif 4 not in eff or math.isnan(eff[4]):
        why = "no 1-GPU baseline" if not base_ips else "no 4-GPU result"
        print(f"target (>= {TARGET} of linear scaling at 4 GPUs): not measured ({why})")
    else:
        verdict = "met" if eff[4] >= TARGET else "MISSED"
        print(f"target (>= {TARGET} of linear scaling at 4 GPUs): {verdict} ({eff[4]:.2f})")
    return 0 if all(isinstance(r, dict) for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
