"""The mujoco-warp backend against the MuJoCo C reference: verdicts, resets, forces, trajectories,
its per-shape cache and graph replay, capacity errors and argument checks.

The CPU tests run on Warp's CPU device (the first one pays mujoco-warp's cold kernel compile,
30-60 s, cached under WARP_CACHE_PATH); the CUDA test repeats the comparison with graph capture.
"""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from hoe_train.hand.tree import hand_tree
from hoe_train.physics.backend_mujoco import MujocoBackend
from hoe_train.physics.backend_warp import CapacityError, WarpBackend
from hoe_train.physics.mjcf import world_states
from hoe_train.physics.rollout import quat_angle, strayed
from hoe_train.physics.scene import Scene
from hoe_train.physics.validation_scenes import validation_scenes

G = 9.81
STEPS = 80
HELD = [0, 1, 3]  # worlds that keep the cube (see _worlds)
DROPPED = [2, 4]


@pytest.fixture(scope="module")
def scenes():
    """The palm-up grasp of the 19 g cube C1 (held: 5 contacts), and the same hand with the cube
    8 cm away from it (it falls from the start)."""
    held = dataclasses.replace(validation_scenes()["palm_up"].scene, name="held")
    obj, tree, v = held.obj, held.tree, held.vartheta
    away = Scene(tree, v, np.zeros(3),
                 dataclasses.replace(obj, position=obj.position + np.array([0.0, 0.0, 0.08])),
                 name="away")
    return held, away


def _worlds(held):
    """Five worlds: 0 the estimate, 1 its fingers perturbed by 0.03 rad, 2 the hand moved 0.1 m
    along +y (gravity: it drops the cube), 3 fingers straight (the cube rests on the palm),
    4 the "away" scene (scene_index 1)."""
    rng = np.random.default_rng(0)
    v = np.tile(held.vartheta, (5, 1))
    v[1, 3:] += 0.03 * rng.standard_normal(held.dof)
    v[3, 3:] = 0.0
    t = np.zeros((5, 3))
    t[2, 1] = 0.1
    return v, t, np.array([0, 0, 0, 0, 1])


@pytest.fixture(scope="module")
def reference(scenes):
    v, t, idx = _worlds(scenes[0])
    b = MujocoBackend(threads=2)
    try:
        return b.rollout(list(scenes), v, t, STEPS, scene_index=idx)
    finally:
        b.close()


@pytest.fixture(scope="module")
def cpu_backend():
    b = WarpBackend(device="cpu")
    yield b
    b.close()


def _group_run(b):
    """The device state (Data, graph) of the last rollout's one batched launch (one Model,
    per-world fields): WarpBackend caches it per union Model, worlds and steps."""
    assert len(b.last_groups) == 1
    return b.last_groups[0].run


def _reset_steps(r, w):
    return np.flatnonzero(r.reset[w])


# Two float32 runs of the same contacts in another summation order (mujoco-warp's atomics), or
# one against MuJoCo C's float64 run, agree on the held object's end wrench (the mean of the
# last 10 steps) to this share of its weight: each step's solve converges to the solver's
# tolerance only, and a contact that appears a step earlier moves a single step's force by a
# few per cent, a tenth of that in a 10-step mean.
AGREE = 0.02


