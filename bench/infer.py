"""Benchmark: inference through the exported bundle, images/s, and refined scenes/s.

    python bench/infer.py [--device cpu|cuda] [--batches 1 64] [--repeats 5]
                          [--refine-scenes 1] [--refine-iterations 30 --refine-samples 300
                          --refine-steps 120]

The network is the default HOENet (ResNet18 encoder-decoder, 256x256) with freshly initialised
weights (timing does not depend on the values; no weights are downloaded), saved as a Lightning
checkpoint, exported with ``hoe-export``'s ``write_bundle`` and loaded back with
``load_bundle``, so the rows time what a user runs:

- ``network``: ``Predictor.network`` (the forward pass alone) per batch size;
- ``predict``: ``Predictor.predict`` (image preparation, network, joint regressor, state
  assembly, per-image dicts) per batch size;
- ``refine``: ``Predictor.predict(refine=True)`` on synthetic images, scenes per second with the
  sampler settings given (paper defaults K = 30, N = 300, T = 120), on the MuJoCo C backend
  that ``refine_results`` uses.

Median wall time over ``--repeats`` after one warm-up; float32; the GPU is synchronised.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _time(fn, repeats: int, device: torch.device) -> float:
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _bundle(tmp: Path) -> Path:
    import lightning as L

    from hoe_train.export import write_bundle
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    torch.manual_seed(0)
    jr = fit_joint_regressor(steps=0)[0]
    module = HOEModule(stage=2, net=NetConfig(), weights=LossWeights(), joint_regressor=jr,
                       penetration=False).eval()
    trainer = L.Trainer(logger=False, enable_checkpointing=False, accelerator="cpu",
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(tmp / "bench.ckpt")
    return write_bundle(tmp / "bench.ckpt", tmp / "bundle")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--refine-scenes", type=int, default=1, help="0 skips the refine row")
    ap.add_argument("--refine-iterations", type=int, default=30)
    ap.add_argument("--refine-samples", type=int, default=300)
    ap.add_argument("--refine-steps", type=int, default=120)
    args = ap.parse_args()
    device = torch.device(args.device)

    from hoe_train.data.shards import CanonicalDataset
    from hoe_train.data.synth_cli import write_synthetic
    from hoe_train.export import load_bundle

    tmp = Path(tempfile.mkdtemp(prefix="hoe_bench_infer_"))
    predictor = load_bundle(_bundle(tmp), device=device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"# inference bench: {device} ({card}), torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}")
    print("| case | batch | time per batch | images/s |")
    print("|---|---|---|---|")
    for b in args.batches:
        x = torch.rand(b, 3, 256, 256, device=device)
        with torch.no_grad():
            t = _time(lambda: predictor.network(x), args.repeats, device)  # noqa: B023
        print(f"| network | {b} | {t * 1e3:.1f} ms | {b / t:.1f} |")
        imgs = (torch.rand(b, 256, 256, 3) * 255).to(torch.uint8).numpy()
        t = _time(lambda: predictor.predict(imgs, batch_size=b), args.repeats,  # noqa: B023
                  device)
        print(f"| predict | {b} | {t * 1e3:.1f} ms | {b / t:.1f} |")
    if args.refine_scenes > 0:
        n = args.refine_scenes
        write_synthetic(tmp / "synth", n, seed=11, batch_size=n, progress=False,
                        hand_only=0.0, object_only=0.0)
        ds = CanonicalDataset(tmp / "synth")
        imgs = [ds[i]["image"] for i in range(n)]
        K = torch.as_tensor(ds[0]["K"], dtype=torch.float64).numpy()
        from hoe_train.refine.config import RefineConfig

        opts = {"iterations": args.refine_iterations, "samples": args.refine_samples,
                "steps": args.refine_steps}
        config = RefineConfig(**opts, backend="mujoco")
        t0 = time.perf_counter()
        predictor.predict(imgs, K=K, refine=True, refine_config=config)
        t = time.perf_counter() - t0
        print(f"\n| refine (MuJoCo C, K={opts['iterations']}, N={opts['samples']}, "
              f"T={opts['steps']}) | scenes | total | scenes/s |")
        print("|---|---|---|---|")
        print(f"| predict + refine | {n} | {t:.1f} s | {n / t:.3f} |")


if __name__ == "__main__":
    main()
