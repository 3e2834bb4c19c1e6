"""One contract suite over every registered physics backend (``physics/backend.py``): what
``rollout`` takes and returns, the errors it raises, its device and its determinism claim, and
the registry itself. mujoco-warp runs on Warp's CPU device here (CUDA: ``-m cuda`` tests of
test_physics_warp.py)."""

import dataclasses
import functools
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
                  hand_qpos=(w, n), failed=(w,), depth=(w, STEPS))
    for key, shape in shapes.items():
        assert getattr(r, key).shape == shape, key
    assert np.issubdtype(r.contacts.dtype, np.integer)
    assert r.reset.dtype == bool and r.failed.dtype == bool
    for key in ("force", "torque", "obj_pos", "obj_quat", "hand_qpos", "depth"):
        assert getattr(r, key).dtype == np.float64, key
    assert not r.failed.any()
    # Unit quaternions to the engine's precision (float32 for mujoco-warp: a few eps).
    np.testing.assert_allclose(np.linalg.norm(r.obj_quat, axis=-1), 1.0, atol=64 * 2.0**-23)
    assert (r.contacts[[0, 1, 3]] > 0).all() and (r.contacts[2] == 0).all()
    # The grasp's soft contacts sink in under load; the cube out of reach touches nothing.
    assert (r.depth >= 0).all() and (r.depth[[0, 1, 3]] > 0).any() and (r.depth[2] == 0).all()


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


# -- per-contact records (rollout(record_contacts=...)) ----------------------------------------

# The engines' arithmetic: MuJoCo C computes in float64, mujoco-warp in float32; a backend not
# named here is held to float32.
EPS = dict(mujoco=2.0**-52)
EPS32 = 2.0**-23
# [m] What grasp analysis needs of a contact point: on the touched surface to a millimetre.
NEAR = 1e-3


def _pre_step_frames(r, scenes, idx):
    """Each world's object frame at the start of each step: position (W, T, 3), rotation
    (W, T, 3, 3), centre of mass (W, T, 3), scene frame."""
    import torch

    from hoe_train.geometry.rotations import quaternion_to_matrix
    from hoe_train.physics.mjcf import quat_from_matrix
    from hoe_train.physics.rollout import pre_step_pose

    start_pos = np.array([s.obj.position for s in scenes])[idx]
    start_quat = np.array([quat_from_matrix(s.obj.rotation) for s in scenes])[idx]
    pos, quat = pre_step_pose(r.obj_pos, r.obj_quat, start_pos, start_quat, r.reset)
    rot = quaternion_to_matrix(torch.as_tensor(quat)).numpy()
    com = pos + np.einsum("wtij,wj->wti", rot, np.array([s.obj.com for s in scenes])[idx])
    return pos, rot, com


@pytest.mark.parametrize("reset_distance", [0.1, 2e-4])
def test_contact_records_add_up_to_the_wrench(backend, scenes, reset_distance):
    """Every backend's records add up to its wrench (:func:`check_contact_records`). 2e-4 m:
    the grasped cube is reset (put back) in the middle of its contacts."""
    v, t, idx = _batch(scenes)
    r = backend.rollout(scenes, v, t, STEPS, scene_index=idx, reset_distance=reset_distance,
                        record_contacts=True)
    if reset_distance < 0.1:
        assert r.reset[[0, 1, 3]].any()
    check_contact_records(r, scenes, idx, EPS.get(backend.name, EPS32), backend.config)
    assert not (r.contact_records.world == 2).any()  # the cube out of reach is never touched


@pytest.mark.parametrize("reset_distance", [0.1, 2e-4])
def test_depth_is_the_deepest_recorded_contact(backend, scenes, reset_distance):
    """``depth`` of a step is minus the smallest distance among that step's recorded contacts
    (0 where none penetrates): the engine's own contact set, read without the records."""
    v, t, idx = _batch(scenes)
    r = backend.rollout(scenes, v, t, STEPS, scene_index=idx, reset_distance=reset_distance,
                        record_contacts=True)
    rec = r.contact_records
    want = np.zeros_like(r.depth)
    np.maximum.at(want, (rec.world, rec.step), -rec.distance)
    # A float32 engine rounds a distance of a contact between bodies ~0.2 m from the origin.
    eps = EPS.get(backend.name, EPS32)
    np.testing.assert_allclose(r.depth, want, rtol=0, atol=16 * eps * 0.2)
    assert (want > 0).any()