def _compare(r, ref, scenes):
    """The agreement a float32 mujoco-warp rollout must reach with MuJoCo C."""
    held = scenes[0]
    mg = held.obj.mass * G
    assert not r.failed.any() and not ref.failed.any()
    for w in range(len(r.reset)):
        got, want = _reset_steps(r, w), _reset_steps(ref, w)
        assert len(got) == len(want), (w, got, want)
        assert np.abs(got - want).max(initial=0) <= 2, (w, got, want)
    for w in HELD:
        assert not r.reset[w].any()
        # The hand carries the weight at the end (mean of the last 10 steps) within 5 %: the
        # grasps; world 3's cube, dropped 16 mm onto the curved open palm, still rocks on two
        # contacts at step 80 under the elliptic cone (MuJoCo C too: 6.5 % of m g; settled by
        # about step 200), so it is held to MuJoCo C's force below instead.
        f = r.force[w, -10:].mean(0)
        if w != 3:
            assert np.linalg.norm(f - np.array([0.0, -mg, 0.0])) < 0.05 * mg, (w, f)
        np.testing.assert_allclose(f, ref.force[w, -10:].mean(0), atol=AGREE * mg)
        np.testing.assert_allclose(r.torque[w, -10:].mean(0), ref.torque[w, -10:].mean(0),
                                   atol=AGREE * mg * held.obj.half_extent)
        # Same contact counts within one or two points, on average closer.
        assert np.abs(r.contacts[w] - ref.contacts[w]).max() <= 2
        assert np.abs(r.contacts[w] - ref.contacts[w]).mean() <= 0.5
        # Trajectories agree to a millimetre, orientations to 20 mrad (the grasps hold the cube
        # on 5-7 contacts; world 3's cube rocks on the open palm on 1-3, the least
        # constrained: 50 mrad).
        assert np.abs(r.obj_pos[w] - ref.obj_pos[w]).max() < 1e-3
        assert quat_angle(r.obj_quat[w], ref.obj_quat[w]).max() < (0.05 if w == 3 else 0.02)
    assert r.contacts[0, -1] >= 4  # the grasp holds the cube on several contacts to the end
    for w in DROPPED:
        # Dropped, put back, dropped again; world 2's cube brushes the fingers as it falls
        # past them, which under the elliptic cone delays its first reset to step 58 (PyBullet
        # too: step 42), so 80 steps see one reset there.
        assert len(_reset_steps(r, w)) >= (1 if w == 2 else 2)
        # Mostly out of contact (the cube brushes the fingers as it falls past them).
        assert (r.contacts[w] == 0).mean() > 0.6
        # Before the first reset the object falls the same way in both.
        first = _reset_steps(ref, w)[0]
        assert np.abs(r.obj_pos[w, :first] - ref.obj_pos[w, :first]).max() < 1e-3
    np.testing.assert_allclose(r.hand_qpos, ref.hand_qpos, atol=0.01)
    # The reset flags are the paper's rule applied to the recorded post-step poses.
    v, t, idx = _worlds(held)
    start = np.concatenate([world_states(scenes[i], v[w:w + 1], t[w:w + 1]).qpos[:, -7:]
                            for w, i in enumerate(idx)])
    rule = strayed(r.obj_pos, r.obj_quat, start[:, None, :3], start[:, None, 3:], 0.1,
                   0.3 * np.pi)
    np.testing.assert_array_equal(rule, r.reset)


def test_record_kernel_wrench_matches_hand_wrench():
    """The record kernel's wrench on the object and depth against rollout.hand_wrench and
    hand_depth (float64 NumPy) on the same sensor rows, pre-step poses (turned, off the origin)
    and centres of mass off the object frame's origin: the transform is exact up to float32
    rounding of O(1) values."""
    from hoe_train.physics.backend_warp import _WRENCH_DIM, _record_kernel, _wp
    from hoe_train.physics.mjcf import SENSOR_DIM
    from hoe_train.physics.rollout import hand_depth, hand_wrench

    wp = _wp()
    rng = np.random.default_rng(3)
    n, adr, nq, nv = 6, 2, 9, 8  # the object's qpos at 2..8, its qvel at 2..7
    sensor = rng.uniform(-1.0, 1.0, (n, adr + SENSOR_DIM))  # distances of both signs
    sensor[:, adr] = rng.integers(0, 9, n)
    pre = np.concatenate([rng.uniform(-0.1, 0.1, (n, 3)), rng.standard_normal((n, 4))], 1)
    pre[:, 3:] /= np.linalg.norm(pre[:, 3:], axis=1, keepdims=True)
    com = rng.uniform(-0.01, 0.01, (n, 3))
    qpos = np.zeros((n, nq))
    qpos[:, 2:9] = pre  # at rest where it started: no reset
    f32 = lambda x: wp.array(np.ascontiguousarray(x, dtype=np.float32), dtype=wp.float32,  # noqa: E731
                              device="cpu")
    wrench = wp.zeros((n, 1, _WRENCH_DIM), dtype=wp.float32, device="cpu")
    wp.launch(_record_kernel(), dim=n, device="cpu", inputs=[
        f32(qpos), f32(np.zeros((n, nv))), f32(np.zeros((n, nv))), f32(sensor), adr, 2, 2,
        f32(pre), f32(com), f32(pre), f32(np.array([1.0, 3.0])),
        wp.zeros(n, dtype=wp.int32, device="cpu"), wp.zeros((n, 1, 10), dtype=wp.float32,
                                                            device="cpu"),
        wrench, wp.zeros((n, 1), dtype=wp.int32, device="cpu"),
        wp.zeros(n, dtype=wp.int32, device="cpu")])
    got = wrench.numpy()[:, 0].astype(np.float64)
    as32 = lambda x: x.astype(np.float32).astype(np.float64)  # noqa: E731 - what it read
    m, f, tau = hand_wrench(as32(sensor)[:, adr:], as32(pre)[:, :3], as32(pre)[:, 3:],
                            as32(com))
    np.testing.assert_array_equal(got[:, 0], m)
    np.testing.assert_array_equal(got[:, 1:4], f)
    # tau = -(tau_P + (P - c) x F) with terms of size 1: a few float32 ulps of 1.
    np.testing.assert_allclose(got[:, 4:7], tau, atol=16 * np.finfo(np.float32).eps)
    depth = hand_depth(as32(sensor)[:, adr:])
    np.testing.assert_array_equal(got[:, 7], depth)
    assert (depth > 0).any() and (depth == 0).any()


