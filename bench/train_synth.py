"""Quality run: stage 1 then stage 2 on the synthetic data, evaluated on held-out samples.

    python bench/train_synth.py [--minutes 15] [--n 16384] [--batch 64] [--out DIR]
                                [--heldout 512] [--gen-workers 1]

Runs ``train.py stage=1`` and then ``stage=2`` (each for half of ``--minutes`` of wall time,
Lightning's ``max_time``) on ``--n`` synthetic training samples, under ``DIR`` (default a
temporary folder, HOE_ROOT there). Then evaluates the network at initialisation and after each
stage on a held-out synthetic set (another seed, so unseen grasps and object sizes): root-relative
MPJPE [mm], hand and object mask IoU, object-centre error [mm] and the predicted state's L_in,
printed as a table; the learning curves (train loss, validation MPJPE) go to
``DIR/learning_curves.png``. Targets (issue 6): MPJPE below 15 mm, hand IoU above 0.8.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hoe_train.training.folders import NoRunError, latest_run  # noqa: E402
from hoe_train.training.module import COMPILE  # noqa: E402

# The generation batch: large on the GPU, where generation is bound by the host issuing
# kernels, so a batch costs about the same at 256 and 512 (bench/RESULTS.md).
GEN_BATCH = 512 if torch.cuda.is_available() else 32


def _train(out: Path, stage: int, minutes: float, n: int, batch: int,
           compile_: str = "none", gen_workers: int = 1) -> Path:
    env = dict(os.environ, HOE_ROOT=str(out))
    half = int(minutes * 60 / 2)
    cmd = [sys.executable, str(ROOT / "train.py"), f"stage={stage}", f"data.n={n}",
           f"data.batch_size={batch}", "data.loader_workers=8", "trainer.max_epochs=1000",
           f"trainer.max_time=00:00:{half // 60:02d}:{half % 60:02d}",
           "callbacks.progress=none", "data.val_n=256", f"trainer.compile={compile_}",
           # generation: stage 1 makes the sets, stage 2 reuses them
           f"data.gen_batch_size={GEN_BATCH}", f"data.workers={gen_workers}"]
    subprocess.run(cmd, cwd=out, env=env, check=True)
    try:
        run, _ = latest_run(out / "outputs", f"s{stage}", "latest", finished=True)
    except NoRunError as exc:
        raise SystemExit(f"bench/train_synth.py: train.py stage={stage} left no finished run "
                         f"({exc})") from exc
    return run.checkpoint


@torch.no_grad()
def _evaluate(module, loader, device) -> dict:
    from hoe_train.hand.model import HandModel
    from hoe_train.losses.penetration import penetration_loss

    module.eval().to(device)
    sums, counts = {}, {}
    hm = HandModel().to(device)
    for batch in loader:
        b = {k: v.to(device) for k, v in batch.items()}
        out = module(b["image"])
        joints = module.joint_regressor(out["beta"].float(), out["theta"].float())
        for name, (value, k) in module._metrics(b, out, joints).items():
            if k:
                sums[name] = sums.get(name, 0.0) + float(value) * k
                counts[name] = counts.get(name, 0) + k
        st = hm(out["beta"].float(), out["theta"].float(), out["phi"].float())
        lin = penetration_loss(st.centres, st.radii, st.rotations, reduction="none")
        sums["l_in"] = sums.get("l_in", 0.0) + float(lin.sum())
        counts["l_in"] = counts.get("l_in", 0) + len(lin)
    return {k: sums[k] / counts[k] for k in sums}


def _curves(runs: list[Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    offset = 0
    for run in runs:
        rows = list(csv.DictReader(open(run / "csv" / "metrics.csv")))
        tr = [(int(r["step"]) + offset, float(r["train/total"])) for r in rows
              if r.get("train/total")]
        va = [(int(r["step"]) + offset, float(r["val/mpjpe_rr_mm"])) for r in rows
              if r.get("val/mpjpe_rr_mm")]
        label = run.parent.name
        if tr:
            axes[0].plot(*zip(*tr, strict=True), label=label)
            offset = tr[-1][0]
        if va:
            axes[1].plot(*zip(*va, strict=True), marker="o", label=label)
    axes[0].set(xlabel="step", ylabel="train loss", yscale="log")
    axes[1].set(xlabel="step", ylabel="val root-relative MPJPE [mm]")
    for a in axes:
        a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--out", default=None)
    ap.add_argument("--compile", choices=COMPILE, default="none",
                    help="trainer.compile of both stages (compilation counts against the time)")
    ap.add_argument("--heldout", type=int, default=512, help="held-out samples (seed 4242)")
    ap.add_argument("--gen-workers", type=int, default=1,
                    help="generation processes for the training and held-out sets (the data "
                         "do not depend on it)")
    args = ap.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="hoe_train_synth_"))
    out.mkdir(parents=True, exist_ok=True)
    device = "cuda" if torch.cuda.is_available() else "cpu"

    from hoe_train.data.datamodule import HOEDataModule, Source
    from hoe_train.data.default import ensure_synthetic
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    held = ensure_synthetic(out / "data" / "heldout", args.heldout, 4242, progress=False,
                            device="auto", batch_size=GEN_BATCH,
                            workers=args.gen_workers)
    loader = HOEDataModule([Source("held", str(held), str(held))], batch_size=64,
                           workers=4).val_dataloader()
    init = HOEModule(stage=2, net=NetConfig(), weights=LossWeights(),
                     joint_regressor=fit_joint_regressor(steps=0)[0])
    rows = {"initialisation": _evaluate(init, loader, device)}
    ckpts = []
    for stage in (1, 2):
        ckpt = _train(out, stage, args.minutes, args.n, args.batch, args.compile,
                      args.gen_workers)
        ckpts.append(ckpt)
        module = HOEModule.load_from_checkpoint(ckpt, map_location="cpu", strict=False,
                                                **_module_args(ckpt))
        rows[f"after stage {stage}"] = _evaluate(module, loader, device)
    _curves([c.parent.parent for c in ckpts], out / "learning_curves.png")
    keys = ("mpjpe_rr_mm", "hand_iou", "object_iou", "object_centre_mm", "l_in")
    print(f"# train_synth: {device}, {args.minutes} min, n={args.n}, batch {args.batch}; "
          f"held-out {args.heldout} samples (seed 4242); curves {out / 'learning_curves.png'}")
    print("| model | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, m in rows.items():
        print(f"| {name} | " + " | ".join(f"{m.get(k, float('nan')):.3f}" for k in keys) + " |")


def _module_args(ckpt: Path) -> dict:
    """The constructor arguments a checkpoint's hyperparameters do not rebuild by themselves."""
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import load_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import OptimConfig

    hp = torch.load(ckpt, map_location="cpu", weights_only=False)["hyper_parameters"]
    run_root = ckpt.parents[5]  # HOE_ROOT: outputs/train/sN/<run>/checkpoints/last.ckpt
    return dict(net=NetConfig(**{**hp["net"], "decoder_channels": tuple(
                    hp["net"]["decoder_channels"])}),
                weights=LossWeights(**hp["weights"]), optim=OptimConfig(**hp["optim"]),
                compile="none",  # evaluation runs eagerly, whatever training compiled
                joint_regressor=load_joint_regressor(run_root / "data" / "joint_regressor.pt"))


if __name__ == "__main__":
    main()
