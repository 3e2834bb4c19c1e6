"""The learning-rate schedule: warm-up, cosine decay, and the decay's end under max_time."""

from __future__ import annotations

import math
import types
from datetime import timedelta

import pytest
import torch
from lightning.pytorch.callbacks import Timer

from hoe_train.losses.objective import LossWeights
from hoe_train.models.joint_regressor import JointRegressor
from hoe_train.models.network import NetConfig
from hoe_train.training import module as module_mod
from hoe_train.training.module import HOEModule, OptimConfig, lr_factor


def test_warm_up_then_cosine_to_the_final_ratio():
    assert lr_factor(0, 1000, 100, 0.05) == pytest.approx(0.01)
    assert lr_factor(99, 1000, 100, 0.05) == pytest.approx(1.0)
    assert lr_factor(100, 1000, 100, 0.05) == pytest.approx(1.0)
    assert lr_factor(550, 1000, 100, 0.05) == pytest.approx(0.05 + 0.95 * 0.5)
    assert lr_factor(1000, 1000, 100, 0.05) == pytest.approx(0.05)
    assert lr_factor(5000, 1000, 100, 0.05) == pytest.approx(0.05)  # clipped past the end


def test_the_time_spent_ends_the_decay_when_it_comes_first():
    # max_epochs=1000 under max_time: the step count alone would keep the rate at its peak
    steps_only = lr_factor(2400, 256_000, 100, 0.05)
    assert steps_only > 0.99
    assert lr_factor(2400, 256_000, 100, 0.05, time_fraction=0.5) == pytest.approx(
        0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lr_factor(2400, 256_000, 100, 0.05, time_fraction=1.0) == pytest.approx(0.05)
    # and the steps win when they are further along than the clock
    assert lr_factor(900, 1000, 100, 0.05, time_fraction=0.1) == pytest.approx(
        lr_factor(900, 1000, 100, 0.05))


def _clock(monkeypatch, t):
    monkeypatch.setattr("lightning.pytorch.callbacks.timer.time.monotonic", lambda: t[0])


def test_time_fraction_follows_lightnings_timer_and_its_resume(monkeypatch):
    t = [1000.0]
    _clock(monkeypatch, t)
    timer = Timer(duration=timedelta(seconds=100))
    trainer = types.SimpleNamespace(callbacks=[timer])
    timer.on_train_start(trainer, None)
    t[0] += 25
    assert module_mod._time_fraction(trainer) == pytest.approx(0.25)
    # a resumed run starts with the time its checkpoint had spent
    resumed = Timer(duration=timedelta(seconds=100))
    resumed.load_state_dict(timer.state_dict())
    resumed.on_train_start(trainer, None)
    t[0] += 10
    assert module_mod._time_fraction(types.SimpleNamespace(callbacks=[resumed])) == \
        pytest.approx(0.35)
    assert module_mod._time_fraction(types.SimpleNamespace(callbacks=[Timer()])) is None
    assert module_mod._time_fraction(types.SimpleNamespace(callbacks=[])) is None


def test_configure_optimizers_anneals_over_max_time(monkeypatch):
    t = [0.0]
    _clock(monkeypatch, t)
    timer = Timer(duration=timedelta(seconds=60))
    trainer = types.SimpleNamespace(callbacks=[timer], world_size=1, is_global_zero=True,
                                    estimated_stepping_batches=256_000)
    m = HOEModule(stage=1, net=NetConfig(), weights=LossWeights(), joint_regressor=JointRegressor(),
                  optim=OptimConfig(lr=1e-3, warmup_steps=10, final_ratio=0.05))
    monkeypatch.setattr(HOEModule, "trainer", property(lambda self: trainer))
    cfg = m.configure_optimizers()
    opt, sched = cfg["optimizer"], cfg["lr_scheduler"]["scheduler"]
    timer.on_train_start(trainer, None)
    for _ in range(20):  # past the warm-up, at time 0: the peak rate
        opt.step()
        sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3)
    t[0] = 60.0  # the time limit: the end of the decay, although 20 of 256,000 steps ran
    opt.step()
    sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-5)
    assert torch.isfinite(torch.tensor(opt.param_groups[0]["lr"]))
