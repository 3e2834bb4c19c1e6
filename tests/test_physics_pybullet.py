"""The PyBullet backend beyond the contract suite (tests/test_backend_contract.py): the hand and
the object are where MuJoCo puts them, the hulls carry no margin, the validation scenes keep
their verdicts with a wrench that balances the load, and what the settings map onto."""

import dataclasses
import sys

import numpy as np
import pytest

from hoe_train.hand.tree import hand_tree
from hoe_train.physics.backend_pybullet import (
    ELLIPSOID_POINTS,
    PybulletBackend,
    ellipsoid_hull_points,
)
from hoe_train.physics.config import PhysicsConfig
from hoe_train.physics.mjcf import root_pose, scene_mjcf, world_states
from hoe_train.physics.scene import Scene
from hoe_train.physics.validation_scenes import validation_scenes, verdict

G = 9.81


@pytest.fixture(scope="module")
def scenes():
    return validation_scenes()


@pytest.fixture(scope="module")
def backend():
    b = PybulletBackend()
    yield b
    b.close()


def _mujoco_pose(scene, v, t):
    import mujoco

    model = mujoco.MjModel.from_xml_string(scene_mjcf(scene))
    data = mujoco.MjData(model)
    ws = world_states(scene, v[None], t[None])
    data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = ws.qpos[0], ws.mocap_pos[0], \
        ws.mocap_quat[0]
    mujoco.mj_forward(model, data)
    return model, data


def _start(backend, scene, v, t):
    """The backend's client in the start state of one world (its private helpers: the link
    frames are not part of the rollout's result)."""
    built = backend._build(scene)
    pos, quat = root_pose(scene, v[None], t[None])
    backend._start(built, pos[0], quat[0], v[3:])
    return built


@pytest.mark.parametrize("dof", [20, 45])
def test_links_sit_where_mujoco_puts_them(scenes, backend, dof):
    """Every link's centre of mass and axes, at a perturbed pose and root translation, are
    MuJoCo's (45 DoF: three hinges per link, chained through massless links)."""
    held = scenes["palm_up"].scene
    tree = held.tree if dof == 20 else hand_tree(None, dof=45)
    rng = np.random.default_rng(0)
    v = np.concatenate((held.vartheta[:3], rng.normal(0.0, 0.2, dof)))
    scene = Scene(tree, v, np.zeros(3), held.obj, name=f"dof{dof}")
    t = np.array([0.01, -0.02, 0.005])
    built = _start(backend, scene, v, t)
    pb, c = backend._pb, backend._client
    _, data = _mujoco_pose(scene, v, t)
    links = [i for i in range(pb.getNumJoints(built.hand, physicsClientId=c))
             if pb.getDynamicsInfo(built.hand, i, physicsClientId=c)[0] > 0]
    assert len(links) == len(tree.links) - 1
    for k, i in enumerate(links, start=1):
        state = pb.getLinkState(built.hand, i, computeForwardKinematics=1, physicsClientId=c)
        rot = np.reshape(pb.getMatrixFromQuaternion(state[1]), (3, 3))
        # The MJCF carries 9 significant digits (5e-10 relative) per joint frame, chained over
        # at most four links and the root: 1e-8 of the 0.1 m hand, 1e-8 of a unit axis.
        np.testing.assert_allclose(state[0], data.xipos[k + 1], atol=1e-9)
        np.testing.assert_allclose(rot, data.ximat[k + 1].reshape(3, 3), atol=1e-8)
    np.testing.assert_array_equal(pb.getBasePositionAndOrientation(built.hand,
                                                                   physicsClientId=c)[0], t)


