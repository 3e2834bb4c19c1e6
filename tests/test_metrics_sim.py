"""Simulation displacement and the stability cost of an estimate (hoe_train.metrics.simulation)."""

import math

import numpy as np
import pytest

from hoe_train.metrics import (
    HASSON_STEPS,
    PAPER_STEPS,
    simulation_displacement,
    state_stability_cost,
    summarise,
)
from hoe_train.physics import MujocoBackend, PhysicsConfig
from hoe_train.physics.rollout import RolloutResult
from hoe_train.physics.validation_scenes import validation_scenes

CFG = PhysicsConfig()
G = CFG.gravity[1]  # [m/s^2], along +Y of the camera frame
DT = CFG.timestep


def discrete_fall(n: int) -> float:
    """Free-fall distance [m] after n steps of MuJoCo's semi-implicit Euler (velocity first):
    sum_k (k g dt) dt = g dt^2 n (n + 1) / 2, the continuous 0.5 g t^2 times (n + 1) / n."""
    return G * DT * DT * n * (n + 1) / 2


def independent_fall(n: int) -> float:
    """The same body alone in a bare MuJoCo model (no scene, mjcf or backend code)."""
    import mujoco

    xml = (f'<mujoco><option timestep="{DT!r}" gravity="0 {G!r} 0" '
           f'integrator="{CFG.integrator}"/><worldbody><body name="b"><freejoint/>'
           '<geom type="sphere" size="0.03" mass="0.1"/></body></worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=n)
    return float(np.linalg.norm(data.qpos[:3]))


@pytest.fixture(scope="module")
def scenes():
    s = validation_scenes()
    return {k: s[k].scene for k in ("open_hand", "palm_up")}


@pytest.fixture(scope="module")
def backend():
    b = MujocoBackend(threads=2)
    yield b
    b.close()


def test_dropped_object_falls_freely(scenes, backend):
    drop = scenes["open_hand"]
    for n in (10, PAPER_STEPS):
        d = simulation_displacement(drop, backend, steps=n)
        assert d.steps == n and not d.failed[0]
        assert d.contacts[0] == 0  # the opened hand never touches it
        expect = discrete_fall(n)
        assert d.displacement_mm[0] == pytest.approx(expect * 1e3, rel=1e-6)
        assert d.displacement_mm[0] == pytest.approx(independent_fall(n) * 1e3, rel=1e-6)
        # Within (n + 1) / n of the continuous free fall, and straight down (+Y).
        t = n * DT
        assert d.displacement_mm[0] / 1e3 == pytest.approx(0.5 * G * t * t, rel=1.01 / n)
        start = drop.obj.position + drop.obj.rotation @ drop.obj.com
        np.testing.assert_allclose(d.final_centre[0] - start, [0.0, expect, 0.0], atol=1e-9)
    assert d.displacement_cm[0] == pytest.approx(d.displacement_mm[0] / 10)
    assert d.displacement_mm[0] > 1000.0  # 1.24 m in 0.5 s


def test_held_object_barely_moves(scenes, backend):
    both = [scenes["palm_up"], scenes["open_hand"]]
    d = simulation_displacement(both, backend)  # the paper's T = 120
    assert d.steps == PAPER_STEPS and not d.failed.any()
    held, dropped = d.displacement_mm
    assert held < 10.0 and d.contacts[0] > 0
    assert dropped == pytest.approx(discrete_fall(PAPER_STEPS) * 1e3, rel=1e-6)
    short = simulation_displacement(both, backend, steps=HASSON_STEPS)
    assert short.displacement_mm[0] < 10.0
    assert short.displacement_mm[1] == pytest.approx(discrete_fall(HASSON_STEPS) * 1e3,
                                                     rel=1e-6)


class _FailingBackend:
    """Duck-typed backend whose second world fails (MuJoCo's real failures are hard to provoke)."""

    config = CFG

    def rollout(self, scenes, vartheta, translation, steps, *, scene_index, reset_distance,
                reset_angle):
        w = len(vartheta)
        pos = np.stack([scenes[i].obj.position for i in scene_index])[:, None]
        pos = np.repeat(pos, steps, 1) + np.array([0.0, 0.002, 0.0])
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (w, steps, 1))
        failed = np.arange(w) == 1
        pos[failed] = np.nan
        return RolloutResult(np.ones((w, steps), np.int64), np.zeros((w, steps, 3)),
                             np.zeros((w, steps, 3)), pos, quat, np.zeros((w, steps), bool),
                             np.zeros((w, 20)), failed, np.zeros((w, steps)))


def test_failed_rollouts_are_missing(scenes):
    s = scenes["palm_up"]
    d = simulation_displacement([s, s, s], _FailingBackend(), steps=3)
    np.testing.assert_allclose(d.displacement_mm[[0, 2]], 2.0)
    assert np.isnan(d.displacement_mm[1]) and d.failed.tolist() == [False, True, False]
    assert summarise(d.displacement_mm)[2:] == (2, 1)
    graspTTA = simulation_displacement([s, s], _FailingBackend(), steps=3, failure_value_m=0.1)
    assert graspTTA.displacement_mm[1] == pytest.approx(100.0)


def test_stability_cost_of_estimates(scenes, backend):
    c = state_stability_cost([scenes["open_hand"], scenes["palm_up"]], backend)
    assert c.total.shape == (2,)
    # Never touched: the resultant force is the weight (term exactly 1), no contact torque,
    # exp(-0) contacts; the estimate itself pays no hand terms.
    assert c.force[0] == pytest.approx(1.0, abs=1e-12)
    assert c.torque[0] == 0.0 and c.contacts[0] == 1.0
    assert c.hand_pose[0] == 0.0 and c.hand_translation[0] == 0.0
    expect = c.object_translation[0] + c.object_rotation[0] + 2.0
    assert c.total[0] == pytest.approx(expect)
    assert c.total[1] < 0.5 * c.total[0] and math.isfinite(c.total[1])
    assert c.contacts[1] < 0.01  # several contact points throughout


def test_bad_arguments(scenes, backend):
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        simulation_displacement(scenes["palm_up"], backend, steps=0)
    with pytest.raises(ValueError, match="non-empty sequence of Scene"):
        simulation_displacement([], backend)
    with pytest.raises(ValueError, match="failure_value_m"):
        simulation_displacement(scenes["palm_up"], backend, failure_value_m=-1.0)
    with pytest.raises(ValueError, match="CostConfig"):
        state_stability_cost(scenes["palm_up"], backend, config={"force": False})