def test_import_is_lazy():
    code = ("import sys, hoe_train.physics.backend_warp; "
            "print(any(m in sys.modules for m in ('warp', 'mujoco', 'mujoco_warp')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_matches_mujoco_cpu(scenes, reference, cpu_backend):
    v, t, idx = _worlds(scenes[0])
    r = cpu_backend.rollout(list(scenes), v, t, STEPS, scene_index=idx)
    assert r.force.dtype == np.float64 and r.contacts.shape == (5, STEPS)
    assert r.obj_quat.shape == (5, STEPS, 4) and r.hand_qpos.shape == (5, 20)
    _compare(r, reference, scenes)
    # "held" and "away" share the cube's mesh: all five worlds ran as one graph-replayed group.
    assert _group_run(cpu_backend).graph is not None
    # Momentum balance of the held cube (centre of mass at its frame origin), step by step:
    # m (p[t] - 2 p[t-1] + p[t-2]) / dt^2 = f_hand(t) + m g.
    held = scenes[0]
    assert np.linalg.norm(held.obj.com) < 1e-6
    dt, m = cpu_backend.config.timestep, held.obj.mass
    p = r.obj_pos[0]
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    # From step 4 on: in the first steps the contacts form (the grasp starts just outside the
    # cube), and the float32 solve's residual is largest (MuJoCo C, float64: 2e-11 G). That
    # residual is 1.8e-3 G under the pyramidal cone, 2.6e-3 G under the elliptic one with
    # impratio 10 (a stiffer friction row in the float32 solve): 3e-3 G bounds both.
    np.testing.assert_allclose(acc[2:], r.force[0, 4:] / m + np.array([0.0, G, 0.0]),
                               atol=3e-3 * G)


def test_cache_and_graph_replay(scenes, cpu_backend):
    held = scenes[0]
    v, t, _ = _worlds(held)
    first = cpu_backend.rollout([held], v[:4], t[:4], STEPS)
    run = _group_run(cpu_backend)
    graph = run.graph
    assert graph is not None
    # Same shapes: the cached Data and graph are replayed, the results repeat exactly.
    again = cpu_backend.rollout([held], v[:4], t[:4], STEPS)
    assert _group_run(cpu_backend).graph is graph
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    # New initial states through the same graph: world order reversed, results follow.
    rev = cpu_backend.rollout([held], v[3::-1], t[3::-1], STEPS)
    assert _group_run(cpu_backend).graph is graph
    np.testing.assert_allclose(rev.obj_pos, first.obj_pos[::-1], atol=1e-6)
    np.testing.assert_array_equal(rev.reset, first.reset[::-1])
    # A different number of worlds builds a new entry; world by world the results agree.
    two = cpu_backend.rollout([held], v[[0, 2]], t[[0, 2]], STEPS)
    assert _group_run(cpu_backend) is not run
    np.testing.assert_allclose(two.obj_pos, first.obj_pos[[0, 2]], atol=1e-6)
    np.testing.assert_array_equal(two.reset, first.reset[[0, 2]])
    # Tighter reset limits reach the replayed graph: the held cube's settling now strays.
    tight = cpu_backend.rollout([held], v[:4], t[:4], STEPS, reset_distance=1e-4)
    assert _group_run(cpu_backend).graph is graph
    assert tight.reset[:, 1:].any(1)[[0, 1]].all()


def test_plain_loop_matches_graph(scenes, cpu_backend):
    held = scenes[0]
    v, t, _ = _worlds(held)
    plain = WarpBackend(device="cpu", graph=False)
    try:
        a = plain.rollout([held], v[:3], t[:3], 40)
        assert _group_run(plain).graph is None
    finally:
        plain.close()
    b = cpu_backend.rollout([held], v[:3], t[:3], 40)
    assert a.contact_records is None and b.contact_records is None
    for key in a._fields[:-1]:
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), atol=1e-6, err_msg=key)