def test_hulls_have_no_margin(scenes, backend):
    """The distances from the hand links near the object to it are MuJoCo's (ellipsoid against
    mesh, exact): no link keeps PyBullet's default 1 mm collision margin, which its
    changeDynamics cannot remove from a link (it would put every distance 1 mm too far)."""
    import mujoco

    held = scenes["palm_up"].scene
    pb, c = backend._pb, backend._client
    rng = np.random.default_rng(1)
    diff = []
    for _ in range(3):
        v = held.vartheta + np.concatenate((np.zeros(3), rng.normal(0.0, 0.1, 20)))
        t = rng.normal(0.0, 0.003, 3)
        built = _start(backend, held, v, t)
        model, data = _mujoco_pose(held, v, t)
        obj_geom = model.body_geomadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                                                        "object")]
        links = [-1] + [i for i in range(pb.getNumJoints(built.hand, physicsClientId=c))
                        if pb.getDynamicsInfo(built.hand, i, physicsClientId=c)[0] > 0]
        for k, i in enumerate(links):
            geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM,
                                     f"{held.tree.links[k].name}_geom")
            want = mujoco.mj_geomDistance(model, data, geom, obj_geom, 0.005, None)
            if want < 0.005:
                got = pb.getClosestPoints(built.obj, built.hand, 0.01, -1, i,
                                          physicsClientId=c)
                diff.append(min(p[8] for p in got) - want)
    assert len(diff) >= 10
    # Bullet's GJK/EPA on hulls errs both ways by tens of micrometres (its approximation,
    # whatever the hull's resolution); a margin would shift every distance by +1 mm. Half
    # that margin separates the two.
    assert abs(np.median(diff)) < 5e-4, np.round(np.array(diff) * 1e3, 3)


def test_ellipsoid_hull_straddles_the_ellipsoid():
    from scipy.spatial import ConvexHull

    radii = np.array([0.03, 0.02, 0.01])
    pts = ellipsoid_hull_points(radii, (0.1, 0.0, 0.0))
    assert pts.shape == (ELLIPSOID_POINTS, 3)
    unit = ConvexHull((pts - [0.1, 0.0, 0.0]) / radii)  # the map back to the unit sphere
    outer = np.linalg.norm(unit.points, axis=1).max()
    inner = -unit.equations[:, 3].max()
    assert 1.0 < outer < 1.002 and 0.998 < inner < 1.0
    assert abs((outer - 1.0) - (1.0 - inner)) < 1e-9  # the sag split in half: 2 / (2 - s)


@pytest.fixture(scope="module")
def validation_runs(scenes, backend):
    return {k: backend.rollout([c.scene], c.scene.vartheta[None], np.zeros((1, 3)), 120)
            for k, c in scenes.items()}


def test_validation_verdicts_and_wrench(scenes, validation_runs):
    """Every validation scene keeps its expected verdict in PyBullet; a held object's resultant
    contact force balances -m g (5 %, as tests/test_physics.py asks of MuJoCo) and the torque
    about its centre of mass is small against m g L."""
    for name, c in scenes.items():
        r = validation_runs[name]
        assert not r.failed[0], name
        assert verdict(r, c.scene)[0] == c.held, name
        if c.held:
            mg = c.scene.obj.mass * G
            f = r.force[0, -20:].mean(0)
            assert np.linalg.norm(f - np.array([0.0, -mg, 0.0])) < 0.05 * mg, (name, f)
            tau = r.torque[0, -20:].mean(0)
            assert np.abs(tau).max() < 0.05 * mg * c.scene.obj.half_extent, (name, tau)
        else:
            assert r.reset[0].sum() >= 2 and (r.contacts[0] == 0).mean() > 0.5, name


