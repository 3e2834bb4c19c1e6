"""The physics scene, the MuJoCo C backend, the stability cost and the sampler (paper Sec. 3.2)."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from hoe_train.geometry.sphere import sphere_directions
from hoe_train.hand.dof import vartheta_to_theta
from hoe_train.hand.model import HandModel
from hoe_train.hand.tree import hand_tree
from hoe_train.physics.backend import Backend
from hoe_train.physics.backend_mujoco import MujocoBackend
from hoe_train.physics.config import PhysicsConfig
from hoe_train.physics.link_meshes import hand_keypoints
from hoe_train.physics.rollout import RolloutResult
from hoe_train.physics.scene import (
    Scene,
    clamp_pose,
    object_from_ellipsoid,
    object_from_mesh,
    scene_from_state,
)
from hoe_train.physics.validation_scenes import (
    MAX_START_DEPTH,
    start_depths,
    validation_scenes,
    verdict,
)
from hoe_train.refine.config import CostConfig, SamplerConfig
from hoe_train.refine.cost import stability_cost
from hoe_train.refine.sampler import refine

G = 9.81


@pytest.fixture(scope="module")
def scenes():
    return validation_scenes()


@pytest.fixture(scope="module")
def backend():
    b = MujocoBackend(threads=2)
    yield b
    b.close()


@pytest.fixture(scope="module")
def validation_runs(scenes, backend):
    return {k: backend.rollout([c.scene], c.scene.vartheta[None], np.zeros((1, 3)), 120)
            for k, c in scenes.items()}


@pytest.mark.parametrize("name", ["palm_up", "sideways", "palm_down", "open_hand", "pinch",
                                  "disk_on_palm"])
def test_validation_verdicts(scenes, validation_runs, name):
    c, r = scenes[name], validation_runs[name]
    assert not r.failed[0]
    assert verdict(r, c.scene)[0] == c.held
    if c.held:
        # The hand carries the weight: its force balances -m g within 5 % over the last
        # 20 steps, and the torque about the centre of mass is small against m g L.
        mg = c.scene.obj.mass * G
        f = r.force[0, -20:].mean(0)
        assert np.linalg.norm(f - np.array([0.0, -mg, 0.0])) < 0.05 * mg, f
        assert np.abs(r.torque[0, -20:].mean(0)).max() < 0.05 * mg * c.scene.obj.half_extent
    else:
        assert r.reset[0].sum() >= 2  # dropped, put back, dropped again
        assert (r.contacts[0] == 0).mean() > 0.5


def test_validation_scenes_start_outside_the_object(scenes):
    """No hand link starts deeper than MAX_START_DEPTH in the object (MuJoCo's contact
    distances), so a held verdict is not the solver pushing interpenetrating solids apart."""
    for name, c in scenes.items():
        assert start_depths(c.scene).max() <= MAX_START_DEPTH, name


def test_held_verdicts_carry_the_load(scenes, backend, validation_runs):
    """Each held object falls without its hand (the hand 30 cm away) and is held with it; the
    disk rests on the palm itself."""
    from hoe_train.physics.rollout import contact_points

    for name, c in scenes.items():
        if not c.held:
            continue
        away = backend.rollout([c.scene], c.scene.vartheta[None], np.array([[0.0, 0.0, 0.3]]),
                               120)
        assert not verdict(away, c.scene)[0] and away.reset[0].any(), name
        assert (away.contacts[0] == 0).all(), name
        assert verdict(validation_runs[name], c.scene)[0], name
    disk = scenes["disk_on_palm"].scene
    links = {k["link"] for k in contact_points(backend, disk, disk.vartheta,
                                               disk.translation, 120)}
    assert "palm" in links, links


def test_momentum_balance(scenes, validation_runs):
    """m (p[t] - 2 p[t-1] + p[t-2]) / dt^2 = f_hand(t) + m g for the free object (a cube, its
    centre of mass at its frame origin), step by step while nothing resets."""
    c, r = scenes["palm_up"], validation_runs["palm_up"]
    assert np.linalg.norm(c.scene.obj.com) < 1e-9
    m, dt = c.scene.obj.mass, PhysicsConfig().timestep
    p = r.obj_pos[0]
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    rhs = (r.force[0, 2:] + m * np.array([0.0, G, 0.0])) / m
    np.testing.assert_allclose(acc, rhs, atol=2e-3 * G)


def test_gravity_and_contacts_are_what_drops(scenes, backend):
    """Zero gravity: the open hand no longer drops the cube."""
    c = scenes["open_hand"]
    zero_g = MujocoBackend(PhysicsConfig(gravity=(0.0, 0.0, 0.0)), threads=1)
    r = zero_g.rollout([c.scene], c.scene.vartheta[None], np.zeros((1, 3)), 120)
    assert not r.reset.any()
    assert np.linalg.norm(r.obj_pos[0, -1] - c.scene.obj.position) < 1e-3


def test_reset_rule_is_exact(scenes, backend):
    """Every reset happens on the first step where the object has strayed 0.1 m, after which
    it restarts at rest from its start pose: the drop between resets is the same free fall."""
    c = scenes["open_hand"]
    r = backend.rollout([c.scene], c.scene.vartheta[None], np.zeros((1, 3)), 120)
    steps = np.flatnonzero(r.reset[0])
    d = np.linalg.norm(r.obj_pos[0] - c.scene.obj.position, axis=-1)
    assert (d[steps] > 0.1).all()
    starts = np.concatenate(([0], steps[:-1] + 1))
    for a, b in zip(starts, steps, strict=True):
        assert (d[a:b] <= 0.1).all()
    assert len(set(np.diff(steps))) == 1  # identical falls: the restart state is exact


def test_batched_scenes_match_single(scenes, backend):
    """Several scenes in one batch give each scene's own results."""
    names = ["palm_up", "open_hand", "pinch"]
    sc = [scenes[k].scene for k in names]
    v = np.stack([s.vartheta for s in sc])
    r = backend.rollout(sc, v, np.zeros((3, 3)), 60, scene_index=np.arange(3))
    for i, s in enumerate(sc):
        one = backend.rollout([s], s.vartheta[None], np.zeros((1, 3)), 60)
        np.testing.assert_allclose(r.obj_pos[i], one.obj_pos[0], atol=1e-9)
        np.testing.assert_array_equal(r.reset[i], one.reset[0])


