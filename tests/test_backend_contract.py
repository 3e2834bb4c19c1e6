"""One contract suite over every registered physics backend (``physics/backend.py``): what
``rollout`` takes and returns, the errors it raises, its device and its determinism claim, and
the registry itself. mujoco-warp runs on Warp's CPU device here (CUDA: ``-m cuda`` tests of
test_physics_warp.py)."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from hoe_train.physics.backend import (
    AUTO,
    Backend,
    CapacityError,
    backend_class,
    backend_names,
    make_backend,
    register_backend,
    resolve_backend,
)
from hoe_train.physics.config import PhysicsConfig
from hoe_train.physics.scene import Scene
from hoe_train.physics.validation_scenes import validation_scenes

STEPS = 12
NAMES = backend_names()


@pytest.fixture(scope="module")
def scenes():
    """The palm-up grasp of the cube C1 (a mesh object, held), and the same hand with the cube
    8 cm below the palm, out of reach: it falls freely from rest."""
    held = dataclasses.replace(validation_scenes()["palm_up"].scene, name="held")
    obj = held.obj
    away = Scene(held.tree, held.vartheta, np.zeros(3),
                 dataclasses.replace(obj, position=obj.position + np.array([0.0, 0.08, 0.08])),
                 name="away")
    return [held, away]


def _make(name):
    cls = backend_class(name)
    return make_backend(name, PhysicsConfig(), device="cpu" if cls.uses_devices else None,
                        threads=1 if cls.threaded else None)


@pytest.fixture(scope="module", params=NAMES)
def backend(request):
    b = _make(request.param)
    yield b
    b.close()


def _batch(scenes):
    held = scenes[0]
    v = np.tile(held.vartheta, (4, 1))
    v[1, 3:] += 0.02
    return v, np.zeros((4, 3)), np.array([0, 0, 1, 0])


@pytest.fixture(scope="module")
def reference(scenes):
    b = _make("mujoco")
    v, t, idx = _batch(scenes)
    return b.rollout(scenes, v, t, STEPS, scene_index=idx)


def test_registry_names_every_backend_without_importing_it():
    assert {"mujoco", "warp", "pybullet"} <= set(NAMES)
    fields = {f.name for f in dataclasses.fields(PhysicsConfig)}
    for name in NAMES:
        cls = backend_class(name)
        assert issubclass(cls, Backend) and cls.name == name
        assert not (cls.threaded and cls.uses_devices)  # at most one kind of placement
        assert set(cls.ignored_settings) <= fields, name
    with pytest.raises(ValueError, match=r"unknown physics backend 'bullet'; registered: "
                                         r"mujoco, warp, pybullet"):
        backend_class("bullet")
    with pytest.raises(ValueError, match="already registered"):
        register_backend("mujoco", backend_class("mujoco"))
    with pytest.raises(ValueError, match="Backend subclass"):
        register_backend("mine", object)
    with pytest.raises(ValueError, match="identifier other than 'auto'"):
        register_backend(AUTO, backend_class("mujoco"))


def test_auto_and_placement_options():
    assert resolve_backend(AUTO, "cpu") == ("mujoco", None)
    assert resolve_backend(AUTO, "cuda:1") == ("warp", "cuda:1")
    assert resolve_backend("warp", None) == ("warp", None)
    with pytest.raises(ValueError, match="threads=2: the 'warp' backend runs on a device"):
        make_backend("warp", threads=2)
    with pytest.raises(ValueError, match="device='cuda': the 'mujoco' backend runs on CPU"):
        make_backend("mujoco", device="cuda")
    # A backend on one CPU thread takes neither threads nor a device other than the CPU.
    with pytest.raises(ValueError, match="threads=2: the 'pybullet' backend runs on one CPU "
                                         "thread"):
        make_backend("pybullet", threads=2)
    with pytest.raises(ValueError, match="device='cuda': the 'pybullet' backend runs on one "
                                         "CPU thread"):
        make_backend("pybullet", device="cuda")
    b = make_backend("pybullet", device="cpu")
    assert b.device == "cpu"
    b.close()


def test_attributes(backend):
    assert isinstance(backend, Backend)
    assert isinstance(backend.config, PhysicsConfig)
    assert isinstance(backend.device, str) and backend.device.startswith("cpu")
    assert isinstance(backend.deterministic, bool)
    assert backend.deterministic  # both are, on the CPU


def test_rollout_fields(backend, scenes):
    v, t, idx = _batch(scenes)
    r = backend.rollout(scenes, v, t, STEPS, scene_index=idx)
    w, n = len(v), scenes[0].dof
    shapes = dict(contacts=(w, STEPS), force=(w, STEPS, 3), torque=(w, STEPS, 3),
                  obj_pos=(w, STEPS, 3), obj_quat=(w, STEPS, 4), reset=(w, STEPS),
                  hand_qpos=(w, n), failed=(w,))
    for key, shape in shapes.items():
        assert getattr(r, key).shape == shape, key
    assert np.issubdtype(r.contacts.dtype, np.integer)
    assert r.reset.dtype == bool and r.failed.dtype == bool
    for key in ("force", "torque", "obj_pos", "obj_quat", "hand_qpos"):
        assert getattr(r, key).dtype == np.float64, key
    assert not r.failed.any()
    # Unit quaternions to the engine's precision (float32 for mujoco-warp: a few eps).
    np.testing.assert_allclose(np.linalg.norm(r.obj_quat, axis=-1), 1.0, atol=64 * 2.0**-23)
    assert (r.contacts[[0, 1, 3]] > 0).all() and (r.contacts[2] == 0).all()


def test_rollout_agrees_with_mujoco_c(backend, scenes, reference):
    """The free fall is analytic to every engine; the grasped cube ends where MuJoCo C puts it."""
    v, t, idx = _batch(scenes)
    r = backend.rollout(scenes, v, t, STEPS, scene_index=idx)
    cfg = backend.config
    k = np.arange(1, STEPS + 1)
    # Semi-implicit Euler from rest: after k steps p = p0 + g dt^2 k (k + 1) / 2.
    fall = np.asarray(cfg.gravity) * cfg.timestep**2 * (k * (k + 1) / 2)[:, None]
    start = scenes[1].obj.position
    # float32 positions (about 0.1 m): 16 eps of the coordinate's size per step, summed.
    np.testing.assert_allclose(r.obj_pos[2], start + fall, atol=16 * 2.0**-23 * 0.2 * STEPS)
    np.testing.assert_allclose(r.obj_pos[2], reference.obj_pos[2],
                               atol=16 * 2.0**-23 * 0.2 * STEPS)
    # In contact the engines differ (float32 and another solver path): compared at the scale
    # the verdicts read (held objects move millimetres), not at float32 precision.
    for w in (0, 1, 3):
        assert np.linalg.norm(r.obj_pos[w, -1] - reference.obj_pos[w, -1]) < 5e-4
    np.testing.assert_array_equal(r.reset, reference.reset)


def test_reset_rule(backend, scenes):
    """A falling object strays past a 2 mm reset distance at the analytic step and is put
    back at rest in its start pose (the next step starts there again)."""
    cfg = backend.config
    g = np.linalg.norm(cfg.gravity)
    k = np.arange(1, STEPS + 1)
    drop = g * cfg.timestep**2 * k * (k + 1) / 2
    first = int(np.argmax(drop > 2e-3))
    assert 0 < first < STEPS - 1 and drop[first] - 2e-3 > 1e-5  # no tie at the boundary
    r = backend.rollout([scenes[1]], scenes[1].vartheta[None], np.zeros((1, 3)), STEPS,
                        reset_distance=2e-3)
    assert np.flatnonzero(r.reset[0])[0] == first
    # After the reset the fall starts over from rest: the next recorded pose is one step down.
    np.testing.assert_allclose(r.obj_pos[0, first + 1] - scenes[1].obj.position, drop[0] *
                               np.asarray(cfg.gravity) / g, atol=1e-6)


def test_determinism_and_independent_worlds(backend, scenes):
    v, t, idx = _batch(scenes)
    a = backend.rollout(scenes, v, t, STEPS, scene_index=idx)
    b = backend.rollout(scenes, v, t, STEPS, scene_index=idx)
    alone = backend.rollout(scenes[1:], v[2:3], t[2:3], STEPS)
    # A grasped world run after another one and alone: nothing of the world before it (its
    # contacts, their warm start) carries over.
    held_alone = backend.rollout(scenes[:1], v[1:2], t[1:2], STEPS)
    if not backend.deterministic:
        pytest.fail("every backend is deterministic on the CPU")
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a[[2]], alone, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a[[1]], held_alone, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("change, message", [
    (dict(vartheta=np.zeros((4, 5))), r"vartheta must be \(W, 23\)"),
    (dict(translation=np.zeros((3, 3))), r"translation must be \(W, 3\)"),
    (dict(vartheta=np.full((4, 23), np.nan)), "must be finite"),
    (dict(scene_index=np.array([0, 0, 2, 0])), "scene_index must be"),
    (dict(steps=0), "steps must be a positive integer"),
    (dict(reset_distance=-1.0), "reset_distance must be a positive finite number"),
])
def test_bad_arguments_are_named(backend, scenes, change, message):
    v, t, idx = _batch(scenes)
    kw = dict(vartheta=v, translation=t, steps=STEPS, scene_index=idx) | change
    with pytest.raises(ValueError, match=message):
        backend.rollout(scenes, kw.pop("vartheta"), kw.pop("translation"), kw.pop("steps"),
                        **kw)


def test_a_mesh_the_engine_cannot_compile_is_named(backend, scenes):
    """A coplanar object part (no hull): a ValueError naming the scene, the part's geom and
    mesh and MuJoCo's cause, not MuJoCo's traceback, on every backend."""
    held = scenes[0]
    flat = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.01, 0.01, 0.0]])
    bad = dataclasses.replace(held, obj=dataclasses.replace(
        held.obj, parts=(held.obj.parts[0], flat)), name="flat")
    with pytest.raises(ValueError, match=r"scene 'flat'.*object part 1 \(geom 'object_geom1', "
                                         r"mesh 'object_part1'\).*coplanar"):
        backend.rollout([bad], held.vartheta[None], np.zeros((1, 3)), 2)


def test_capacity_error_names_scenes():
    e = CapacityError("full", [(3, "mug")])
    assert isinstance(e, RuntimeError) and e.scenes == [(3, "mug")]


def test_no_backend_switch_outside_the_registry():
    """Backends are chosen by name through the registry only: no string comparison against a
    backend name anywhere else in the package."""
    root = Path(__file__).resolve().parents[1] / "hoe_train"
    names = "|".join(map(re.escape, NAMES))
    pattern = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["']({names})["']""")
    found = [f"{p.relative_to(root)}:{i}: {line.strip()}"
             for p in root.rglob("*.py") if p.name != "backend.py"
             for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not found, "\n".join(found)


# Every one unlike PhysicsConfig's default (elliptic, 10, 0), so that each must reach the engine.
FRICTION_MODEL = dict(cone="pyramidal", impratio=3.0, noslip_iterations=3)


@pytest.mark.parametrize("name", NAMES)
def test_friction_model_settings_reach_every_engine(name, scenes):
    """cone, impratio and noslip_iterations of PhysicsConfig are the compiled model's, and
    every backend runs them, agreeing with MuJoCo C as at the defaults. A backend without a
    counterpart for one (its ``ignored_settings``: PyBullet's cone, impratio and
    noslip_iterations) gives bit for bit the results it gives without it."""
    import mujoco

    from hoe_train.physics.mjcf import scene_mjcf

    cfg = PhysicsConfig(**FRICTION_MODEL)
    m = mujoco.MjModel.from_xml_string(scene_mjcf(scenes[0], cfg))
    assert (m.opt.cone, m.opt.impratio, m.opt.noslip_iterations) == (
        mujoco.mjtCone.mjCONE_PYRAMIDAL, 3.0, 3)
    assert all(getattr(PhysicsConfig(), k) != v for k, v in FRICTION_MODEL.items())
    cls = backend_class(name)
    b = make_backend(name, cfg, device="cpu" if cls.uses_devices else None,
                     threads=1 if cls.threaded else None)
    ref = make_backend("mujoco", cfg, threads=1)
    v, t, idx = _batch(scenes)
    r, want = (x.rollout(scenes, v, t, STEPS, scene_index=idx) for x in (b, ref))
    assert not r.failed.any()
    np.testing.assert_array_equal(r.reset, want.reset)
    for w in (0, 1, 3):  # as test_rollout_agrees_with_mujoco_c: the verdicts' scale
        assert np.linalg.norm(r.obj_pos[w, -1] - want.obj_pos[w, -1]) < 5e-4
    ignored = [k for k in FRICTION_MODEL if k in cls.ignored_settings]
    if ignored:
        default = PhysicsConfig()
        plain = dataclasses.replace(cfg, **{k: getattr(default, k) for k in ignored})
        alt = make_backend(name, plain, device="cpu" if cls.uses_devices else None,
                           threads=1 if cls.threaded else None)
        for x, y in zip(r, alt.rollout(scenes, v, t, STEPS, scene_index=idx), strict=True):
            np.testing.assert_array_equal(x, y)
        alt.close()
    b.close()
    with pytest.raises(ValueError, match="cone must be 'pyramidal' or 'elliptic'"):
        PhysicsConfig(cone="round")
    with pytest.raises(ValueError, match="noslip_iterations must be an integer >= 0"):
        PhysicsConfig(noslip_iterations=-1)