def check_contact_records(r, scenes, idx, eps, cfg):
    """The records of all worlds of ``r`` (scenes[idx[w]], simulated under ``cfg`` in
    arithmetic of precision ``eps``): a step's records number its ``contacts`` and sum to its
    force and its torque about the centre of mass; each is a hand link touching an object
    part, at a point inside the part's hull no deeper than half the interpenetration."""
    import mujoco
    from scipy.spatial import ConvexHull

    from hoe_train.hand.topology import N_LINKS
    from hoe_train.physics.mjcf import scene_mjcf
    from hoe_train.physics.rollout import ContactRecord

    rec = r.contact_records
    w_, t_ = r.contacts.shape
    assert isinstance(rec, ContactRecord) and not r.failed.any()
    k = len(rec.world)
    for key in ("world", "step", "link", "part"):
        assert getattr(rec, key).shape == (k,) and getattr(rec, key).dtype == np.int64, key
    for key in ("position", "normal", "force"):
        assert getattr(rec, key).shape == (k, 3) and getattr(rec, key).dtype == np.float64, key
    assert rec.distance.shape == (k,) and rec.distance.dtype == np.float64
    assert (np.diff(rec.world * t_ + rec.step) >= 0).all()  # sorted by world, then step
    assert ((rec.link >= 0) & (rec.link < N_LINKS)).all()
    assert (rec.part < np.array([max(1, len(s.obj.parts)) for s in scenes])[idx][rec.world]
            ).all() and (rec.part >= 0).all()

    np.testing.assert_allclose(np.linalg.norm(rec.normal, axis=1), 1.0, atol=16 * eps)
    # The hand only pushes: the normal component is a sum of non-negative solver forces.
    fscale = np.linalg.norm(rec.force, axis=1)
    assert (np.einsum("ki,ki->k", rec.force, rec.normal) >= -16 * eps * fscale).all()
    pos, rot, com = _pre_step_frames(r, scenes, idx)
    for w in range(w_):
        for s in range(t_):
            m = (rec.world == w) & (rec.step == s)
            n = int(m.sum())
            assert n == r.contacts[w, s], (w, s)
            if n == 0:
                assert (r.force[w, s] == 0).all()
                continue
            # Each contact's force is a few roundings off the engine's own (the pyramid
            # decode, the frame rotation: under 8 eps each), and a sum of n of them adds up to
            # n roundings of the largest: (8 + n) n eps of the largest contact force.
            big = fscale[m].max()
            tol = (8 + n) * n * eps * big
            np.testing.assert_allclose(rec.force[m].sum(0), r.force[w, s], rtol=0, atol=tol)
            # The torque about the pre-step centre of mass, from the points: the same
            # roundings, of lever arms whose coordinates are at most the points' and the
            # centre's size.
            arm = np.linalg.norm(rec.position[m], axis=1).max() + np.linalg.norm(com[w, s])
            tau = np.cross(rec.position[m] - com[w, s], rec.force[m]).sum(0)
            np.testing.assert_allclose(tau, r.torque[w, s], rtol=0, atol=tol * arm)

    # The point is a midpoint between the two surfaces: no deeper inside the touched part's
    # hull than half the interpenetration, to the convex collider's ccd_tolerance (float32
    # coordinates of 0.2 m carry 16 eps of rounding besides). Outwards the colliders' witness
    # points can slide past an edge of the part (EPA is ill-conditioned along a flat face:
    # MuJoCo C by 0.01 mm, float32 mujoco-warp by 0.4 mm in test_physics_warp's worlds), so
    # there the requirement holds: within NEAR of the surface.
    ccd = mujoco.MjModel.from_xml_string(scene_mjcf(scenes[0], cfg)).opt.ccd_tolerance
    tol = ccd + 16 * eps * 0.2
    assert (rec.distance <= tol).all()
    local = np.einsum("kji,kj->ki", rot[rec.world, rec.step],
                      rec.position - pos[rec.world, rec.step])
    for sc in {id(s): s for s in scenes}.values():
        for p, part in enumerate(sc.obj.parts):
            sel = (rec.part == p) & np.array([scenes[i] is sc for i in idx])[rec.world]
            eq = ConvexHull(part).equations
            inside = (local[sel] @ eq[:, :3].T + eq[:, 3]).max(1)  # -(depth below the surface)
            assert (inside <= NEAR).all() and (inside >= rec.distance[sel] / 2 - tol).all(), p