def test_models_are_cached_by_their_mjcf(scenes):
    """A copy of a scene (the stability cost's clipped one, evaluation's rebuilt one) reuses
    its original's compiled model, and its rollout is the original's, bit for bit; the cache
    keeps the most recent cache_size models."""
    s = scenes["palm_up"].scene
    b = MujocoBackend(threads=1, cache_size=2)
    a = b.rollout([s], s.vartheta[None], np.zeros((1, 3)), 30)
    copy = dataclasses.replace(s, name="copy")  # same values: same MJCF but the name
    c = b.rollout([copy], s.vartheta[None], np.zeros((1, 3)), 30)
    assert b.model(copy) is not b.model(s)  # the model name differs, so the text does
    clipped = dataclasses.replace(s, vartheta=clamp_pose(s.vartheta[None], s.dof)[0])
    d = b.rollout([clipped], s.vartheta[None], np.zeros((1, 3)), 30)
    assert b.model(clipped) is b.model(s)  # within the limits already: the same text
    for x, y in zip(a, d, strict=True):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.obj_pos, c.obj_pos)
    for k in ("pinch", "open_hand"):
        b.model(scenes[k].scene)
    assert len(b._models) == 2 and len(b._digests) <= 2
    with pytest.raises(ValueError, match="cache_size"):
        MujocoBackend(cache_size=0)


def test_exploded_rollout_is_failed(scenes):
    c = scenes["palm_up"]
    wild = MujocoBackend(PhysicsConfig(kp=1e6, kv=1e-6, armature=1e-8), threads=1)
    r = wild.rollout([c.scene], c.scene.vartheta[None], np.zeros((1, 3)), 20)
    assert r.failed[0]
    cost = stability_cost(r, c.scene, c.scene.vartheta[None], np.zeros((1, 3)))
    assert cost.total[0] == np.inf


def _rollout(n, t, *, contacts=0, force=None, pos=None, depth=None):
    f = np.zeros((n, t, 3)) if force is None else force
    p = np.zeros((n, t, 3)) if pos is None else pos
    q = np.tile([1.0, 0, 0, 0], (n, t, 1))
    d = np.zeros((n, t)) if depth is None else depth
    return RolloutResult(np.full((n, t), contacts), f, np.zeros((n, t, 3)), p, q,
                         np.zeros((n, t), bool), np.zeros((n, 20)), np.zeros(n, bool), d)


