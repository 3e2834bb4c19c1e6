"""DDP on the CPU (gloo): the rank-aware samplers, two ranks against one process with the same
global batch, and `python train.py trainer=ddp` end to end on two CPU processes.

Run as a script (``python tests/test_ddp.py fit ...``) this file is also the training job of
the comparison: Lightning's ``strategy="ddp"`` starts the other rank by running the same
command again, which needs a script rather than a pytest process.
"""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # as a script, for the child rank Lightning starts
    sys.path.insert(0, str(ROOT))

from hoe_train.data.datamodule import MixedSampler, ShardSampler  # noqa: E402
from hoe_train.training.module import scaled_lr  # noqa: E402

# ---------------------------------------------------------------------------------------------
# samplers


@pytest.mark.parametrize("world", [1, 2, 3])
@pytest.mark.parametrize("n", [12, 13, 14])
def test_rank_shares_are_disjoint_and_make_the_single_process_draw(world, n):
    sizes, weights = [5, 40], [1.0, 2.0]
    for epoch in (0, 1):
        one = MixedSampler(sizes, weights, n, seed=3)
        one.set_epoch(epoch)
        single = list(one)
        shares = []
        for rank in range(world):
            sm = MixedSampler(sizes, weights, n, seed=3, rank=rank, world_size=world)
            sm.set_epoch(epoch)
            shares.append(list(sm))
            assert len(shares[-1]) == len(sm) == n // world
        flat = [d for s in shares for d in s]
        assert len({d[3] for d in flat}) == len(flat)  # disjoint: each draw on one rank
        # together: the single-process draw, less its last n mod world draws
        assert sorted(flat, key=lambda d: d[3]) == single[:n // world * world]
        # step j of the ranks with batch b = step j of one process with batch world * b
        b = 2
        for j in range(n // world // b):
            step = sorted((d for s in shares for d in s[j * b:(j + 1) * b]), key=lambda d: d[3])
            assert step == single[j * world * b:(j + 1) * world * b]


def test_sampler_refuses_a_bad_rank():
    with pytest.raises(ValueError, match="rank 2"):
        MixedSampler([4], [1.0], 8, rank=2, world_size=2)
    with pytest.raises(ValueError, match="cannot be shared"):
        MixedSampler([4], [1.0], 2, world_size=3)
    with pytest.raises(ValueError, match="rank"):
        ShardSampler(4, rank=-1, world_size=2)


@pytest.mark.parametrize("world", [1, 2, 3])
def test_validation_shards_cover_every_sample_once(world):
    for n in (0, 1, 7, 9):
        shares = [list(ShardSampler(n, rank=r, world_size=world)) for r in range(world)]
        assert [len(ShardSampler(n, rank=r, world_size=world)) for r in range(world)] == \
            [len(s) for s in shares]
        assert sorted(i for s in shares for i in s) == list(range(n))


def test_lr_scaling_rules():
    assert scaled_lr(1e-3, "none", 256, 32) == 1e-3
    assert scaled_lr(1e-3, "linear", 256, 32) == pytest.approx(8e-3)
    assert scaled_lr(1e-3, "sqrt", 128, 32) == pytest.approx(2e-3)
    assert scaled_lr(1e-3, "linear", 32, 32) == 1e-3
    with pytest.raises(ValueError, match="lr_scaling"):
        scaled_lr(1e-3, "cubic", 64, 32)


# ---------------------------------------------------------------------------------------------
# data: the loaders of two ranks give the batches of one process with the global batch


@pytest.fixture(scope="module")
def full_data(tmp_path_factory):
    """8 synthetic samples with every annotation (so every loss term is a mean over all the
    samples of a batch, and the mean of two equal shards' means is the batch's mean)."""
    from hoe_train.data.synth_cli import write_synthetic

    root = tmp_path_factory.mktemp("ddp") / "synth"
    write_synthetic(root, 8, seed=11, batch_size=8, progress=False, hand_only=0.0,
                    object_only=0.0)
    return root


def _datamodule(data, batch_size, epoch_size=8):
    from hoe_train.data.augment import AugmentConfig
    from hoe_train.data.datamodule import HOEDataModule, Source

    return HOEDataModule([Source("s", str(data), str(data))], batch_size=batch_size, workers=0,
                         augment=AugmentConfig(), epoch_size=epoch_size, seed=3)


def test_two_ranks_load_the_global_batches(full_data):
    one = list(_datamodule(full_data, 4).train_dataloader())
    ranks = [list(_datamodule(full_data, 2).train_dataloader(rank=r, world_size=2))
             for r in range(2)]
    assert len(one) == len(ranks[0]) == len(ranks[1]) == 2
    for j, batch in enumerate(one):
        # rank r holds draws r, r + 2 of the step: interleave them back
        merged = {k: torch.stack([ranks[i % 2][j][k][i // 2] for i in range(4)])
                  for k in batch}
        for k, v in batch.items():
            torch.testing.assert_close(merged[k], v, equal_nan=True, rtol=0, atol=0)
    val = [list(_datamodule(full_data, 4).val_dataloader(rank=r, world_size=2))
           for r in range(2)]
    assert sum(b["image"].shape[0] for v in val for b in v) == 8


# ---------------------------------------------------------------------------------------------
# two processes (gloo) against one

_CLIP = 1.0  # gradient_clip_val: the gradient's norm is clipped to this


def _fit(data: Path, out: Path, devices: int, batch_size: int, steps: int) -> None:
    """The job of one comparison run (every rank runs it): the real HOEModule (small decoder)
    for ``steps`` steps with per-rank batch ``batch_size`` on ``devices`` CPU processes; rank
    zero writes under ``out`` the net's weights, the first step's gradient (averaged over the
    ranks, before clipping), each step's lr and Adam eps, and the logged train losses."""
    import lightning as L
    from torch import nn

    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule, OptimConfig, RankedData

    torch.set_num_threads(1)

    class FreezeNorm(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            for m in pl_module.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()

    class Record(L.Callback):
        """The logged train loss of every step, the weights after the first and its gradient
        (DDP has averaged it when this hook runs; clipping comes after), the lr and eps."""

        def __init__(self):
            self.losses, self.first, self.grad, self.adam = [], None, None, []

        def on_before_optimizer_step(self, trainer, pl_module, optimizer):
            self.adam.append([optimizer.param_groups[0][k] for k in ("lr", "eps")])
            if self.grad is None:
                self.grad = {k: p.grad.clone() for k, p in pl_module.net.named_parameters()
                             if p.grad is not None}

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.losses.append(float(trainer.callback_metrics["train/total"]))
            if self.first is None:
                self.first = {k: v.clone() for k, v in pl_module.net.state_dict().items()}

    L.seed_everything(0, workers=True, verbose=False)
    regressor = fit_joint_regressor(steps=0)[0]
    L.seed_everything(0, workers=True, verbose=False)
    module = HOEModule(stage=2, net=NetConfig(decoder_channels=(32, 16, 8), head_hidden=32),
                       weights=LossWeights(), joint_regressor=regressor,
                       optim=OptimConfig(lr=1e-3, warmup_steps=1, lr_scaling="linear",
                                         reference_batch=4),
                       batch_size=batch_size, grid_samples=0)
    record = Record()
    trainer = L.Trainer(accelerator="cpu", devices=devices,
                        strategy="ddp" if devices > 1 else "auto", use_distributed_sampler=False,
                        max_epochs=2, max_steps=steps, gradient_clip_val=_CLIP, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0,
                        limit_val_batches=0, callbacks=[FreezeNorm(), record])
    trainer.fit(module, datamodule=RankedData(_datamodule(data, batch_size)))
    if trainer.is_global_zero:
        out.mkdir(parents=True, exist_ok=True)
        torch.save(record.first, out / "net1.pt")
        torch.save(record.grad, out / "grad1.pt")
        (out / "adam.json").write_text(json.dumps(record.adam))
        torch.save(module.net.state_dict(), out / "net.pt")
        (out / "losses.json").write_text(json.dumps(record.losses))


def _fit_in_subprocess(data, out, devices, batch_size, steps):
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    env.pop("LOCAL_RANK", None)
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "fit", str(data),
                           str(out), str(devices), str(batch_size), str(steps)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise AssertionError(f"fit on {devices} process(es) failed ({proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


@pytest.mark.slow
def test_ddp_matches_one_process(full_data, tmp_path):
    """Two gloo ranks with batch 2 each against one process with batch 4, three steps (an
    epoch of 8 draws is 2 steps, so the third is in epoch 1).

    Why they agree: each rank's loss is the mean over its 2 samples of per-sample terms (every
    sample has every annotation), DDP averages the ranks' gradients, so the gradient is that of
    the mean over the 4 samples, which the single process computes; clipping sees the same
    averaged gradient, and linear lr scaling gives both lr x 4 / 4. BatchNorm is the one layer
    that mixes samples: with batch statistics each rank would normalise over its own 2 samples
    (SyncBatchNorm, the ddp default on GPUs, does not run on the CPU), so here BatchNorm runs
    in eval mode (running statistics) in both runs; the comparison is then exact up to float
    summation order.

    What is compared, and why not the weights after three steps: the first gradient (same
    weights, so only the summation order differs) to float32 rounding; the first step's weights
    to what Adam makes of that rounding: its first step is lr g / (|g| + eps) per weight, so
    where |g| is near eps (a gradient that cancels to rounding noise) a gradient difference of
    rounding size moves the weight by up to 2 lr (seen: 1.2e-5 = 0.012 lr, for a clipped
    gradient of 1.5e-10 against 2.7e-10). The weights so moved differ from then on, and the
    later gradients with them, by amounts no precision bounds; the loss, though, changes only
    to first order (sum of g dw, with g ~ 0 where dw is large), so the losses of all three
    steps (the third on epoch 1's draws) are compared to rounding, and the lr of every step
    exactly. A run on other samples fails the gradient check (tested: one process, batch 2);
    another lr the lr and weight checks.
    """
    one, two = tmp_path / "one", tmp_path / "two"
    _fit_in_subprocess(full_data, one, 1, 4, 3)
    _fit_in_subprocess(full_data, two, 2, 2, 3)
    init = _initial_net()
    eps = torch.finfo(torch.float32).eps
    (ga, gb), (a1, b1) = ([torch.load(p / f, weights_only=True) for p in (one, two)]
                          for f in ("grad1.pt", "net1.pt"))
    assert len(ga) > 50  # every parameter's gradient
    assert a1.keys() == b1.keys() == init.keys() and ga.keys() == gb.keys() <= a1.keys()
    # Gradient: each element sums up to 4 x 128^2 pixel terms per layer, through ~20 layers in
    # another order (rank sums + all-reduce): random-order rounding ~sqrt(65536) eps = 256 eps
    # of the tensor's largest entry, x4 for the layers (seen: 27 eps at most).
    tol_g = 1e3 * eps
    flat_a, flat_b = (torch.cat([g[k].flatten() for k in ga]) for g in (ga, gb))
    gap = ((flat_b - flat_a).norm() / flat_a.norm()).item()
    assert gap <= tol_g, f"gradients {gap / eps:.3g} eps apart (relative norm)"
    # Adam's first step: clipping scales g by c = CLIP / (|g| + 1e-6) (torch.nn.utils
    # .clip_grad_norm_), the same in both runs to tol_g; then w1 = w0 (1 - lr wd) - lr phi(c g)
    # with phi(x) = x / (|x| + eps_adam), whose slope is at most eps_adam / (|x| - d + eps_adam)^2
    # within d of x. Plus 4 ulps of float32 rounding of w1 and of the step.
    adam = [json.loads((p / "adam.json").read_text()) for p in (one, two)]
    assert adam[0] == adam[1] and len(adam[0]) == 3  # lr and eps of every step: the same floats
    lr, eps_adam = adam[0][0]
    c = min(1.0, _CLIP / (flat_a.norm().item() + 1e-6))
    well_conditioned = []
    for k in a1:
        if k not in ga:  # buffers (BatchNorm in eval mode: unchanged)
            assert torch.equal(b1[k], a1[k]), k
            continue
        torch.testing.assert_close(gb[k], ga[k], rtol=0, atol=tol_g * ga[k].abs().max().item())
        d = c * tol_g * (ga[k].abs().max() + ga[k].abs())
        near = (c * ga[k].abs() - d).clamp_min(0)
        bound = lr * (d * eps_adam / (near + eps_adam) ** 2).clamp(max=2.0)
        bound = bound + 4 * eps * (a1[k].abs() + lr)
        assert ((b1[k] - a1[k]).abs() <= bound).all(), \
            (k, ((b1[k] - a1[k]).abs() / bound).max().item())
        well_conditioned.append((bound < 0.01 * lr).flatten())
    # ... which is tight (under 1% of lr) for most weights (seen: 81%), so that the check has
    # teeth: a step of another size fails it.
    assert torch.cat(well_conditioned).float().mean() > 0.5
    a, b = (torch.load(p / "net.pt", weights_only=True) for p in (one, two))
    floats = [k for k in a if a[k].is_floating_point()]
    step = torch.cat([(a[k] - init[k]).abs().flatten() for k in floats])
    assert step.median() > 1e-4  # the runs trained (so the agreement is not trivial)
    # The logged losses (means over the ranks): the mean over <= 4 x 22 x 64^2 terms sums
    # pairwise (log2 of that ~ 19 eps), plus the first-order change sum(g dw) through the
    # weights Adam moved apart (g ~ 0 there): 1e-5 ~ 84 eps (seen: step 1 exact, then 4 eps).
    la, lb = (json.loads((p / "losses.json").read_text()) for p in (one, two))
    assert len(la) == len(lb) == 3
    assert lb == pytest.approx(la, rel=1e-5)


def _initial_net():
    import lightning as L

    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    L.seed_everything(0, workers=True, verbose=False)
    regressor = fit_joint_regressor(steps=0)[0]
    L.seed_everything(0, workers=True, verbose=False)
    m = HOEModule(stage=2, net=NetConfig(decoder_channels=(32, 16, 8), head_hidden=32),
                  weights=LossWeights(), joint_regressor=regressor)
    return m.net.state_dict()


# ---------------------------------------------------------------------------------------------
# train.py trainer=ddp on two CPU processes

TINY = ["data.n=12", "data.val_n=4", "data.batch_size=2", "data.loader_workers=0",
        "model.joint_regressor.steps=30", "trainer.max_epochs=1", "trainer.max_steps=2",
        "trainer.log_every_n_steps=1", "callbacks.progress=none", "data.epoch_size=8"]


@pytest.mark.slow
def test_train_py_ddp_on_two_cpu_processes(tmp_path):
    env = dict(os.environ, HOE_ROOT=str(tmp_path), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    env.pop("LOCAL_RANK", None)
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "stage=1", "trainer=ddp",
                           "trainer.accelerator=cpu", "trainer.devices=2", *TINY],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    runs = [p for p in (tmp_path / "outputs" / "train" / "s1").iterdir() if p.is_dir()]
    assert len(runs) == 1, runs  # the second rank ran in the first one's Hydra folder
    run = runs[0]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == \
        ["best-epoch=000.ckpt", "last.ckpt"]
    assert sorted(tmp_path.rglob("*.ckpt")) == sorted((run / "checkpoints").glob("*.ckpt"))
    # linear scaling: lr 1e-3 for a global batch of 32, here 2 ranks x 2
    assert "learning rate 0.000125 = 0.001 scaled linear to the global batch 4" in proc.stderr
    assert proc.stderr.count("learning rate") == 1  # printed on rank zero only
    rows = list(csv.DictReader(open(run / "csv" / "metrics.csv")))
    assert any(r.get("train/total") for r in rows)
    assert any(r.get("val/mpjpe_rr_mm") for r in rows)
    assert len(list((run / "val_grid").glob("*.png"))) == 1
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 2


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "fit":
        _fit(Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]),
             int(sys.argv[6]))
    else:
        sys.exit(f"usage: {sys.argv[0]} fit DATA OUT DEVICES BATCH STEPS")