def test_capacity_overflow_raises(scenes):
    v, t, _ = _worlds(scenes[0])
    small = WarpBackend(device="cpu", nconmax=1, graph=False)
    try:
        with pytest.raises(CapacityError, match="nconmax=1"):
            small.rollout([scenes[0]], v[:2], t[:2], 3)
    finally:
        small.close()


@pytest.mark.parametrize("limit", [dict(nconmax=2), dict(njmax=12)])
def test_capacity_error_names_the_scene(scenes, limit):
    """One Model runs "away" (no contacts in its first steps) and "held" (5 contacts): with 2
    contact slots a world, the shared pool (6) overflows, which mujoco-warp flags in every
    world; with 12 constraint rows a world, held's worlds overflow (5 contacts x 4 pyramid rows)
    and away's fit (its hinges inside their limits: no rows). Either way the error names held
    and its index in the scenes argument, not away."""
    held, away = scenes
    v, t, _ = _worlds(held)
    small = WarpBackend(device="cpu", graph=False, **limit)
    try:
        with pytest.raises(CapacityError, match=r"scenes\[1\] 'held'") as err:
            small.rollout([away, held], v[:3], t[:3], 3, scene_index=np.array([0, 1, 1]))
        assert "'away'" not in str(err.value) and err.value.scenes == [(1, "held")]
        assert len(small._unions) == 1  # they did share one Model
    finally:
        small.close()


def test_bad_input(scenes, cpu_backend):
    held = scenes[0]
    v, t, _ = _worlds(held)
    with pytest.raises(ValueError, match="vartheta"):
        cpu_backend.rollout([held], v[:, :10], t, 5)
    with pytest.raises(ValueError, match="translation"):
        cpu_backend.rollout([held], v, t[:3], 5)
    with pytest.raises(ValueError, match="scene_index"):
        cpu_backend.rollout([held], v, t, 5, scene_index=np.array([0, 0, 0, 0, 1]))
    with pytest.raises(ValueError, match="steps"):
        cpu_backend.rollout([held], v, t, 0)
    with pytest.raises(ValueError, match="reset_distance"):
        cpu_backend.rollout([held], v, t, 5, reset_distance=-1.0)
    with pytest.raises(ValueError, match="scenes"):
        cpu_backend.rollout([], v, t, 5)
    with pytest.raises(ValueError, match="vartheta"):
        cpu_backend.rollout([held], np.full_like(v, np.nan), t, 5)
    with pytest.raises(ValueError, match="device"):
        WarpBackend(device="tpu")
    with pytest.raises(ValueError, match="nconmax"):
        WarpBackend(device="cpu", nconmax=0)