def test_cost_terms_by_hand(scenes):
    """Eq. 6 as published (form "paper") on constructed rollouts: held still -> C_R = e^-m
    only; no contact -> force 1; the terms in metres and radians."""
    paper = CostConfig(form="paper")
    s = scenes["palm_up"].scene
    s = dataclasses.replace(s, obj=dataclasses.replace(s.obj, position=np.zeros(3),
                                                       rotation=np.eye(3)))
    mg = s.obj.mass * G
    held = _rollout(1, 10, contacts=3, force=np.tile([0.0, -mg, 0.0], (1, 10, 1)))
    c = stability_cost(held, s, s.vartheta[None], np.zeros((1, 3)), config=paper)
    assert c.force[0] == pytest.approx(0.0, abs=1e-12)
    assert c.contacts[0] == pytest.approx(math.exp(-3))
    assert c.total[0] == pytest.approx(math.exp(-3))
    free = _rollout(1, 10, pos=np.tile([0.0, 0.03, 0.04], (1, 10, 1)))
    v = s.vartheta[None] + 0.23
    c = stability_cost(free, s, v, np.array([[0.0, 0.0, 0.02]]), config=paper)
    assert c.force[0] == pytest.approx(1.0)
    assert c.contacts[0] == pytest.approx(1.0)
    assert c.object_translation[0] == pytest.approx(0.05)
    assert c.hand_pose[0] == pytest.approx(0.23)
    assert c.hand_translation[0] == pytest.approx(0.02)
    assert c.total[0] == pytest.approx(2.0 + 0.05 + 0.23 + 0.02)
    no_force = CostConfig(form="paper", force=False, contacts=False)
    assert stability_cost(free, s, v, np.array([[0.0, 0.0, 0.02]]),
                          config=no_force).total[0] == pytest.approx(0.3)
    for form in ("paper", "held"):  # "Opt. with Disp.": the final distance [m] either way
        disp = CostConfig(objective="displacement", form=form)
        assert stability_cost(free, s, v, np.zeros((1, 3)),
                              config=disp).total[0] == pytest.approx(0.05)


def test_held_cost_terms_by_hand(scenes):
    """The default form "held": object terms are the largest excursion over tolerances, so a
    rollout that strayed and was reset pays for it; hand terms are the keypoints' mean squared
    displacement over hand_scale^2; C_R is the paper's."""
    cfg = CostConfig()
    assert cfg.form == "held"
    s = scenes["palm_up"].scene
    s = dataclasses.replace(s, obj=dataclasses.replace(s.obj, position=np.zeros(3),
                                                       rotation=np.eye(3)))
    mg = s.obj.mass * G
    # Pushed out hard for one step (10 m g up), then held still: (10 m g)^2 / (m g)^2 / 10.
    force = np.tile([0.0, -mg, 0.0], (1, 10, 1))
    force[0, 0, 1] = -11 * mg
    held = _rollout(1, 10, contacts=3, force=force)
    c = stability_cost(held, s, s.vartheta[None], np.zeros((1, 3)), config=cfg)
    assert c.force[0] == pytest.approx(10.0)
    assert c.object_translation[0] == 0 and c.hand_pose[0] == 0 and c.hand_translation[0] == 0
    # Strayed 12 cm at step 4, was reset (back at the start), ended at the start: the paper's
    # final-pose term is 0, the held form's 0.12 / 0.02 = 6.
    pos = np.zeros((1, 10, 3))
    pos[0, 4] = [0.0, 0.12, 0.0]
    reset = np.zeros((1, 10), bool)
    reset[0, 4] = True
    strayed = _rollout(1, 10, pos=pos)._replace(reset=reset)
    assert stability_cost(strayed, s, s.vartheta[None], np.zeros((1, 3)),
                          config=CostConfig(form="paper")).object_translation[0] == 0
    c = stability_cost(strayed, s, s.vartheta[None], np.zeros((1, 3)), config=cfg)
    assert c.object_translation[0] == pytest.approx(0.12 / cfg.displacement_scale)
    assert c.total[0] > c.force[0] + c.contacts[0] + 5
    # The root hand_scale off: every keypoint shifts that far, so the translation term is 1.
    c = stability_cost(held, s, s.vartheta[None], np.array([[0.0, cfg.hand_scale, 0.0]]),
                       config=cfg)
    assert c.hand_translation[0] == pytest.approx(1.0) and c.hand_pose[0] == 0
    # A pose change: the keypoints' own mean squared displacement over hand_scale^2.
    v = s.vartheta[None] + 0.1
    keys = hand_keypoints(s.tree, v[0], s.translation)
    ref = hand_keypoints(s.tree, s.vartheta, s.translation)
    want = np.square(keys - ref).sum(-1).mean() / cfg.hand_scale**2
    c = stability_cost(held, s, v, np.zeros((1, 3)), config=cfg)
    assert c.hand_pose[0] == pytest.approx(want, rel=1e-12) and want > 1


