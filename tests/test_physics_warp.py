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
    """The palm-up grasp of the 19 g cube C1 (held: 9 contacts), and the same hand with the cube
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


def _group_run(b, scenes, idx, steps):
    """The cached run of the one batched launch of alike `scenes` (same mesh: one Model,
    per-world fields), world w from scenes[idx[w]]: WarpBackend._run keys a group's run by its
    members, its Model (which depends on the worlds per scene) and the world count."""
    counts = tuple(int(c) for c in np.bincount(idx, minlength=len(scenes)))
    members = tuple(id(s) for s in scenes)
    group = b._groups[("group", members, counts)]
    return b._runs[(members, id(group.model), len(idx), steps)]


def _reset_steps(r, w):
    return np.flatnonzero(r.reset[w])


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
        # The hand carries the weight at the end (mean of the last 10 steps) within 5 %.
        f = r.force[w, -10:].mean(0)
        assert np.linalg.norm(f - np.array([0.0, -mg, 0.0])) < 0.05 * mg, (w, f)
        np.testing.assert_allclose(f, ref.force[w, -10:].mean(0), atol=0.02 * mg)
        np.testing.assert_allclose(r.torque[w, -10:].mean(0), ref.torque[w, -10:].mean(0),
                                   atol=0.02 * mg * held.obj.half_extent)
        # Same contact counts within one or two points, on average closer.
        assert np.abs(r.contacts[w] - ref.contacts[w]).max() <= 2
        assert np.abs(r.contacts[w] - ref.contacts[w]).mean() <= 0.5
        # Trajectories agree to a millimetre, orientations to 10 mrad (world 3's cube rocks on
        # the open palm on 1-3 contacts, the least constrained: 50 mrad).
        assert np.abs(r.obj_pos[w] - ref.obj_pos[w]).max() < 1e-3
        assert quat_angle(r.obj_quat[w], ref.obj_quat[w]).max() < (0.05 if w == 3 else 0.01)
    assert r.contacts[0, -1] >= 7
    for w in DROPPED:
        assert len(_reset_steps(r, w)) >= 2  # dropped, put back, dropped again
        assert (r.contacts[w] == 0).mean() > 0.8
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
    assert _group_run(cpu_backend, scenes, idx, STEPS).graph is not None
    # Momentum balance of the held cube (centre of mass at its frame origin), step by step:
    # m (p[t] - 2 p[t-1] + p[t-2]) / dt^2 = f_hand(t) + m g.
    held = scenes[0]
    assert np.linalg.norm(held.obj.com) < 1e-6
    dt, m = cpu_backend.config.timestep, held.obj.mass
    p = r.obj_pos[0]
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    np.testing.assert_allclose(acc, r.force[0, 2:] / m + np.array([0.0, G, 0.0]),
                               atol=2e-3 * G)


def test_cache_and_graph_replay(scenes, cpu_backend):
    held = scenes[0]
    v, t, _ = _worlds(held)
    first = cpu_backend.rollout([held], v[:4], t[:4], STEPS)
    run = cpu_backend._runs[(id(held), 4, STEPS)]
    graph = run.graph
    assert graph is not None
    # Same shapes: the cached Data and graph are replayed, the results repeat exactly.
    again = cpu_backend.rollout([held], v[:4], t[:4], STEPS)
    assert cpu_backend._runs[(id(held), 4, STEPS)].graph is graph
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    # New initial states through the same graph: world order reversed, results follow.
    rev = cpu_backend.rollout([held], v[3::-1], t[3::-1], STEPS)
    assert cpu_backend._runs[(id(held), 4, STEPS)].graph is graph
    np.testing.assert_allclose(rev.obj_pos, first.obj_pos[::-1], atol=1e-6)
    np.testing.assert_array_equal(rev.reset, first.reset[::-1])
    # A different number of worlds builds a new entry; world by world the results agree.
    two = cpu_backend.rollout([held], v[[0, 2]], t[[0, 2]], STEPS)
    assert (id(held), 2, STEPS) in cpu_backend._runs
    np.testing.assert_allclose(two.obj_pos, first.obj_pos[[0, 2]], atol=1e-6)
    np.testing.assert_array_equal(two.reset, first.reset[[0, 2]])
    # Tighter reset limits reach the replayed graph: the held cube's settling now strays.
    tight = cpu_backend.rollout([held], v[:4], t[:4], STEPS, reset_distance=1e-4)
    assert cpu_backend._runs[(id(held), 4, STEPS)].graph is graph
    assert tight.reset[:, 1:].any(1)[[0, 1]].all()


def test_plain_loop_matches_graph(scenes, cpu_backend):
    held = scenes[0]
    v, t, _ = _worlds(held)
    plain = WarpBackend(device="cpu", graph=False)
    try:
        a = plain.rollout([held], v[:3], t[:3], 40)
        assert plain._runs[(id(held), 3, 40)].graph is None
    finally:
        plain.close()
    b = cpu_backend.rollout([held], v[:3], t[:3], 40)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-6)


def test_capacity_overflow_raises(scenes):
    v, t, _ = _worlds(scenes[0])
    small = WarpBackend(device="cpu", nconmax=1, graph=False)
    try:
        with pytest.raises(CapacityError, match="nconmax=1"):
            small.rollout([scenes[0]], v[:2], t[:2], 3)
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


def test_alike_scenes_share_one_launch(scenes, cpu_backend):
    """Scenes with another hand shape or object pose batch into one Model (per-world fields);
    a scene with another mesh runs as its own group. Each world's result is its scene's."""
    held, away = scenes
    wide = dataclasses.replace(held, tree=hand_tree(np.full((16, 3), 0.04), dof=20),
                               name="wide")
    pinch = validation_scenes()["pinch"].scene  # another object (the sphere D2)
    group = [held, wide, away, pinch]
    v = np.stack([s.vartheta for s in group for _ in range(2)])
    v[1::2, 3:] += 0.02
    t = np.zeros((8, 3))
    idx = np.repeat(np.arange(4), 2)
    got = cpu_backend.rollout(group, v, t, 40, scene_index=idx)
    assert sum(len(g.members) for g in cpu_backend._groups.values()) >= 3
    ref = MujocoBackend(threads=1).rollout(group, v, t, 40, scene_index=idx)
    for w in range(8):
        alone = cpu_backend.rollout([group[idx[w]]], v[w:w + 1], t[w:w + 1], 40)
        np.testing.assert_allclose(got.obj_pos[w], alone.obj_pos[0], atol=1e-6)
        np.testing.assert_array_equal(got.reset[w], alone.reset[0])
        np.testing.assert_array_equal(got.reset[w], ref.reset[w])
        if not ref.reset[w].any():
            assert np.abs(got.obj_pos[w] - ref.obj_pos[w]).max() < 1e-3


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
        assert _group_run(b, scenes, idx, STEPS).graph is not None
        # The replayed graph repeats the rollout up to the GPU's contact ordering (atomics):
        # the same resets and trajectories; single steps' forces differ by a few per cent of
        # m g where contacts appear or vanish (measured on an H100), their ends agree.
        again = b.rollout(list(scenes), v, t, STEPS, scene_index=idx)
        np.testing.assert_array_equal(again.reset, r.reset)
        np.testing.assert_allclose(again.obj_pos, r.obj_pos, atol=1e-4)
        mg = scenes[0].obj.mass * G
        np.testing.assert_allclose(again.force[:, -10:].mean(1), r.force[:, -10:].mean(1),
                                   atol=0.01 * mg)
    finally:
        b.close()
