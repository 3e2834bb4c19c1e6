"""Mesh-segment hand links (paper Table 3, "w/o Ellipsoids"): the MJCF, the link frames against
MuJoCo's, the default segmentation, the sampler and ``hoe-refine --links mesh`` end to end, bad
input, and (slow) mujoco-warp on the CPU against MuJoCo C."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from hoe_train.geometry.sphere import sphere_directions
from hoe_train.hand.dof import vartheta_to_theta
from hoe_train.hand.model import HandModel
from hoe_train.hand.topology import LINK_NAMES, OPENPOSE_FROM_MANO21
from hoe_train.physics.backend_mujoco import MujocoBackend
from hoe_train.physics.config import PhysicsConfig
from hoe_train.physics.link_meshes import (
    default_link_points,
    hand_keypoints,
    link_ellipsoids,
    link_frames,
    with_link_meshes,
)
from hoe_train.physics.mjcf import scene_mjcf, world_states
from hoe_train.physics.scene import Scene, scene_from_state
from hoe_train.physics.validation_scenes import validation_scenes
from hoe_train.refine.cli import main
from hoe_train.refine.config import SamplerConfig
from hoe_train.refine.io import InputError, load_scenes
from hoe_train.refine.sampler import refine

mujoco = pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def validation():
    return validation_scenes()


@pytest.fixture(scope="module")
def ell(validation):
    """The palm-up grasp of the cube C1 (a mesh object), ellipsoid links."""
    return validation["palm_up"].scene


@pytest.fixture(scope="module")
def mesh(ell):
    """The same scene with the default mesh segments."""
    return with_link_meshes(ell)


@pytest.fixture(scope="module")
def backend():
    b = MujocoBackend(threads=2)
    yield b
    b.close()


def _forward(scene, vartheta=None, translation=None):
    """The compiled model of ``scene`` and its data after mj_forward at a pose (default: the
    scene's own)."""
    v = scene.vartheta if vartheta is None else vartheta
    t = scene.translation if translation is None else translation
    model = mujoco.MjModel.from_xml_string(scene_mjcf(scene))
    data = mujoco.MjData(model)
    ws = world_states(scene, v[None], t[None])
    data.qpos[:] = ws.qpos[0]
    data.mocap_pos[:] = ws.mocap_pos[0]
    data.mocap_quat[:] = ws.mocap_quat[0]
    mujoco.mj_forward(model, data)
    return model, data


def _id(model, kind, name):
    return mujoco.mj_name2id(model, kind, name)


def _geom_world_vertices(model, data, name):
    """A mesh geom's vertices as MuJoCo stores them (re-centred on the mesh's own frame),
    placed in the world by geom_xpos / geom_xmat."""
    g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    m = model.geom_dataid[g]
    a, n = model.mesh_vertadr[m], model.mesh_vertnum[m]
    v = model.mesh_vert[a:a + n].astype(np.float64)
    return data.geom_xpos[g] + v @ data.geom_xmat[g].reshape(3, 3).T


def _explicit_points(scene, seed=0):
    """16 given segments in the scene frame at the scene's pose: jittered points on 1.05x each
    link's ellipsoid (any point sets would do)."""
    c, r, rot = link_ellipsoids(scene.tree, scene.vartheta, scene.translation)
    rng = np.random.default_rng(seed)
    d = sphere_directions(60, dtype=torch.float64).numpy()
    return [c[k] + (1.05 * r[k] * d + 2e-4 * rng.standard_normal(d.shape)) @ rot[k].T
            for k in range(16)]


def _state(seed=3):
    from hoe_train.data.grasps import sample_grasps
    from hoe_train.data.objects import catalogue

    spec = {s.id: s for s in catalogue()}["C1"]
    g = sample_grasps(torch.tensor([spec.size], dtype=torch.float64),
                      generator=torch.Generator().manual_seed(seed))
    return spec, g


# -- the model -------------------------------------------------------------------------------

def test_mjcf_has_16_hand_mesh_geoms(ell, mesh):
    assert ell.links == "ellipsoid" and ell.link_vertices is None
    assert mesh.links == "mesh" and len(mesh.link_vertices) == 16
    me, _ = _forward(ell)
    mm, _ = _forward(mesh)
    assert mm.ngeom == me.ngeom == 17 and mm.nmesh == me.nmesh + 16
    for k, name in enumerate(LINK_NAMES):
        ge = _id(me, mujoco.mjtObj.mjOBJ_GEOM, f"{name}_geom")
        gm = _id(mm, mujoco.mjtObj.mjOBJ_GEOM, f"{name}_geom")
        assert me.geom_type[ge] == mujoco.mjtGeom.mjGEOM_ELLIPSOID
        assert mm.geom_type[gm] == mujoco.mjtGeom.mjGEOM_MESH
        assert mm.geom_dataid[gm] == _id(mm, mujoco.mjtObj.mjOBJ_MESH, f"{name}_mesh")
        assert mm.mesh_vertnum[mm.geom_dataid[gm]] == len(mesh.link_vertices[k])
        assert mm.geom_bodyid[gm] == _id(mm, mujoco.mjtObj.mjOBJ_BODY, name)
        # The same contact bits, friction, solref and condim as the ellipsoid geom.
        for field in ("geom_contype", "geom_conaffinity", "geom_condim", "geom_friction",
                      "geom_solref", "geom_solimp", "geom_margin"):
            np.testing.assert_array_equal(getattr(mm, field)[gm], getattr(me, field)[ge])
        assert (mm.geom_contype[gm], mm.geom_conaffinity[gm]) == (0, 1)
    obj_e = _id(me, mujoco.mjtObj.mjOBJ_GEOM, "object_geom0")
    obj_m = _id(mm, mujoco.mjtObj.mjOBJ_GEOM, "object_geom0")
    assert (mm.geom_contype[obj_m], mm.geom_conaffinity[obj_m]) == (1, 0)
    assert mm.geom_type[obj_m] == me.geom_type[obj_e]
    # Mass and inertia of every body exactly as with ellipsoids (the palm's to the 9 digits
    # the MJCF writes).
    np.testing.assert_allclose(mm.body_mass, me.body_mass, rtol=1e-8)
    np.testing.assert_allclose(mm.body_inertia, me.body_inertia, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(mm.body_ipos, me.body_ipos, atol=1e-12)
    np.testing.assert_allclose(mm.body_iquat, me.body_iquat, atol=1e-12)
    assert (mm.nq, mm.nv, mm.nu, mm.nsensordata) == (me.nq, me.nv, me.nu, me.nsensordata)


def test_link_frames_batch_and_keypoints_are_the_hand_models(ell):
    """A batch (2, 3, D) of poses gives each pose's own frames, and the 21 keypoints are
    HandModel's 21 joints at the same pose, in the MANO+tips order."""
    rng = np.random.default_rng(4)
    v = ell.vartheta + 0.2 * rng.standard_normal((2, 3, len(ell.vartheta)))
    t = 0.02 * rng.standard_normal((2, 3, 3))
    rots, origins = link_frames(ell.tree, v, t)
    assert rots.shape == (2, 3, 16, 3, 3) and origins.shape == (2, 3, 16, 3)
    one_r, one_o = link_frames(ell.tree, v[1, 2], t[1, 2])
    # The same float64 operations per pose: equal to rounding of a 16-link product chain.
    np.testing.assert_allclose(rots[1, 2], one_r, rtol=0, atol=64 * np.finfo(float).eps)
    np.testing.assert_allclose(origins[1, 2], one_o, rtol=0, atol=64 * np.finfo(float).eps)
    keys = hand_keypoints(ell.tree, v, t)
    assert keys.shape == (2, 3, 21, 3)
    beta = torch.as_tensor(np.log(np.stack([lk.radii for lk in ell.tree.links])
                                  / HandModel().template.radii))[None]
    model = HandModel().double()
    st = model(beta.expand(6, -1, -1), vartheta_to_theta(torch.as_tensor(v.reshape(6, -1)),
                                                         ell.dof),
               translation=torch.as_tensor(t.reshape(6, 3)))
    order = np.argsort(OPENPOSE_FROM_MANO21)  # OpenPose back to the MANO+tips order
    np.testing.assert_allclose(keys.reshape(6, 21, 3), st.joints.numpy()[:, order], atol=1e-9)
    with pytest.raises(ValueError, match="translation"):
        link_frames(ell.tree, v, t[0])


def test_link_frames_are_mujocos_and_the_hand_models(ell):
    """link_frames at a pose off the estimate (fingers moved, palm turned and shifted) is
    MuJoCo's xpos / xmat after mj_forward, and HandModel's ellipsoids at the same pose."""
    rng = np.random.default_rng(1)
    v = ell.vartheta + 0.2 * rng.standard_normal(ell.vartheta.shape)
    t = np.array([0.01, -0.02, 0.03])
    rots, origins = link_frames(ell.tree, v, t)
    model, data = _forward(ell, v, t)
    for k, name in enumerate(LINK_NAMES):
        b = _id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        np.testing.assert_allclose(data.xpos[b], origins[k], atol=1e-9)
        np.testing.assert_allclose(data.xmat[b].reshape(3, 3), rots[k], atol=1e-8)
    c, r, rot = link_ellipsoids(ell.tree, v, t)
    beta = torch.as_tensor(np.log(np.stack([lk.radii for lk in ell.tree.links])
                                  / HandModel().template.radii))[None]
    st = HandModel().double()(beta, vartheta_to_theta(torch.as_tensor(v)[None], ell.dof),
                              translation=torch.as_tensor(t)[None])
    np.testing.assert_allclose(c, st.centres[0, 1:].numpy(), atol=1e-9)
    np.testing.assert_allclose(r, st.radii[0, 1:].numpy(), rtol=1e-12)
    np.testing.assert_allclose(rot, st.rotations[0, 1:].numpy(), atol=1e-9)


def test_given_segments_are_reproduced_in_the_world():
    """Given scene-frame segments come back, after MuJoCo's forward kinematics, within 1e-6 m:
    through the geoms' frames (MuJoCo re-centres each mesh) and through the bodies'."""
    spec, g = _state()
    plain = scene_from_state(g.beta[0], g.theta[0], g.phi[0], mass=spec.mass)
    pts = _explicit_points(plain)
    sc = scene_from_state(g.beta[0], g.theta[0], g.phi[0], mass=spec.mass, links="mesh",
                          link_points=pts)
    assert sc.links == "mesh"
    np.testing.assert_array_equal(sc.vartheta, plain.vartheta)
    model, data = _forward(sc)
    for k, name in enumerate(LINK_NAMES):
        np.testing.assert_allclose(_geom_world_vertices(model, data, f"{name}_geom"), pts[k],
                                   atol=1e-6)
        b = _id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        world = data.xpos[b] + sc.link_vertices[k] @ data.xmat[b].reshape(3, 3).T
        np.testing.assert_allclose(world, pts[k], atol=1e-6)


@pytest.mark.parametrize("name", ["palm_up", "pinch", "open_hand"])
def test_default_hulls_cover_the_ellipsoids(validation, name):
    """The default segments' convex hulls together contain every link ellipsoid's surface
    (within the 48-segment tessellation's chord, 0.2 mm), and each hull stays near its own
    ellipsoid (every vertex within 2.5x its scaled distance: the crease fill of a flexed
    finger), so the segmentation follows the links."""
    from scipy.spatial import ConvexHull

    s = validation[name].scene
    pts = default_link_points(s.tree, s.vartheta, s.translation)
    hulls = [ConvexHull(p) for p in pts]
    c, r, rot = link_ellipsoids(s.tree, s.vartheta, s.translation)
    d = sphere_directions(300, dtype=torch.float64).numpy()
    for k in range(16):
        x = c[k] + (r[k] * d) @ rot[k].T
        outside = np.stack([(h.equations[:, :3] @ x.T + h.equations[:, 3:]).max(0)
                            for h in hulls])  # (16, 300): > 0 outside hull i [m]
        assert outside.min(0).max() < 2e-4, (LINK_NAMES[k], outside.min(0).max())
        # Most of the ellipsoid is inside its own link's hull (half at least: where two
        # links touch, as the pinch's index and thumb tips do, the nearest-ellipsoid split
        # gives the contact region to either).
        assert (outside[k] < 2e-4).mean() > 0.5, LINK_NAMES[k]
        scaled = np.linalg.norm(((pts[k] - c[k]) @ rot[k]) / r[k], axis=1)
        assert scaled.min() > 0.95 and scaled.max() < 2.5, (LINK_NAMES[k], scaled.max())


def test_default_segments_of_scene_from_state_are_the_hand_mesh():
    """scene_from_state(links="mesh") without link_points takes the smoothed hand mesh of the
    scene's pose: every segment vertex lies on (or, in the joints' creases, outside) the hand
    ellipsoids of HandModel at that pose, never inside them."""
    spec, g = _state()
    sc = scene_from_state(g.beta[0], g.theta[0], g.phi[0], mass=spec.mass, links="mesh")
    rots, origins = link_frames(sc.tree, sc.vartheta, sc.translation)
    st = HandModel().double()(torch.as_tensor(g.beta[:1]),
                              vartheta_to_theta(torch.as_tensor(sc.vartheta)[None], sc.dof))
    c, r, rot = (x[0, 1:].numpy() for x in (st.centres, st.radii, st.rotations))
    for k in range(16):
        world = origins[k] + sc.link_vertices[k] @ rots[k].T
        scaled = np.linalg.norm(np.einsum("kji,pkj->pki", rot, world[:, None] - c[None])
                                / r[None], axis=-1)
        assert scaled.min() > 0.99  # the tessellation's facets lie just inside


# -- simulation ------------------------------------------------------------------------------

def test_rollouts_and_model_cache(ell, mesh, backend):
    """Mesh-link and ellipsoid-link scenes never share a compiled model; batched together,
    each world gets its own scene's result."""
    assert backend.model(ell) is not backend.model(mesh)
    assert backend.model(mesh).geom_type[0] == mujoco.mjtGeom.mjGEOM_MESH
    v = np.stack([ell.vartheta, mesh.vartheta, ell.vartheta, mesh.vartheta])
    t = np.zeros((4, 3))
    both = backend.rollout([ell, mesh], v, t, 40, scene_index=np.array([0, 1, 0, 1]))
    alone = [backend.rollout([s], s.vartheta[None], np.zeros((1, 3)), 40) for s in (ell, mesh)]
    assert not both.failed.any()
    for w in range(4):
        one = alone[w % 2]
        np.testing.assert_allclose(both.obj_pos[w], one.obj_pos[0], atol=1e-9)
        np.testing.assert_allclose(both.force[w], one.force[0], atol=1e-9)
    assert both.contacts[1].max() >= 4  # the mesh hand touches the cube on several links


def test_mesh_pinch_holds_the_sphere(validation, backend):
    """The thumb-index pinch of the sphere D2 with mesh links: held for 120 steps, the hand's
    force balancing the weight. (The palm-up cube grasp is not: the mesh hand, with its
    crease fill, is fatter than the ellipsoids the grasp was made for, and pushes the cube out
    twice in 120 steps.)"""
    s = with_link_meshes(validation["pinch"].scene)
    r = backend.rollout([s], s.vartheta[None], np.zeros((1, 3)), 120)
    assert not r.failed[0] and not r.reset[0].any()
    assert r.contacts[0, -1] >= 3
    mg = s.obj.mass * np.linalg.norm(PhysicsConfig().gravity)
    np.testing.assert_allclose(r.force[0, -20:].mean(0), [0.0, -mg, 0.0], atol=0.05 * mg)


def test_refine_mesh_links(mesh, backend):
    (res,) = refine([mesh], backend, SamplerConfig(iterations=2, samples=8, steps=10))
    assert np.isfinite(res.cost) and np.isfinite(res.initial_cost)
    assert res.cost <= res.initial_cost or (res.held and not res.initial_held)
    assert np.isfinite(res.history).all() and res.history.shape == (2, 3)
    assert all(np.isfinite(v) for v in res.terms.values())


def test_contact_points_name_the_mesh_links(mesh, backend):
    from hoe_train.physics.rollout import contact_points

    contacts = contact_points(backend, mesh, mesh.vartheta, np.zeros(3), 20)
    assert contacts and {c["link"] for c in contacts} <= set(LINK_NAMES)


# -- hoe-refine ------------------------------------------------------------------------------

FAST = ["--iterations", "2", "--samples", "8", "--steps", "10", "--threads", "1"]


@pytest.fixture(scope="module")
def states_json(tmp_path_factory):
    """Two states: one with the default segments, one with given ``link_points``."""
    spec, g = _state()
    entry = dict(beta=g.beta[0].tolist(), theta=g.theta[0].tolist(), phi=g.phi[0].tolist(),
                 object=dict(mesh="catalogue:C1", mass=spec.mass, friction=spec.friction,
                             rotation=g.object_rotation[0].tolist(),
                             position=g.object_centre[0].tolist()))
    plain = scene_from_state(g.beta[0], g.theta[0], g.phi[0], mass=spec.mass)
    given = dict(entry, name="given", link_points=[p.tolist() for p in _explicit_points(plain)])
    path = tmp_path_factory.mktemp("mesh_links") / "states.json"
    path.write_text(json.dumps({"scenes": [dict(entry, name="default"), given]}))
    return path


def test_cli_links_mesh(states_json, tmp_path):
    out = tmp_path / "res.json"
    assert main([str(states_json), "--out", str(out), "--links", "mesh", *FAST]) == 0
    res = json.loads(out.read_text())
    assert res["links"] == "mesh"
    assert [s["name"] for s in res["scenes"]] == ["default", "given"]
    for s in res["scenes"]:
        assert s["cost"] is not None and np.isfinite(s["cost"])
        assert s["cost"] <= s["initial_cost"] or (s["held"] and not s["initial_held"])
        assert {c["link"] for c in s["contacts"]} <= set(LINK_NAMES)


def test_load_scenes_passes_links_through(states_json):
    ell, _ = load_scenes(states_json)
    mesh, _ = load_scenes(states_json, links="mesh")
    assert [s.links for s in ell] == ["ellipsoid", "ellipsoid"]
    assert [s.links for s in mesh] == ["mesh", "mesh"]
    assert len(mesh[1].link_vertices[0]) == 60  # the given points, not the default ones
    with pytest.raises(InputError, match="links must be one of"):
        load_scenes(states_json, links="capsule")


def test_canonical_folder_takes_the_default_segments(tmp_path):
    from hoe_train.data.synth_cli import write_synthetic

    data = tmp_path / "synth"
    write_synthetic(data, 2, seed=2, batch_size=2, progress=False)
    scenes, _ = load_scenes(data, links="mesh", limit=1)
    (sc,) = scenes
    assert sc.links == "mesh"
    want = default_link_points(sc.tree, sc.vartheta, sc.translation)
    rots, origins = link_frames(sc.tree, sc.vartheta, sc.translation)
    for k in range(16):
        np.testing.assert_allclose(origins[k] + sc.link_vertices[k] @ rots[k].T, want[k],
                                   atol=1e-12)
    out = tmp_path / "res.json"
    assert main([str(data), "--out", str(out), "--links", "mesh", *FAST, "--limit", "1"]) == 0
    assert json.loads(out.read_text())["links"] == "mesh"


def test_cli_bad_link_points_are_named(states_json, tmp_path, capsys):
    data = json.loads(states_json.read_text())
    data["scenes"][1]["link_points"][7] = [[0.0, 0.0, float("nan")]] * 5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    out = tmp_path / "res.json"
    assert main([str(bad), "--out", str(out), "--links", "mesh", *FAST]) == 2
    err = capsys.readouterr().err
    assert "scene 'given' (index 1)" in err and "link 7 (pinky1)" in err and "NaN" in err
    assert not out.exists()


# -- bad input -------------------------------------------------------------------------------

def test_bad_link_points_are_named():
    spec, g = _state()
    args = (g.beta[0], g.theta[0], g.phi[0])
    plain = scene_from_state(*args)
    pts = _explicit_points(plain)

    def bad(points, match):
        with pytest.raises(ValueError, match=match):
            scene_from_state(*args, links="mesh", link_points=points)

    bad(pts[:15], r"expected 16 segments, one per hand link .*got 15")
    bad(pts[:3] + [pts[3][:, :2]] + pts[4:], r"link 3 \(index3\): expected a \(V, 3\) point "
                                            r"array \[m\], got shape \(60, 2\)")
    nan = [p.copy() for p in pts]
    nan[5][4, 1] = np.nan
    bad(nan, r"link 5 \(middle2\): expected finite points, 1 of 60 contain NaN")
    bad([pts[0][:3]] + pts[1:], r"link 0 \(palm\): the segment has 3 points, needs at least 4")
    flat = [p.copy() for p in pts]
    flat[15][:, 2] = 0.01  # every point on the plane z = 1 cm
    bad(flat, r"link 15 \(thumb3\): the segment is flat")
    bad("points", "expected a sequence of 16")
    with pytest.raises(ValueError, match="links must be one of"):
        scene_from_state(*args, links="capsule")
    with pytest.raises(ValueError, match="link_points given but links='ellipsoid'"):
        scene_from_state(*args, link_points=pts)
    with pytest.raises(ValueError, match=r"link_vertices: link 2 \(index2\)"):
        Scene(plain.tree, plain.vartheta, plain.translation, plain.obj,
              link_vertices=pts[:2] + [np.zeros((2, 3))] + pts[3:])
    # Equal-sized segments may come as one (16, V, 3) array.
    sc = scene_from_state(*args, links="mesh", link_points=np.stack(pts))
    assert len(sc.link_vertices) == 16


def test_replace_keeps_link_vertices(mesh):
    """The sampler replaces a scene's vartheta: the link-frame vertices travel with it."""
    moved = dataclasses.replace(mesh, vartheta=mesh.vartheta + 0.01)
    assert moved.links == "mesh"
    for a, b in zip(moved.link_vertices, mesh.link_vertices, strict=True):
        np.testing.assert_array_equal(a, b)


# -- mujoco-warp on the CPU ------------------------------------------------------------------

@pytest.mark.slow
def test_warp_cpu_mesh_links(ell, mesh):
    """mujoco-warp (Warp's CPU device) compiles the mesh-link scene, agrees with MuJoCo C on
    a held grasp, and runs ellipsoid and mesh scenes of one batch as separate groups."""
    from hoe_train.physics.backend_warp import WarpBackend

    rng = np.random.default_rng(0)
    v = np.tile(mesh.vartheta, (4, 1))
    v[1:, 3:] += 0.02 * rng.standard_normal((3, mesh.dof))
    t = np.zeros((4, 3))
    warp = WarpBackend(device="cpu")
    try:
        got = warp.rollout([mesh], v, t, 40)
        assert warp._compiled(mesh).nconmax == 64  # up to 4 contacts per mesh-mesh pair
        assert warp._compiled(ell).signature != warp._compiled(mesh).signature
        mixed = warp.rollout([ell, mesh], np.concatenate((v[:2], v[:2])), np.zeros((4, 3)), 40,
                             scene_index=np.array([0, 0, 1, 1]))
        alone = warp.rollout([mesh], v[:2], t[:2], 40)
    finally:
        warp.close()
    ref = MujocoBackend(threads=2).rollout([mesh], v, t, 40)
    assert not got.failed.any() and not ref.failed.any()
    np.testing.assert_array_equal(got.reset, ref.reset)
    assert np.abs(got.contacts - ref.contacts)[:, -10:].max() <= 2
    mg = mesh.obj.mass * np.linalg.norm(PhysicsConfig().gravity)
    np.testing.assert_allclose(got.force[:, -10:].mean(1), ref.force[:, -10:].mean(1),
                               atol=0.05 * mg)
    for w in range(4):
        if not ref.reset[w].any():
            assert np.abs(got.obj_pos[w] - ref.obj_pos[w]).max() < 1e-3
    np.testing.assert_allclose(mixed.obj_pos[2:], alone.obj_pos, atol=1e-6)