def test_penetration_term_by_hand(scenes):
    """The held form's C_P: (the sampled state's deepest interpenetration / penetration_scale)^2,
    step 0's only, in the total unless switched off; the paper's form reports the depth [m]
    and never adds it (Eq. 6 has no such term)."""
    s = scenes["palm_up"].scene
    mg = s.obj.mass * G
    depth = np.zeros((2, 10))
    depth[0, 0] = 0.003  # 3 mm deep at the start
    depth[1, 1:] = 0.01  # shallow at the start, deep later: not the state's own penetration
    r = _rollout(2, 10, contacts=3, force=np.tile([0.0, -mg, 0.0], (2, 10, 1)), depth=depth)
    v, t = np.tile(s.vartheta, (2, 1)), np.zeros((2, 3))
    cfg = CostConfig()
    c = stability_cost(r, s, v, t, config=cfg)
    assert c.penetration[0] == pytest.approx((0.003 / cfg.penetration_scale) ** 2, rel=1e-12)
    assert c.penetration[1] == 0
    rest = c.total - c.penetration
    assert c.total[0] > rest[0] and c.total[1] == rest[1]
    off = stability_cost(r, s, v, t, config=CostConfig(penetration=False))
    np.testing.assert_array_equal(off.total, rest)
    np.testing.assert_array_equal(off.penetration, c.penetration)  # reported, not added
    paper = stability_cost(r, s, v, t, config=CostConfig(form="paper"))
    assert paper.penetration.tolist() == [0.003, 0.0]
    assert paper.total[0] == pytest.approx(paper.total[1], rel=1e-12)  # identical but depth
    # A scale of its own: half the scale, four times the term.
    half = CostConfig(penetration_scale=cfg.penetration_scale / 2)
    assert stability_cost(r, s, v, t, config=half).penetration[0] == pytest.approx(
        4 * c.penetration[0], rel=1e-12)


def _small(k=4, n=32, **kw):
    return SamplerConfig(iterations=k, samples=n, steps=60, **kw)


def test_sampler_lowers_cost_from_perturbed_start(scenes, backend):
    s = scenes["palm_up"].scene
    v = s.vartheta.copy()
    v[3:] -= 0.3  # fingers opened: the grasp loosens
    start = dataclasses.replace(s, vartheta=v)
    (res,) = refine([start], backend, _small(k=4, n=48))
    assert np.isfinite(res.initial_cost)
    assert res.cost < 0.5 * res.initial_cost
    assert res.history.shape == (4, 3)
    assert np.all(np.diff(np.minimum.accumulate(res.history[:, 0])) <= 0)


def test_sampler_is_deterministic(scenes, backend):
    s = scenes["pinch"].scene
    a = refine([s], backend, _small(k=2, n=16, seed=7))[0]
    b = refine([s], backend, _small(k=2, n=16, seed=7))[0]
    np.testing.assert_array_equal(a.vartheta, b.vartheta)
    assert a.cost == b.cost


