"""Two-stage training: configurations, `python train.py stage=1|2` end to end, overfitting,
resuming, and the loss masking of hand-only batches."""

import copy
import csv
import functools
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.n=12", "data.val_n=4", "data.batch_size=4", "data.loader_workers=0",
        "model.joint_regressor.steps=30", "trainer.max_epochs=1", "trainer.max_steps=2",
        "trainer.log_every_n_steps=1", "callbacks.progress=none", "data.epoch_size=8"]


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


@pytest.mark.parametrize("overrides", [
    ["stage=s1"], ["stage=s2"], ["trainer=ddp"], ["task=joint_regressor"],
    ["losses.weights.penetration=0", "losses.penetration=false"], ["resume=latest"],
    ["trainer.compile=loss", "trainer.compile_mode=reduce-overhead"], ["trainer.compile=step"],
    ["data.augment_on=device"], ["data.augment_on=loader"],
])
def test_every_config_option_composes(overrides):
    cfg = _compose(overrides)
    assert cfg.stage.number in (1, 2)
    assert cfg.trainer.optim.lr > 0
    if "trainer=ddp" in overrides:
        assert cfg.trainer.strategy == "ddp" and cfg.trainer.devices == -1


def test_module_builds_for_each_stage():
    from omegaconf import OmegaConf

    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import JointRegressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    cfg = _compose([])
    for stage in (1, 2):
        m = HOEModule(stage=stage, net=NetConfig(), joint_regressor=JointRegressor(),
                      weights=LossWeights(**OmegaConf.to_container(cfg.losses.weights)))
        out = m(torch.zeros(1, 3, 256, 256, dtype=torch.uint8))
        assert out["beta"].shape == (1, 16, 3)
        assert not any(p.requires_grad for p in m.joint_regressor.parameters())


def _train_py(tmp_path, *args, check=True):
    env = dict(os.environ, HOE_ROOT=str(tmp_path), PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), *args, *TINY],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"train.py {args} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


@pytest.mark.slow
def test_train_py_stage_1_then_2(tmp_path):
    _train_py(tmp_path, "stage=1")
    s1 = list((tmp_path / "outputs" / "train" / "s1").glob("*/checkpoints/last.ckpt"))
    assert len(s1) == 1
    run = s1[0].parent.parent
    assert (run / "config.yaml").is_file()
    rows = list(csv.DictReader(open(next((run / "csv").glob("metrics.csv")))))
    assert any(r.get("train/total") for r in rows)
    assert any(r.get("val/mpjpe_rr_mm") for r in rows)
    assert list((run / "val_grid").glob("*.png"))
    assert (tmp_path / "data" / "joint_regressor.pt").is_file()
    proc = _train_py(tmp_path, "stage=2")
    assert "starts from" in proc.stderr and str(s1[0]) in proc.stderr
    assert list((tmp_path / "outputs" / "train" / "s2").glob("*/checkpoints/last.ckpt"))


def test_stage_2_without_stage_1_says_what_to_do(tmp_path):
    proc = _train_py(tmp_path, "stage=2", check=False)
    assert proc.returncode == 2
    assert "no finished stage-1 run" in proc.stderr and "stage=1" in proc.stderr


def test_bad_task_is_named(tmp_path):
    proc = _train_py(tmp_path, "task=nope", check=False)
    assert proc.returncode == 2 and "task=nope: expected one of train, joint_regressor" in \
        proc.stderr


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from hoe_train.data.synth_cli import write_synthetic

    root = tmp_path_factory.mktemp("train") / "synth"
    write_synthetic(root, 8, seed=11, batch_size=8, progress=False, hand_only=0.0,
                    object_only=0.0)
    return root


@pytest.fixture(scope="module")
def regressor():
    from hoe_train.models.joint_regressor import fit_joint_regressor

    return fit_joint_regressor(steps=0)[0]


def _module(stage, regressor, lr=1e-3):
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule, OptimConfig

    torch.manual_seed(0)
    return HOEModule(stage=stage, net=NetConfig(), weights=LossWeights(),
                     joint_regressor=regressor, optim=OptimConfig(lr=lr, warmup_steps=1))