def test_a_hand_started_inside_the_object_holds_it_as_pybullet_does(scenes, backend):
    """Issue 20: the pinch with its hand moved 8, 9 and 10 mm towards the object, so that it
    starts more than 3 mm inside it: PyBullet pushes the object out and holds it, and so must
    MuJoCo's default contacts (at solref (0.01, 1) they threw it out; bench/friction_agreement.py,
    RESULTS.md "contact softness")."""
    from hoe_train.physics.backend_mujoco import MujocoBackend

    sc = scenes["pinch"].scene
    toward = sc.obj.position / np.linalg.norm(sc.obj.position)
    t = sc.translation + np.array([8e-3, 9e-3, 10e-3])[:, None] * toward
    v = np.repeat(sc.vartheta[None], len(t), 0)
    for ti in t:
        _, data = _mujoco_pose(sc, sc.vartheta, ti)
        assert -min(c.dist for c in data.contact[:data.ncon]) > 3e-3
    mujoco_c = MujocoBackend(threads=1)
    for b in (backend, mujoco_c):
        r = b.rollout([sc], v, t, 120)
        assert not r.failed.any() and verdict(r, sc).all(), (b.name, r.reset.any(1))
    mujoco_c.close()


def test_momentum_balance(scenes, validation_runs):
    """m (c[t] - 2 c[t-1] + c[t-2]) / dt^2 = f(t) + m g for the object's centre of mass c, and
    I (w[t] - w[t-1]) / dt = tau(t) (objects of isotropic inertia: no gyroscopic term), every
    step from the start: the wrench read out is the impulse Bullet applied (the friction signs
    getContactPoints leaves unswapped, the points on the object), on the step it acted."""
    import torch

    from hoe_train.geometry.rotations import matrix_to_axis_angle, quaternion_to_matrix
    from hoe_train.physics.mjcf import quat_from_matrix

    dt = PhysicsConfig().timestep
    for name in ("pinch", "palm_down"):
        obj, r = scenes[name].scene.obj, validation_runs[name]
        inertia = obj.inertia[0, 0]
        np.testing.assert_allclose(obj.inertia, inertia * np.eye(3), atol=1e-12 * inertia)
        quat = np.concatenate((quat_from_matrix(obj.rotation)[None], r.obj_quat[0]))
        rot = quaternion_to_matrix(torch.as_tensor(quat)).numpy()
        com = np.concatenate(([obj.position + obj.rotation @ obj.com],
                              r.obj_pos[0] + rot[1:] @ obj.com))
        com = np.concatenate((com[:1], com))  # at rest before step 0
        acc = (com[2:] - 2 * com[1:-1] + com[:-2]) / dt**2
        # Second differences of float64 positions (0.1 m): 4 eps 0.1 m / dt^2 = 5e-12 m/s^2;
        # the solver's impulses (about m g dt) round at the same relative level.
        mg = obj.mass * G
        np.testing.assert_allclose(obj.mass * acc, r.force[0] + obj.mass * np.array([0, G, 0]),
                                   atol=1e-9 * mg)
        # The angular velocity of each step, in the scene frame, from consecutive rotations.
        turn = matrix_to_axis_angle(torch.as_tensor(
            np.einsum("tji,tjk->tik", rot[:-1], rot[1:]))).numpy()
        omega = np.concatenate((np.zeros((1, 3)), np.einsum("tij,tj->ti", rot[:-1], turn) / dt))
        np.testing.assert_allclose(inertia * np.diff(omega, axis=0) / dt, r.torque[0],
                                   atol=1e-9 * mg * obj.half_extent)