class _HeldAbove(Backend):
    """A stand-in engine: a rollout holds the object (still touched, unmoved, never reset)
    exactly when its first hinge is above the estimate's, else the object falls 5 cm."""

    name = "held_above"
    threaded = True
    device = "cpu"

    def __init__(self, scene):
        self.config, self.scene = PhysicsConfig(), scene

    @property
    def deterministic(self):
        return True

    def rollout(self, scenes, vartheta, translation, steps, *, scene_index=None,
                reset_distance=0.1, reset_angle=0.3 * math.pi):
        w = len(vartheta)
        holds = vartheta[:, 3] > self.scene.vartheta[3]
        pos = np.broadcast_to(self.scene.obj.position, (w, steps, 3)).copy()
        pos[~holds, -1] += np.array([0.0, 0.05, 0.0])
        zeros = np.zeros((w, steps, 3))
        return RolloutResult(np.where(holds, 3, 0)[:, None].repeat(steps, 1), zeros, zeros, pos,
                             np.tile([1.0, 0.0, 0.0, 0.0], (w, steps, 1)),
                             np.zeros((w, steps), bool), vartheta[:, 3:], np.zeros(w, bool),
                             np.zeros((w, steps)))


def test_selection_prefers_held_samples(scenes, monkeypatch):
    """Where the paper's cost favours samples that let the object go (here: the lower the first
    hinge, the lower the cost), the result is the cheapest sample that held it."""
    import hoe_train.refine.sampler as sampler

    s = scenes["palm_up"].scene
    real = sampler.stability_cost

    def first_hinge_cost(result, scenes_, v, t, **kw):
        c = real(result, scenes_, v, t, **kw)
        return c._replace(total=v[:, 3] - s.vartheta[3] + 1.0)

    monkeypatch.setattr(sampler, "stability_cost", first_hinge_cost)
    (res,) = sampler.refine([s], _HeldAbove(s), _small(k=2, n=32))
    assert res.held and not res.initial_held and not res.failure
    assert res.vartheta[3] > s.vartheta[3] and res.cost > res.initial_cost
    assert res.contacts == 3 and res.best_iteration in (0, 1) and res.hand_displacement > 0