@pytest.mark.slow
def test_overfits_eight_samples(tiny_data, regressor):
    from hoe_train.data.datamodule import TrainingSamples, collate

    ds = TrainingSamples(tiny_data)
    batch = collate([ds[i] for i in range(8)])
    m = _module(1, regressor)
    opt = torch.optim.AdamW(m.net.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        _, _, total, _ = m._shared(batch)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(total.item())
    assert losses[-1] < losses[0] / 10, losses


def test_hand_only_batch_gives_no_object_gradient(tiny_data, regressor):
    from hoe_train.data.datamodule import TrainingSamples, collate
    from hoe_train.data.schema import FLAGS

    ds = TrainingSamples(tiny_data)
    batch = collate([ds[i] for i in range(2)])
    for f in ("object_pose", "object_mask", "object_physics"):
        batch["has"][:, FLAGS.index(f)] = False
    for k in ("phi", "object_centre_3d", "object_centre_2d", "object_rotation"):
        batch[k] = torch.full_like(batch[k], float("nan"))
    batch["object_mask"][:] = False
    m = _module(2, regressor)
    out = m(batch["image"])
    for v in out.values():
        v.retain_grad()
    joints = m.joint_regressor(out["beta"], out["theta"])
    total, terms = m.loss(out, batch, joints)
    total.backward()
    assert torch.isfinite(total)
    assert out["phi"].grad is None or not out["phi"].grad.abs().any()
    assert not out["object_mask"].grad.abs().any()
    assert not out["heatmaps"].grad[:, 21].abs().any()  # the object centre's channel
    assert out["theta"].grad.abs().any()


def _stop_after_first_epoch():
    """A callback that ends the run after epoch 0 as an interruption would (the LR schedule
    stays that of the whole run, unlike a shorter max_epochs)."""
    import lightning as L

    class Stop(L.Callback):
        def on_train_epoch_end(self, trainer, pl_module):
            trainer.should_stop = True

    return Stop()


def _fit(module, data, root, epochs, ckpt=None, stop_early=False):
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger

    from hoe_train.data.augment import AugmentConfig
    from hoe_train.data.datamodule import HOEDataModule, Source

    dm = HOEDataModule([Source("s", str(data), None)], batch_size=4, workers=0,
                       augment=AugmentConfig(), seed=3)
    trainer = L.Trainer(max_epochs=epochs, accelerator="cpu", logger=CSVLogger(root, name="",
                        version="csv"), default_root_dir=root, enable_progress_bar=False,
                        enable_model_summary=False, log_every_n_steps=1,
                        callbacks=[ModelCheckpoint(dirpath=root / "ckpt", save_last=True)]
                        + ([_stop_after_first_epoch()] if stop_early else []),
                        num_sanity_val_steps=0, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=dm.train_dataloader(), ckpt_path=ckpt)
    rows = csv.DictReader(open(root / "csv" / "metrics.csv"))
    return {int(r["step"]): float(r["train/total"]) for r in rows if r.get("train/total")}


@pytest.mark.slow
def test_resume_reproduces_the_uninterrupted_run(tiny_data, regressor, tmp_path):
    import lightning as L

    L.seed_everything(0)
    full = _fit(_module(1, regressor), tiny_data, tmp_path / "full", epochs=2)
    L.seed_everything(0)
    cut = _fit(_module(1, regressor), tiny_data, tmp_path / "cut", epochs=2, stop_early=True)
    assert sorted(cut) == [0, 1]
    L.seed_everything(123)  # the checkpoint, not the seed, must carry the run on
    resumed = _fit(_module(1, regressor), tiny_data, tmp_path / "cut", epochs=2,
                   ckpt=str(tmp_path / "cut" / "ckpt" / "last.ckpt"))
    later = sorted(k for k in full if k >= 2)
    assert later and all(k in resumed for k in later)
    for k in later:
        assert resumed[k] == pytest.approx(full[k], rel=1e-4), (k, resumed[k], full[k])


def _seen_batches(data, root, stop_at=None, resume=False):
    """The training images of each step of a 2-epoch run (6 steps an epoch) through
    train.py's data path (HOEDataModule behind RankedData, two loader workers) and its
    LastCheckpoint; ``stop_at``: SIGTERM at the end of that step, as train.py's Ctrl-C does
    (Lightning stops, LastCheckpoint saves); ``resume``: continue from root's last.ckpt. The
    module is a single weight: only the data order matters here."""
    import lightning as L

    from hoe_train.data.augment import AugmentConfig
    from hoe_train.data.datamodule import HOEDataModule, Source
    from hoe_train.training.callbacks import LastCheckpoint
    from hoe_train.training.module import RankedData

    class Recorder(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))
            self.seen = []

        def training_step(self, batch, batch_idx):
            self.seen.append(batch["image"].clone())
            return self.w * batch["image"].float().mean()

        def configure_optimizers(self):
            return torch.optim.SGD([self.w], lr=0.0)

    class Sigterm(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if trainer.global_step == stop_at:
                os.kill(os.getpid(), signal.SIGTERM)

    dm = HOEDataModule([Source("s", str(data), None)], batch_size=2, workers=2,
                       augment=AugmentConfig(), epoch_size=12, seed=3)
    module = Recorder()
    trainer = L.Trainer(max_epochs=2, accelerator="cpu", logger=False, default_root_dir=root,
                        enable_progress_bar=False, enable_model_summary=False,
                        use_distributed_sampler=False, num_sanity_val_steps=0,
                        limit_val_batches=0, enable_checkpointing=True,
                        callbacks=[LastCheckpoint(root / "ckpt", 100), Sigterm()])
    ckpt = str(root / "ckpt" / "last.ckpt") if resume else None
    if stop_at is None:
        trainer.fit(module, datamodule=RankedData(dm), ckpt_path=ckpt)
    else:
        with pytest.raises(SystemExit):  # Lightning's SIGTERMException
            trainer.fit(module, datamodule=RankedData(dm), ckpt_path=ckpt)
        assert trainer.global_step == stop_at
    return module.seen


@pytest.fixture(scope="module")
def uninterrupted(tiny_data, tmp_path_factory):
    return _seen_batches(tiny_data, tmp_path_factory.mktemp("order") / "full")


@pytest.mark.slow
@pytest.mark.parametrize("stop_at", [3, 6, 8])
def test_resume_mid_epoch_keeps_the_sample_order(tiny_data, uninterrupted, tmp_path, stop_at):
    """Interrupted after ``stop_at`` steps (mid epoch 0, at its last batch, mid epoch 1) and
    resumed: the steps see the uninterrupted run's samples, in its order, none twice."""
    assert len(uninterrupted) == 12
    head = _seen_batches(tiny_data, tmp_path, stop_at=stop_at)
    tail = _seen_batches(tiny_data, tmp_path, resume=True)
    assert len(head) == stop_at and len(head) + len(tail) == len(uninterrupted)
    for step, (got, want) in enumerate(zip(head + tail, uninterrupted, strict=True)):
        assert torch.equal(got, want), f"step {step + 1}: not the uninterrupted run's batch"


def test_compiled_loss_is_one_graph_and_matches_eager(tiny_data, regressor):
    """trainer.compile=loss: the joint regressor and every stage-2 term (the Warp penetration op
    included, as a custom operator) trace as one graph with no break, and the compiled step
    gives the eager losses and gradients. aot_eager traces forward and backward as inductor
    would, without generating code (inductor's CPU compile takes minutes on 2 cores)."""
    from hoe_train.data.datamodule import TrainingSamples, collate
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    ds = TrainingSamples(tiny_data)
    batch = collate([ds[i] for i in range(4)])
    batch["has"][1, 4:] = False  # a hand-only sample: the masking stays inside the graph
    eager = _module(2, regressor)
    torch.manual_seed(0)
    compiled = HOEModule(stage=2, net=NetConfig(), weights=LossWeights(),
                         joint_regressor=regressor, compile="loss", compile_backend="aot_eager")
    compiled.load_state_dict(eager.state_dict())
    with torch.no_grad():
        out = eager(batch["image"])
    explained = torch._dynamo.explain(eager._losses)(out, batch)
    assert explained.graph_break_count == 0, [b.reason for b in explained.break_reasons]
    assert explained.graph_count == 1
    results = []
    for m in (eager, compiled):
        m.zero_grad()
        _, _, total, terms = m._shared(batch)
        total.backward()
        grads = torch.cat([p.grad.flatten() for p in m.net.parameters() if p.grad is not None])
        results.append((terms, grads))
    (t_e, g_e), (t_c, g_c) = results
    assert set(t_e) == set(t_c)
    for k in t_e:
        torch.testing.assert_close(t_c[k], t_e[k], rtol=1e-5, atol=1e-6, msg=k)
    assert (g_c - g_e).norm() <= 1e-5 * g_e.norm()
    # validation (no gradients, as under Lightning's inference mode) stays eager: no second
    # trace of the graphs for it
    fresh = HOEModule(stage=2, net=NetConfig(), weights=LossWeights(),
                      joint_regressor=regressor, compile="loss", compile_backend="aot_eager")
    with torch.inference_mode():
        fresh._shared(batch)
    assert fresh._compiled is None


def test_bad_augment_on_is_named(tmp_path):
    proc = _train_py(tmp_path, "data.augment_on=gpu", check=False)
    assert proc.returncode == 2 and "data.augment_on=gpu: expected one of auto" in proc.stderr


def test_bad_compile_option_is_named(tmp_path):
    proc = _train_py(tmp_path, "trainer.compile=fast", check=False)
    assert proc.returncode == 2 and "trainer.compile=fast: expected one of none" in proc.stderr
    with pytest.raises(ValueError, match="compile='fast'"):
        from hoe_train.training.module import HOEModule

        HOEModule(stage=1, net=None, weights=None, joint_regressor=None, compile="fast")


@pytest.mark.parametrize("augment_on", ["loader", "device"])
def test_training_step_makes_no_host_to_device_copy(tiny_data, regressor, monkeypatch,
                                                    augment_on):
    """A warm stage-2 step (network, joint regressor, every loss term, forward and backward;
    with augment_on="device" also the batch's augmentation) builds no tensor from host data on
    the device and reads nothing back: on a GPU each such copy synchronises the stream, so the
    host could not queue kernels ahead. Run on the meta device, where a value read fails and a
    host-to-device copy shows as an operation mixing host and meta tensors (or a tensor
    constructed from Python data on meta)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from hoe_train.data.augment import AugmentConfig
    from hoe_train.data.datamodule import TrainingSamples, collate

    ds = TrainingSamples(tiny_data, augment=AugmentConfig(), augment_on=augment_on)
    batch = collate([ds[(i, 0, i)] for i in range(4)])
    batch["has"][1, 4:] = False
    meta = torch.device("meta")
    m = _module(2, copy.deepcopy(regressor)).to(meta)  # not the shared fixture's
    batch = {k: v.to(meta) for k, v in batch.items()}
    *_, total, _ = m._shared(batch)  # warm: per-device constants are made once
    total.backward()
    copies = []

    class Watch(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            tensors = [a for a in (*args, *(kwargs or {}).values())
                       if isinstance(a, torch.Tensor)]
            host = [t for t in tensors if t.device.type == "cpu" and t.dim() > 0]
            if host and any(t.device.type == "meta" for t in tensors):
                copies.append(str(func))
            result = func(*args, **(kwargs or {}))
            if func is torch.ops.aten._to_copy.default and host:
                copies.append(str(func))
            return result

    def constructor(original):
        def wrapped(data, *a, **kw):
            result = original(data, *a, **kw)
            if isinstance(result, torch.Tensor) and result.device.type == "meta" and not (
                    isinstance(data, torch.Tensor) and data.device.type == "meta"):
                copies.append(original.__name__)
            return result
        return wrapped

    monkeypatch.setattr(torch, "tensor", constructor(torch.tensor))
    monkeypatch.setattr(torch, "as_tensor", constructor(torch.as_tensor))
    new_tensor = torch.Tensor.new_tensor
    monkeypatch.setattr(torch.Tensor, "new_tensor",
                        lambda self, data, *a, **kw: constructor(
                            functools.partial(new_tensor, self))(data, *a, **kw))
    with Watch():
        *_, total, _ = m._shared(batch)
        total.backward()
    assert copies == []


def test_step_applies_pending_augmentation(tiny_data, regressor):
    """A batch whose augmentation is left to the device (augment_on="device") gives the step
    the losses of the batch augmented in the loader."""
    from hoe_train.data.augment import AugmentConfig
    from hoe_train.data.datamodule import TrainingSamples, collate

    def batch(augment_on):
        ds = TrainingSamples(tiny_data, augment=AugmentConfig(p_geometric=1.0), seed=4,
                             augment_on=augment_on)
        return collate([ds[(i, 0, i)] for i in range(4)])

    m = _module(2, regressor).eval()
    with torch.no_grad():
        _, _, loader_total, loader_terms = m._shared(batch("loader"))
        _, _, device_total, device_terms = m._shared(batch("device"))
        _, _, plain_total, _ = m._shared(collate([TrainingSamples(tiny_data)[i]
                                                   for i in range(4)]))
    torch.testing.assert_close(device_total, loader_total, rtol=2e-3, atol=1e-4)
    for k in loader_terms:
        torch.testing.assert_close(device_terms[k], loader_terms[k], rtol=5e-3, atol=1e-4)
    assert not torch.isclose(plain_total, loader_total, rtol=1e-2)  # augmentation took effect
