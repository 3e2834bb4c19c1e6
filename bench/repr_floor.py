"""The representation's own floor: the MPJPE of a perfect network (issue 21, item 5).

    python bench/repr_floor.py [--n 256] [--seed 4242] [--out DIR] [--regressor PATH]
                               [--mano-frames 256] [--threads 1]

Training scores a network by the root-relative MPJPE [mm] (wrist, OpenPose joint 0) of the
joints that the frozen joint regressor J makes of its (beta, theta), against ``joints_3d``
(``HOEModule._metrics``). A network that predicted the ground-truth state exactly would score
the rows below, so no training can go under them. Rows (per sample: the mean over the 21
joints, ``hoe_train.metrics.pose.mpjpe_mm``; then mean, median, p90 and max over the samples):

- ``J(beta*, theta*)``: the ground-truth ellipsoid state of each held-out synthetic sample
  (``--seed``, as ``bench/train_synth.py``'s held-out set; generated on the CPU unless cached
  under ``--out``) through J, float32 as training evaluates: the representation's floor.
- ``HandModel(beta*, theta*)``: the hand model's own joints of the stored state: the labels'
  noise (synthetic labels are those joints, stored in float32 in the camera frame).
- ``J against HandModel``: J's own error on the same states.
- ``bf16 (beta*, theta*)``: the state rounded to bfloat16 first, as the parameter head's
  outputs are under ``precision=bf16-mixed`` (the GPU default): the floor there.
- ``augmented``: the same samples through the loader's augmentation (``data.augment``'s
  defaults): the labels training fits (rolled camera, zoom, shift).
- ``scale-blind``: the state at the set's geometric-mean hand size (every ``beta`` shifted by
  one constant): a hand scaled by k at k times the depth makes the same crop, so an estimator
  that cannot read the size from anything else (the object's) errs this much.
- ``converted MANO``: posed MANO hands (the fake MANO layouts of ``bench/label_residual.py``,
  ``--mano-frames`` random poses each) converted to the ellipsoid state as ``hoe-convert``
  does (``mano_to_state``), through J, against MANO's joints, which a converted dataset stores
  as ``joints_3d``: the floor on converted real data (the fit's residual included).

J is the regressor training uses: ``--regressor``, else the file of the training config's
``model.joint_regressor.path`` if it exists, else one fitted with that config's settings (not
saved), whose held-out report is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import git_commit  # noqa: E402

from hoe_train.metrics.pose import ROOT_WRIST, mpjpe_mm  # noqa: E402


def _stats(name: str, err_mm: np.ndarray) -> str:
    e = err_mm[np.isfinite(err_mm)]
    return (f"| {name} | {len(e)} | {e.mean():.4g} | {np.median(e):.4g} | "
            f"{np.percentile(e, 90):.4g} | {e.max():.4g} |")


def _regressor(path: str | None):
    """The joint regressor training uses, and where it came from."""
    from hydra import compose, initialize_config_dir

    from hoe_train.models.joint_regressor import fit_joint_regressor, load_joint_regressor
    from hoe_train.training.run import regressor_report

    if path:
        return load_joint_regressor(path), f"loaded from {path}"
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config")
    jr = cfg.model.joint_regressor
    if Path(jr.path).is_file():
        return load_joint_regressor(jr.path), f"loaded from {jr.path}"
    model, metrics = fit_joint_regressor(steps=int(jr.steps), batch=int(jr.batch),
                                         lr=float(jr.lr), seed=int(cfg.seed))
    return model, (f"fitted as training fits it (steps={jr.steps}, batch={jr.batch}, "
                   f"lr={jr.lr}, seed={cfg.seed}); {regressor_report(metrics)}")


def _held_out(out: Path, n: int, seed: int):
    """The held-out synthetic set (train_synth's settings on this device), as tensors."""
    from hoe_train.data.datamodule import TrainingSamples
    from hoe_train.data.default import ensure_synthetic
    from hoe_train.data.schema import FLAGS

    sys.path.insert(0, str(ROOT / "bench"))
    from train_synth import GEN_BATCH

    root = ensure_synthetic(out / "data" / "heldout", n, seed, progress=False, device="auto",
                            batch_size=GEN_BATCH)
    ds = TrainingSamples(root)
    rows = [ds[i] for i in range(len(ds))]
    keep = [i for i, s in enumerate(rows) if s["has"][FLAGS.index("hand_3d")]
            and s["has"][FLAGS.index("hand_ellipsoids")]]
    pick = {k: torch.stack([rows[i][k] for i in keep]) for k in
            ("beta", "theta", "palm_centre", "joints_3d")}
    return root, keep, pick


def _augmented(root: Path, keep: list[int], regressor) -> np.ndarray:
    """MPJPE of J on the augmented labels of each kept sample (epoch 0, draw = index)."""
    from hoe_train.data.augment import AugmentConfig
    from hoe_train.data.datamodule import TrainingSamples

    ds = TrainingSamples(root, augment=AugmentConfig(), seed=0)
    rows = [ds[(i, 0, i)] for i in keep]
    beta, theta, joints = (torch.stack([r[k] for r in rows]) for k in
                           ("beta", "theta", "joints_3d"))
    with torch.no_grad():
        pred = regressor(beta, theta)
    return mpjpe_mm(pred.numpy(), joints.numpy(), root=ROOT_WRIST)


def _scale_blind(beta, theta, joints, hand) -> tuple[np.ndarray, float]:
    """MPJPE of the state at the geometric-mean size (beta - mean(beta) + the set's mean),
    and how exactly a constant beta shift scales the hand (largest relative deviation)."""
    delta = beta.double().mean((1, 2))
    shift = (delta.mean() - delta)[:, None, None]
    with torch.no_grad():
        base = hand(beta.double(), theta.double()).joints
        moved = hand(beta.double() + shift, theta.double()).joints
    rr = lambda j: j - j[:, :1]  # noqa: E731
    expected = rr(base) * torch.exp(shift)
    scale_dev = float(((rr(moved) - expected).norm(dim=-1).max(1).values
                       / rr(base).norm(dim=-1).max(1).values).max())
    return mpjpe_mm(moved.numpy(), joints.double().numpy(), root=ROOT_WRIST), scale_dev


def _converted_mano(frames: int, seed: int, regressor) -> list[tuple[str, np.ndarray]]:
    """MPJPE of J on MANO hands converted to the ellipsoid state, against MANO's joints."""
    from convert import _model, _poses

    from hoe_train.mano import ManoLayer
    from hoe_train.mano.fake import fake_mano_raw, reproportioned_mano_raw
    from hoe_train.mano.to_ellipsoids import mano_to_state, segment_labels

    out = []
    for name, raw in (("fake MANO", None),
                      ("reproportioned fake MANO", reproportioned_mano_raw(fake_mano_raw(seed)))):
        model = _model(seed, 4.0, raw)
        pose = _poses(frames, seed).double()
        with torch.no_grad():
            posed = ManoLayer(model)(pose, torch.zeros(frames, 10, dtype=torch.float64))
        res = mano_to_state(posed.vertices.numpy(), segment_labels(model.weights),
                            reference=model.v_template)
        with torch.no_grad():
            pred = regressor(torch.from_numpy(res["beta"]), torch.from_numpy(res["theta"]))
        pred = pred.numpy() + res["palm_centre"][:, None]
        out.append((f"converted {name}: J(beta*, theta*) against MANO's joints, {frames} "
                    "poses", mpjpe_mm(pred, posed.joints.numpy(), root=ROOT_WRIST)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="held-out synthetic samples")
    ap.add_argument("--seed", type=int, default=4242, help="their seed (train_synth's)")
    ap.add_argument("--out", default=None, help="folder of the held-out set (default: a "
                                                "temporary one)")
    ap.add_argument("--regressor", default=None, help="a joint_regressor.pt (default: "
                                                      "training's)")
    ap.add_argument("--mano-frames", type=int, default=256, help="converted MANO poses per "
                                                                 "layout (0: none)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    out = Path(args.out or tempfile.mkdtemp(prefix="hoe_repr_floor_"))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# representation floor: commit {git_commit()}, torch {torch.__version__}, threads="
          f"{torch.get_num_threads()}, cpus={os.cpu_count()}, load={load:.2f}")

    from hoe_train.hand.model import HandModel

    regressor, how = _regressor(args.regressor)
    regressor.eval()
    print(f"# joint regressor: {how}")
    t1 = time.perf_counter()
    root, keep, s = _held_out(out, args.n, args.seed)
    print(f"# held-out set: {root} ({args.n} samples, seed {args.seed}; {len(keep)} with a "
          f"hand; ready in {time.perf_counter() - t1:.0f} s)")
    beta, theta, palm, joints = s["beta"], s["theta"], s["palm_centre"], s["joints_3d"]
    gt = joints.numpy()
    hand = HandModel()
    with torch.no_grad():
        j32 = regressor(beta, theta)
        fk32 = hand(beta, theta, translation=palm).joints
        fk64 = hand.double()(beta.double(), theta.double(), translation=palm.double()).joints
        jbf = regressor(beta.bfloat16().float(), theta.bfloat16().float())
    blind, scale_dev = _scale_blind(beta, theta, joints, hand.double())
    rows = [
        ("J(beta*, theta*) against joints_3d (float32): the floor", mpjpe_mm(j32.numpy(), gt,
                                                                            root=ROOT_WRIST)),
        ("HandModel(beta*, theta*) against joints_3d, float32: label noise",
         mpjpe_mm(fk32.numpy(), gt, root=ROOT_WRIST)),
        ("HandModel(beta*, theta*) against joints_3d, float64: label noise",
         mpjpe_mm(fk64.numpy(), gt.astype(np.float64), root=ROOT_WRIST)),
        ("J against HandModel (float64) on the same states: J's own error",
         mpjpe_mm(j32.double().numpy(), (fk64 - palm.double()[:, None]).numpy(),
                  root=ROOT_WRIST)),
        ("J(bf16 beta*, bf16 theta*) against joints_3d: the floor under bf16-mixed",
         mpjpe_mm(jbf.numpy(), gt, root=ROOT_WRIST)),
        ("J(beta*, theta*) against joints_3d after the loader's augmentation",
         _augmented(root, keep, regressor)),
        ("scale-blind: the state at the set's mean size (HandModel, float64)", blind),
    ]
    if args.mano_frames:
        rows += _converted_mano(args.mano_frames, 0, regressor)
    print("\n| ground truth through | samples | mean [mm] | median | p90 | max |\n"
          "|---|---|---|---|---|---|")
    for name, err in rows:
        print(_stats(name, err))
    log_size = beta.double().mean((1, 2))
    print(f"\n# hand size: std of the mean log-radius offset {float(log_size.std()):.4f} "
          f"(a {100 * float(log_size.std()):.1f} % size spread); a constant beta shift scales "
          f"the hand to a relative {scale_dev:.1e}")
    print(f"# {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