def test_every_iteration_tries_the_refitted_mean(scenes, monkeypatch):
    """Sample 0 of iteration 0 is the estimate, of every later iteration the Gaussian's refitted
    mean (the weights of the module docstring, on the iteration before), clipped to the joint
    limits; the other samples are the per-scene streams' draws as before."""
    import hoe_train.refine.sampler as sampler
    from hoe_train.physics.scene import clamp_pose

    s = scenes["palm_up"].scene
    real = sampler.stability_cost
    seen = []

    def recorded(result, scenes_, v, t, **kw):
        seen.append((v.copy(), t.copy()))
        return real(result, scenes_, v, t, **kw)

    monkeypatch.setattr(sampler, "stability_cost", recorded)
    cfg = _small(k=3, n=16)
    sampler.refine([s], _HeldAbove(s), cfg, CostConfig(penetration=False))
    est = clamp_pose(s.vartheta[None], cfg.dof)[0]
    np.testing.assert_array_equal(seen[0][0][0], est)
    np.testing.assert_array_equal(seen[0][1][0], s.translation)
    for k in (1, 2):
        v, t = seen[k - 1]
        c = real(_HeldAbove(s).rollout([s], v, t, cfg.steps), [s], v, t,
                 gravity=PhysicsConfig().gravity, config=CostConfig(penetration=False)).total
        w = np.exp(-(c - c.min()) / (cfg.temperature * (np.median(c) - c.min())))
        w /= w.sum()
        mean_v, mean_t = w @ v, w @ t
        np.testing.assert_allclose(seen[k][0][0], clamp_pose(mean_v[None], cfg.dof)[0],
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(seen[k][1][0], mean_t, rtol=0, atol=1e-15)
        assert not np.allclose(seen[k][0][0], seen[k][0][1])  # the rest are draws


def test_a_result_that_holds_nothing_says_so(scenes, backend):
    """The cube 8 cm from the hand: no sample can hold it; the result is marked, with why."""
    s = scenes["palm_up"].scene
    far = dataclasses.replace(s, obj=dataclasses.replace(
        s.obj, position=s.obj.position + np.array([0.0, 0.0, 0.08])), name="far")
    (res,) = refine([far], backend, SamplerConfig(iterations=1, samples=8, steps=60))
    assert not res.held and not res.initial_held and res.contacts == 0
    assert res.failure.startswith("no sample held the object (best: the object was reset")
    assert "no hand contact at the end" in res.failure


def test_convergence_stop(scenes, backend):
    """Off by default; on, a run that stops after iteration k equals a run of k iterations."""
    s = scenes["pinch"].scene
    full = refine([s], backend, _small(k=3, n=16, seed=7))[0]
    assert full.iterations == 3
    # Patience 1 with a 99 % tolerance: anything short of halving the cost 100 times over is
    # no progress, so the run ends after its second iteration.
    early = refine([s], backend, _small(k=3, n=16, seed=7, stop_patience=1,
                                        stop_tolerance=0.99))[0]
    two = refine([s], backend, _small(k=2, n=16, seed=7))[0]
    assert early.iterations == 2 and np.isinf(early.history[2]).all()
    np.testing.assert_array_equal(early.vartheta, two.vartheta)
    assert early.cost == two.cost
    with pytest.raises(ValueError, match="stop_patience must be None or a positive integer"):
        SamplerConfig(stop_patience=0)


def _penetration(scene: Scene, vartheta: np.ndarray, translation=(0.0, 0.0, 0.0)) -> float:
    """Deepest hand-surface point inside the (ellipsoid) object [m], approximately."""
    from hoe_train.data.grasps import max_penetration_depth

    theta = vartheta_to_theta(torch.as_tensor(vartheta)[None], scene.dof)
    beta = torch.as_tensor(np.log(np.stack([lk.radii for lk in scene.tree.links])
                                  / HandModel().template.radii))[None]
    t = torch.as_tensor(translation, dtype=torch.float64)[None]
    st = HandModel().double()(beta, theta, translation=t)
    d = sphere_directions(200, dtype=torch.float64)
    pts = st.centres[0, 1:, None] + torch.einsum("kij,kpj->kpi", st.rotations[0, 1:],
                                                 st.radii[0, 1:, None] * d)
    o = scene.obj
    return float(max_penetration_depth(pts.reshape(1, -1, 3), torch.as_tensor(o.position)[None],
                                       torch.as_tensor(o.radii)[None],
                                       torch.as_tensor(o.rotation)[None])[0])


def test_sampler_moves_hand_out_of_object(scenes, backend):
    """An ellipsoid object pushed 16 mm into the palm: the refined hand leaves it, and still
    holds it (the estimate holds too, pushing the object out: a sample must beat it among the
    held ones, which takes more than 4 x 48 samples)."""
    s = scenes["palm_up"].scene
    p = s.obj.position - 0.016 * s.obj.position / np.linalg.norm(s.obj.position)
    obj = object_from_ellipsoid(s.obj.radii, s.obj.rotation, p, mass=s.obj.mass)
    deep = Scene(s.tree, s.vartheta, np.zeros(3), obj, "deep")
    before = _penetration(deep, deep.vartheta)
    (res,) = refine([deep], backend, _small(k=8, n=96))
    after = _penetration(deep, res.vartheta, res.translation)
    assert before > 0.006
    assert after < 0.6 * before
    assert res.held and res.initial_held and res.cost < res.initial_cost and not res.failure


class _FailingBackend(MujocoBackend):
    """Marks every rollout whose first hinge exceeds the estimate's as failed."""

    def __init__(self, threshold):
        super().__init__(threads=1)
        self.threshold = threshold

    def rollout(self, scenes, vartheta, translation, steps, **kw):
        r = super().rollout(scenes, vartheta, translation, steps, **kw)
        bad = np.asarray(vartheta)[:, 3] > self.threshold
        return r._replace(failed=r.failed | bad)


def test_failed_rollouts_are_never_chosen(scenes):
    s = scenes["palm_up"].scene
    be = _FailingBackend(s.vartheta[3])
    res = refine([s], be, _small(k=3, n=24))[0]
    assert res.failed > 0
    assert res.vartheta[3] <= s.vartheta[3]
    assert np.isfinite(res.cost)


def test_scene_from_state_places_the_object():
    gen = torch.Generator().manual_seed(0)
    beta = 0.05 * torch.randn(16, 3, generator=gen, dtype=torch.float64)
    theta = torch.zeros(16, 3, dtype=torch.float64)
    phi = torch.tensor([0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, -0.03], dtype=torch.float64)
    sc = scene_from_state(beta, theta, phi)
    st = HandModel().double()(beta[None], theta[None], phi[None])
    np.testing.assert_allclose(sc.obj.position, st.centres[0, 0].numpy())
    np.testing.assert_allclose(sc.obj.radii, st.radii[0, 0].numpy())
    assert sc.obj.mass == pytest.approx(500.0 * 4 / 3 * math.pi * np.prod(sc.obj.radii))


def test_bad_input_is_named():
    import trimesh

    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]],
                           faces=[[0, 1, 2], [1, 3, 2]])
    with pytest.raises(ValueError, match="no volume"):
        object_from_mesh(flat, np.eye(3), np.zeros(3), name="plate")
    with pytest.raises(ValueError, match=r"radius 0 m along axis 1 is outside \[0.5 mm, 1 m\]"):
        object_from_ellipsoid([0.02, 0.0, 0.02], np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        object_from_ellipsoid([0.02, 0.02, 0.02], np.eye(3), [0.0, np.nan, 0.0])
    box = trimesh.creation.box((0.03, 0.03, 0.03))
    obj = object_from_mesh(box, np.eye(3), np.zeros(3))
    v = np.zeros(23)
    v[5] = np.nan
    with pytest.raises(ValueError, match="vartheta contains NaN"):
        Scene(hand_tree(None), v, np.zeros(3), obj)
    with pytest.raises(ValueError, match="theta"):
        scene_from_state(np.zeros((16, 3)), np.full((16, 3), np.nan), np.zeros(9))
    with pytest.raises(ValueError, match="mass"):
        object_from_mesh(box, np.eye(3), np.zeros(3), mass=-1.0)
    with pytest.raises(ValueError, match="solref"):
        PhysicsConfig(solref=(0.001, 1.0))


def test_a_scene_rolls_out_the_same_whatever_scenes_share_its_batch(tmp_path):
    """Each scene is stepped with MjData of its own model: on this synthetic pair, scene 3
    stepped with scene 1's data went NaN at the first step (inertia "too close to singular")."""
    from hoe_train.data.default import ensure_synthetic
    from hoe_train.physics.backend_mujoco import MujocoBackend
    from hoe_train.physics.config import PhysicsConfig
    from hoe_train.refine.io import load_scenes

    root = ensure_synthetic(tmp_path, 4, 0, hand_only=0.0, object_only=0.0, progress=False)
    scenes, _ = load_scenes(root)
    backend = MujocoBackend(PhysicsConfig(), threads=2)

    def roll(batch):
        v = np.stack([s.vartheta for s in batch])
        t = np.stack([s.translation for s in batch])
        return backend.rollout(batch, v, t, 60, scene_index=np.arange(len(batch)))

    alone = roll([scenes[3]])
    for batch in ([scenes[1], scenes[3]], [scenes[0], scenes[2], scenes[3]]):
        mixed = roll(batch)
        assert not mixed.failed.any()
        np.testing.assert_array_equal(mixed.obj_pos[-1], alone.obj_pos[0])
        np.testing.assert_array_equal(mixed.force[-1], alone.force[0])


# A beta far outside the model's range on link 5 (middle2) axis 0 (template radius 14 mm):
# exp(-1000) underflows to a zero radius (MuJoCo: "size 0 must be positive"), exp(-20) is 29 pm
# (MuJoCo: "mass and inertia ... larger than mjMINVAL"), exp(40) is 3e15 m (simulated as is).
@pytest.mark.parametrize("value, radius", [(-1000.0, "0"), (-20.0, "2.89e-11"),
                                           (40.0, "3.3e\\+15")])
def test_hand_radius_outside_bounds_names_link_and_beta(value, radius):
    beta = np.zeros((16, 3))
    beta[5, 0] = value
    with pytest.raises(ValueError, match=rf"scene 'abc': hand link 5 \(middle2\) radius {radius} "
                                         r"m along axis 0 is outside \[1 mm, 0.2 m\]; "
                                         r"beta\[5, 0\] = "):
        scene_from_state(beta, np.zeros((16, 3)), np.zeros(9), name="abc")


def test_tiny_palm_is_blamed_on_the_hand_not_the_object():
    """The object ellipsoid of phi scales with the palm: a tiny palm made it "the ellipsoid
    has no volume"."""
    beta = np.zeros((16, 3))
    beta[0, 0] = -20.0
    with pytest.raises(ValueError, match=r"hand link 0 \(palm\) radius") as err:
        scene_from_state(beta, np.zeros((16, 3)), np.zeros(9))
    assert "object" not in str(err.value)
    with pytest.raises(ValueError, match=r"object 'x': radius 3.32e-14 m along axis 0 .*phi"):
        scene_from_state(np.zeros((16, 3)), np.zeros((16, 3)), [-28.0] + [0.0] * 8, name="x")


def test_a_scene_of_a_bad_tree_is_refused():
    """Scene itself checks the hand, for scenes built without scene_from_state."""
    beta = np.zeros((16, 3))
    beta[13, 2] = 3.0  # thumb1, 10.5 mm x e^3 = 0.21 m
    obj = object_from_ellipsoid([0.02] * 3, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"scene 'scene': hand link 13 \(thumb1\) radius 0.211 m"):
        Scene(hand_tree(beta), np.zeros(23), np.zeros(3), obj)


@pytest.mark.parametrize("kwargs, message", [
    (dict(radii=[0.02, 5.0, 0.02]), r"radius 5 m along axis 1 is outside \[0.5 mm, 1 m\]"),
    (dict(mass=87.1), r"mass 87.1 kg is outside \[1e-05, 50\] kg"),
    (dict(radii=[0.5, 0.5, 0.5]), r"mass 262 kg \(density 500 kg/m\^3 x volume 0.524 m\^3\)"),
    (dict(friction=0.0), r"friction must be a positive finite number, got 0.0"),
    (dict(friction=5.0), r"friction 5 is outside \[0.001, 2\]"),
    (dict(friction=float("inf")), r"friction must be a positive finite number, got inf"),
    (dict(mass=float("nan")), r"mass must be a positive finite number \[kg\], got nan"),
])
def test_object_outside_bounds_is_named(kwargs, message):
    radii = kwargs.pop("radii", [0.02] * 3)
    with pytest.raises(ValueError, match=r"object 'cup': " + message):
        object_from_ellipsoid(radii, np.eye(3), np.zeros(3), name="cup", **kwargs)


def test_mesh_object_outside_bounds_is_named_before_decomposing(monkeypatch):
    import trimesh

    import hoe_train.physics.decompose as decompose

    monkeypatch.setattr(decompose, "collision_parts", lambda *a, **k: pytest.fail("decomposed"))
    box = trimesh.creation.box((30.0, 30.0, 30.0))  # a 3 cm cube given in millimetres
    with pytest.raises(ValueError, match=r"object 'C1': bounding-box half-extent 15 m along "
                                         r"axis 0 is outside \[0.5 mm, 1 m\]"):
        object_from_mesh(box, np.eye(3), np.zeros(3), mass=0.0189, name="C1")
    box = trimesh.creation.box((0.03, 0.03, 0.03))
    with pytest.raises(ValueError, match=r"object 'C1': mass 1.89e\+04 kg is outside"):
        object_from_mesh(box, np.eye(3), np.zeros(3), mass=18.9e3, name="C1")  # grams
    with pytest.raises(ValueError, match=r"object 'C1': friction 2.5 is outside"):
        object_from_mesh(box, np.eye(3), np.zeros(3), mass=0.0189, friction=2.5, name="C1")


def test_overflowing_angles_and_a_distant_object_are_named():
    """theta = 1e200 was "vartheta contains NaN" (a name the caller never gave), a huge phi
    rotation "rotation contains NaN", and an object 50 m away (millimetres?) was simulated."""
    theta = np.zeros((16, 3))
    theta[3, 1] = 1e200
    with pytest.raises(ValueError, match=r"scene 'scene': theta \(max \|theta\| 1e\+200 rad\) "
                                         r"gives a non-finite pose"):
        scene_from_state(np.zeros((16, 3)), theta, np.zeros(9))
    phi = np.zeros(9)
    phi[4] = 1e200
    with pytest.raises(ValueError, match=r"scene 'scene': phi .* gives a non-finite object pose"):
        scene_from_state(np.zeros((16, 3)), np.zeros((16, 3)), phi)
    phi = np.zeros(9)
    phi[7] = 50.0
    with pytest.raises(ValueError, match=r"object 'scene': position \[0.0, 50.0, -0.03\] is 50 m "
                                         r"from the palm centre, beyond 2 m"):
        scene_from_state(np.zeros((16, 3)), np.zeros((16, 3)), phi)