@pytest.mark.parametrize("box_first", [True, False])
def test_contact_wrench_whichever_body_bullet_puts_first(box_first):
    """A 50 g cube held by friction on a 20 degree incline, built before or after the incline
    (so the manifold holds it as its first or second body): contact_wrench's force and torque
    on it are its momentum change, friction included (getContactPoints leaves d1, d2 unswapped
    when it swaps the bodies)."""
    import pybullet as pb

    from hoe_train.physics.backend_pybullet import contact_wrench

    c = pb.connect(pb.DIRECT)
    try:
        half = 0.015
        cube = np.array([[x, y, z] for x in (-half, half) for y in (-half, half)
                         for z in (-half, half)])
        tilt = pb.getQuaternionFromEuler([np.radians(20.0), 0.0, 0.0])
        rot = np.reshape(pb.getMatrixFromQuaternion(tilt), (3, 3))

        def make(which):
            if which == "box":
                shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=cube.tolist(),
                                                physicsClientId=c)
                body = pb.createMultiBody(0.05, shape, basePosition=(rot @ [0, 0, half]).tolist(),
                                          baseOrientation=tilt, physicsClientId=c)
            else:
                shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.2, 0.2, 0.01],
                                                physicsClientId=c)
                body = pb.createMultiBody(0.0, shape, basePosition=(rot @ [0, 0, -0.01]).tolist(),
                                          baseOrientation=tilt, physicsClientId=c)
            pb.changeDynamics(body, -1, collisionMargin=0.0, linearDamping=0.0,
                              angularDamping=0.0, physicsClientId=c)
            pb.changeDynamics(body, -1, lateralFriction=0.8, physicsClientId=c)
            return body

        bodies = {k: make(k) for k in (("box", "incline") if box_first else ("incline", "box"))}
        box, incline = bodies["box"], bodies["incline"]
        g, dt, m = np.array([0.0, 0.0, -9.81]), 1.0 / 240.0, 0.05
        inertia = pb.getDynamicsInfo(box, -1, physicsClientId=c)[2][0]  # Bullet's, isotropic
        pb.setGravity(*g, physicsClientId=c)
        for _ in range(30):
            pb.stepSimulation(physicsClientId=c)
        for _ in range(5):
            pos = np.array(pb.getBasePositionAndOrientation(box, physicsClientId=c)[0])
            v0, w0 = map(np.array, pb.getBaseVelocity(box, physicsClientId=c))
            pb.stepSimulation(physicsClientId=c)
            v1, w1 = map(np.array, pb.getBaseVelocity(box, physicsClientId=c))
            n, f, tau = contact_wrench(pb.getContactPoints(box, incline, physicsClientId=c), pos)
            assert n >= 1
            # Friction carries m g sin 20 degrees along the slope: the check sees its sign.
            assert np.linalg.norm(f - f @ rot[:, 2] * rot[:, 2]) > 0.3 * m * 9.81
            # float64 velocities of O(1e-3) m/s over dt: impulses round at 1e-16 m g dt.
            np.testing.assert_allclose(m * (v1 - v0) / dt, f + m * g, atol=1e-9 * m * 9.81)
            np.testing.assert_allclose(inertia * (w1 - w0) / dt, tau,
                                       atol=1e-9 * m * 9.81 * half)
    finally:
        pb.disconnect(physicsClientId=c)


def test_friction_is_bullets_cone_whatever_the_config():
    """Bullet's friction model is fixed (its implicit cone, as the paper ran PyBullet): cone,
    impratio and noslip_iterations are listed as ignored (the contract suite checks that they
    change nothing); every ignored name is a PhysicsConfig field."""
    assert {"cone", "impratio", "noslip_iterations"} <= set(PybulletBackend.ignored_settings)
    fields = {f.name for f in dataclasses.fields(PhysicsConfig)}
    assert set(PybulletBackend.ignored_settings) <= fields
    for used in ("timestep", "gravity", "kp", "kv", "armature", "friction", "condim",
                 "iterations"):
        assert used not in PybulletBackend.ignored_settings


def test_missing_pybullet_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet", None)  # import pybullet raises ImportError
    with pytest.raises(ImportError, match=r"pip install -e \.\[hasson\]"):
        PybulletBackend()


def test_closed_backend_refuses(scenes):
    b = PybulletBackend()
    b.close()
    c = scenes["palm_up"].scene
    with pytest.raises(RuntimeError, match="used after close"):
        b.rollout([c], c.vartheta[None], np.zeros((1, 3)), 2)
    b.close()  # twice is harmless
    assert dataclasses.is_dataclass(b.config)