def _box(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _split(scene, name):
    """``scene`` with its cube's collision shape given as two convex parts, its halves along
    the local x axis (mass and inertia stay the solid cube's)."""
    pts = np.concatenate(scene.obj.parts)
    lo, hi = pts.min(0), pts.max(0)
    mid = (lo + hi) / 2
    parts = (_box(lo, np.array([mid[0], hi[1], hi[2]])), _box(np.array([mid[0], lo[1], lo[2]]), hi))
    return dataclasses.replace(scene, obj=dataclasses.replace(scene.obj, parts=parts), name=name)


def test_padding_keeps_mass():
    """Padding geoms (mujoco-warp hides them per world) leave every body's inertial as it was."""
    import mujoco

    from hoe_train.physics.mjcf import scene_mjcf

    held = validation_scenes()["palm_up"].scene
    m0 = mujoco.MjModel.from_xml_string(scene_mjcf(held))
    m3 = mujoco.MjModel.from_xml_string(scene_mjcf(held, pad_parts=3))
    assert m3.ngeom == m0.ngeom + 2 and m3.nmesh == m0.nmesh
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_subtreemass"):
        np.testing.assert_array_equal(getattr(m3, f), getattr(m0, f), err_msg=f)
    with pytest.raises(ValueError, match="pad_parts=1 needs .* it has 2"):
        scene_mjcf(_split(held, "split"), pad_parts=1)


def test_different_meshes_share_one_launch(scenes, cpu_backend, monkeypatch):
    """Scenes of other hands and other object meshes (the cube C1, the cube as two convex parts,
    the 1026-vertex sphere D2) run in one Model and one launch, and so do their mesh-link
    variants (another, since only mesh geoms can be absent per world: the link geom type is
    structural). Each world's result is its scene's alone, and agrees with MuJoCo C."""
    import mujoco_warp

    from hoe_train.physics.link_meshes import with_link_meshes

    held, away = scenes
    wide = dataclasses.replace(held, tree=hand_tree(np.full((16, 3), 0.04), dof=20),
                               name="wide")
    split = _split(held, "split")
    pinch = validation_scenes()["pinch"].scene
    ell = [held, wide, away, split, pinch]
    mesh = [with_link_meshes(split), with_link_meshes(pinch)]
    group = ell + mesh
    n = len(group)
    v = np.stack([s.vartheta for s in group for _ in range(2)])
    v[1::2, 3:] += 0.02
    t = np.zeros((2 * n, 3))
    idx = np.repeat(np.arange(n), 2)
    made = []
    make_data = mujoco_warp.make_data
    monkeypatch.setattr(mujoco_warp, "make_data", lambda *a, **k: made.append(1) or
                        make_data(*a, **k))
    steps = 30
    got = cpu_backend.rollout(group, v, t, steps, scene_index=idx)
    assert len(made) == 2  # one Data (and launch) for each kind of hand link
    assert {frozenset(map(id, g.scenes)) for g in cpu_backend.last_groups} == {
        frozenset(map(id, ell)), frozenset(map(id, mesh))}
    for g in cpu_backend.last_groups:  # world rows select each scene's meshes, -1 padding
        rows = g.union.model.geom_dataid.numpy()
        assert rows.shape[0] >= 2 * len(g.scenes) and rows.shape[1] == g.union.mjm.ngeom
        for i, c in enumerate(g.comps):
            np.testing.assert_array_equal(rows[2 * i], g.union.dataid[c.fit_key])
            assert (rows[2 * i][sorted(c.pads)] == -1).all()
    monkeypatch.undo()
    ref = MujocoBackend(threads=1).rollout(group, v, t, steps, scene_index=idx)
    assert not got.failed.any() and not ref.failed.any()
    plain = WarpBackend(device="cpu", graph=False)  # alone: no capture (saves a second a scene)
    try:
        for i, scene in enumerate(group):
            w = slice(2 * i, 2 * i + 2)
            alone = plain.rollout([scene], v[w], t[w], steps)
            # Warp's CPU device runs each kernel's threads in order and a world's contacts,
            # constraints and solver are its own: the worlds of the shared Model execute the
            # same float32 operations as alone (padding geoms are skipped before any
            # arithmetic; a replayed graph launches the same kernels), so the results are
            # bit-identical, not merely within float32 rounding.
            for x, y in zip(got[w], alone, strict=True):
                np.testing.assert_array_equal(x, y, err_msg=scene.name)
            np.testing.assert_array_equal(got.reset[w], ref.reset[w], err_msg=scene.name)
            for k in np.flatnonzero(~ref.reset[w].any(1)):
                # as the warp-vs-C comparisons above: trajectories within a millimetre
                assert np.abs(got.obj_pos[w][k] - ref.obj_pos[w][k]).max() < 1e-3, scene.name
    finally:
        plain.close()


def _events(names):
    """A stage listener collecting the names of the stages that end."""
    from hoe_train.stages import listen

    return listen(lambda name, _: names.append(name))


def _other_hand(held, offset, name):
    """``held`` with another hand shape (beta = offset everywhere), pose and object position."""
    obj = dataclasses.replace(held.obj, position=held.obj.position + np.array([1e-3, 0.0, 0.0]))
    return dataclasses.replace(held, tree=hand_tree(np.full((16, 3), offset), dof=20),
                               vartheta=held.vartheta + 0.01, obj=obj, name=name)


def test_scenes_are_written_into_their_objects_template(scenes):
    """Issue 20: each scene was compiled (MJCF, MuJoCo's compiler and a host put_model: tens of
    milliseconds, for every candidate grasp of the generator). Now the first scene of an
    object is compiled and every scene of that object (this one too) is written into that
    model (mjcf.write_scene_values, then mj_setConst): its rows are those MuJoCo compiles
    from the scene's own MJCF, to that text's 9-digit rounding in the float32 rows."""
    import mujoco

    from hoe_train.physics.backend_warp import _rows_agree
    from hoe_train.physics.mjcf import scene_mjcf

    held = scenes[0]
    other = _other_hand(held, 0.03, "other")
    b = WarpBackend(device="cpu")
    names = []
    try:
        with _events(names):
            first, second = b._compiled(held), b._compiled(other)
        assert names.count("physics.compile") == 1 and names.count("physics.write") == 2
        compiled = b._compile(other, mujoco.MjModel.from_xml_string(
            scene_mjcf(other, b.config, pad_parts=1)), 1, b"compiled")
        assert _rows_agree(second.arrays, compiled.arrays)
        for name in ("geom_size", "body_pos", "body_invweight0", "qpos0"):  # they do differ
            assert not np.array_equal(first.arrays[name], second.arrays[name]), name
        assert second.key != first.key and second.fit_key == first.fit_key
    finally:
        b.close()


def _random_worlds(held, n, rng):
    v = np.tile(held.vartheta, (n, 1))
    v[:, 3:] += 0.02 * rng.standard_normal((n, held.dof))
    return v, np.zeros((n, 3)), np.arange(n) % 2


def test_new_scenes_replay_the_cached_graph(scenes, monkeypatch):
    """Issue 20: the Model, Data and captured graph were cached per scene objects, so every
    rollout of new scenes (each round of the generator's verdicts) built and captured anew.
    Now a union Model serves any scenes of its objects and a run any rollout of its world
    count: two rollouts of new scenes (other hands) of the same objects replay one captured
    graph, each world's result its scene's alone, bit for bit (Warp's CPU device; see
    test_different_meshes_share_one_launch)."""
    import warp

    held, away = scenes
    rng = np.random.default_rng(1)
    captures = []
    capture = warp.ScopedCapture
    monkeypatch.setattr(warp, "ScopedCapture", lambda *a, **k: captures.append(1) or
                        capture(*a, **k))
    b = WarpBackend(device="cpu")
    exact = WarpBackend(device="cpu", graph=False)
    try:
        for group in ([held, _other_hand(held, 0.04, "wide")],
                      [_other_hand(held, -0.03, "narrow"), away]):
            v, t, idx = _random_worlds(held, 6, rng)
            got = b.rollout(group, v, t, 20, scene_index=idx)
            alone = exact.rollout(group, v, t, 20, scene_index=idx)
            for x, y in zip(got[:-1], alone[:-1], strict=True):
                np.testing.assert_array_equal(x, y)
        assert len(captures) == 1
    finally:
        b.close()
        exact.close()


def test_world_buckets_and_prepare(scenes):
    """On CUDA a launch's worlds are rounded up to a bucket (world_buckets; here on the CPU):
    9 worlds run in a run of 10 (the padding world, its hand moved away, is dropped), which
    10 worlds of other scenes reuse; a prepared union (prepare: every mesh of the scenes given)
    serves rollouts of its objects without a new one. Results are each world's alone, bit for
    bit."""
    held, away = scenes
    rng = np.random.default_rng(2)
    split = _split(held, "split")  # two convex parts: the union holds their meshes too
    b = WarpBackend(device="cpu", world_buckets=True)
    exact = WarpBackend(device="cpu", graph=False)
    names, runs, calls = [], [], []
    try:
        with _events(names):
            b.prepare([held, split], worlds=10)
            for group, n in (([held, _other_hand(held, 0.04, "wide")], 9),
                             ([_other_hand(held, -0.03, "narrow"), away], 10),
                             ([split, held], 10)):
                v, t, idx = _random_worlds(held, n, rng)
                calls.append(((group, v, t, 20), idx, b.rollout(group, v, t, 20,
                                                                 scene_index=idx)))
                runs.append(_group_run(b))
        assert names.count("physics.union") == 1 and names.count("physics.capture") == 1
        assert runs[0] is runs[1] is runs[2] and runs[0].data.nworld == 10
        for args, idx, got in calls:
            alone = exact.rollout(*args, scene_index=idx)
            for x, y in zip(got[:-1], alone[:-1], strict=True):
                np.testing.assert_array_equal(x, y)
    finally:
        b.close()
        exact.close()


def test_bad_mesh_names_scene_geom_and_cause(scenes, cpu_backend):
    """A part MuJoCo cannot take the hull of (coplanar points) is a ValueError naming the
    scene, the part's geom and mesh and MuJoCo's reason, in a batch with good scenes."""
    held = scenes[0]
    flat = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.01, 0.01, 0.0]])
    bad = dataclasses.replace(held, obj=dataclasses.replace(
        held.obj, parts=(held.obj.parts[0], flat)), name="flat")
    v, t, _ = _worlds(held)
    with pytest.raises(ValueError, match=r"scene 'flat'.*object part 1 \(geom 'object_geom1', "
                                         r"mesh 'object_part1'\).*coplanar"):
        cpu_backend.rollout([held, bad], v[:2], t[:2], 5, scene_index=np.array([0, 1]))