@pytest.mark.parametrize("reset_distance", [0.1, 2e-4])
def test_recording_changes_no_other_field(backend, scenes, reset_distance):
    """A recorded world's fields are bit-identical to an unrecorded call's, and its records do
    not depend on which other worlds are recorded (every backend is deterministic on the
    CPU)."""
    assert backend.deterministic
    v, t, idx = _batch(scenes)
    run = functools.partial(backend.rollout, scenes, v, t, STEPS, scene_index=idx,
                            reset_distance=reset_distance)
    plain, some, every = run(), run(record_contacts=[3, 1, 1]), run(record_contacts=True)
    assert plain.contact_records is None
    for r in (some, every):
        for key in plain._fields[:-1]:
            np.testing.assert_array_equal(getattr(r, key), getattr(plain, key), err_msg=key)
    assert set(some.contact_records.world) == {1, 3}
    mine = np.isin(every.contact_records.world, [1, 3])
    for x, y in zip(some.contact_records, every.contact_records.take(mine), strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(run(record_contacts=[]).contact_records.world) == 0


def test_result_rows_keep_their_records(backend, scenes):
    """``result[index]`` keeps the records of the rows it keeps, renumbered."""
    v, t, idx = _batch(scenes)
    r = backend.rollout(scenes, v, t, STEPS, scene_index=idx, record_contacts=True)
    rec = r.contact_records
    for index, old in (([3, 1], [3, 1]), (np.array([False, True, True, False]), [1, 2]),
                       (slice(1, 4), [1, 2, 3]), ([0, 0], [0, 0])):
        sub = r[index].contact_records
        assert len(r[index].contacts) == len(old)
        for new, w in enumerate(old):
            a, b = sub.take(sub.world == new), rec.take(rec.world == w)
            assert len(a.world) == len(b.world)
            for key in a._fields[1:]:
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
        assert len(sub.world) == sum((rec.world == w).sum() for w in old)


@pytest.mark.parametrize("value", [[4], [-1], [[0, 1]], "all", 1.5, [True], [0.0]])
def test_bad_record_contacts_is_named(backend, scenes, value):
    v, t, idx = _batch(scenes)
    with pytest.raises(ValueError, match=r"record_contacts must be True, False or a sequence "
                                         r"of world indices in \[0, 4\)"):
        backend.rollout(scenes, v, t, 2, scene_index=idx, record_contacts=value)


def test_contact_points_are_the_last_steps_records(backend, scenes):
    """``rollout.contact_points`` (what hoe-refine reports) and ``contact_table`` read the
    records: one dict per contact of the last step, as many as its ``contacts``."""
    from hoe_train.hand.topology import LINK_NAMES
    from hoe_train.physics.rollout import contact_points, contact_table

    held = scenes[0]
    r = backend.rollout([held], held.vartheta[None], np.zeros((1, 3)), STEPS,
                        record_contacts=True)
    table = contact_table(r.contact_records, world=0, step=STEPS - 1)
    assert len(table) == r.contacts[0, -1] > 0
    rec = r.contact_records.take(r.contact_records.step == STEPS - 1)
    for i, row in enumerate(table):
        assert (row["world"], row["step"], row["part"]) == (0, STEPS - 1, rec.part[i])
        assert row["link"] == LINK_NAMES[rec.link[i]] and row["distance"] == rec.distance[i]
        for key in ("position", "normal", "force"):
            np.testing.assert_array_equal(row[key], getattr(rec, key)[i])
    points = contact_points(backend, held, held.vartheta, np.zeros(3), STEPS)
    assert [set(p) for p in points] == [set(row) - {"world", "step"} for row in table]
    for p, row in zip(points, table, strict=True):  # a deterministic backend repeats itself
        for key, value in p.items():
            np.testing.assert_array_equal(value, row[key])
    assert contact_table(r.contact_records, step=STEPS) == []