@pytest.mark.cuda
def test_matches_mujoco_cuda(scenes, reference):
    v, t, idx = _worlds(scenes[0])
    b = WarpBackend(device="cuda")
    try:
        assert b.device.startswith("cuda") and b.graph
        r = b.rollout(list(scenes), v, t, STEPS, scene_index=idx)
        _compare(r, reference, scenes)
        # "held" and "away" share the cube's mesh: all five worlds ran as one group, its
        # loop captured as a CUDA graph.
        assert len(b._runs) == 1
        assert _group_run(b).graph is not None
        # The replayed graph repeats the rollout up to the GPU's contact ordering (atomics):
        # another float32 summation order of the same contacts, as MuJoCo C's float64 run is,
        # so the ends agree as _compare's do (AGREE), with the same resets and trajectories.
        again = b.rollout(list(scenes), v, t, STEPS, scene_index=idx)
        np.testing.assert_array_equal(again.reset, r.reset)
        np.testing.assert_allclose(again.obj_pos, r.obj_pos, atol=1e-4)
        mg = scenes[0].obj.mass * G
        np.testing.assert_allclose(again.force[:, -10:].mean(1), r.force[:, -10:].mean(1),
                                   atol=AGREE * mg)
    finally:
        b.close()


@pytest.mark.cuda
def test_contact_records_cuda(scenes):
    """On CUDA the contact rows are gathered with atomics (any order, sorted on the host) and
    still add up to the rollout's own wrench as on the CPU (test_backend_contract's check);
    the recording graph is a second one beside the plain loop's, whose results it leaves as
    they were, up to the GPU's float32 summation order (as test_matches_mujoco_cuda's
    repeat)."""
    from test_backend_contract import EPS32, check_contact_records

    v, t, idx = _worlds(scenes[0])
    b = WarpBackend(device="cuda")
    try:
        plain = b.rollout(list(scenes), v, t, STEPS, scene_index=idx)
        r = b.rollout(list(scenes), v, t, STEPS, scene_index=idx, record_contacts=True)
        check_contact_records(r, list(scenes), idx, EPS32, b.config)
        run = _group_run(b)
        assert run.graph is not None and run.recorder.graph is not None
        some = b.rollout(list(scenes), v, t, STEPS, scene_index=idx, record_contacts=[1])
        assert set(some.contact_records.world) == {1} and run.recorder.graph is not None
        for other in (r, some):
            np.testing.assert_array_equal(other.reset, plain.reset)
            np.testing.assert_allclose(other.obj_pos, plain.obj_pos, atol=1e-4)
    finally:
        b.close()
