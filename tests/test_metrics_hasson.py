"""Disp. (Hasson): obman_train's simulation displacement on PyBullet (hoe_train.metrics.hasson).

pybullet is in the ``dev`` extra: where it is missing these tests fail with the ImportError that
names ``pip install -e .[hasson]``, they are not skipped.
"""

import math
import os
import re
import sys
import tempfile

import numpy as np
import pytest
import trimesh

from hoe_train.metrics import hasson as H
from hoe_train.metrics import hasson_displacement, hasson_simulation, require_pybullet

EPS = np.finfo(np.float64).eps  # PyBullet's wheels build Bullet in double precision
G = H.GRAVITY[1]  # [m/s^2] along +Y of the camera frame (down)
DT = H.TIMESTEP
# btMultiBody's default linear damping, the float literal 0.04f of its constructor; PyBullet's
# createMultiBody keeps it and obman_train does not change it.
DAMPING = float(np.float32(0.04))


@pytest.fixture(scope="module")
def pb():
    return require_pybullet()  # ImportError "... pip install -e .[hasson]" where missing


def _box(size, centre) -> trimesh.Trimesh:
    box = trimesh.creation.box(size)
    box.apply_translation(centre)
    return box


# A 40 cm plate 1 cm thick whose top face is y = 0 (+Y is down), 50 cm in front of the camera,
# and a 5 x 4 x 3 cm box whose bottom face rests on it.
PLATE = _box((0.4, 0.01, 0.4), (0.0, 0.005, 0.5))
BOX = _box((0.05, 0.04, 0.03), (0.01, -0.02, 0.5))


def damped_fall(n: int) -> float:
    """Free-fall distance [m] after n steps of Bullet's btMultiBody integrator: the velocity
    first, with the base's damping acceleration -(k + k |v|) v (computeAccelerations...MultiDof,
    DAMPING_K1_LINEAR = DAMPING_K2_LINEAR = k), then the position with the new velocity
    (semi-implicit Euler). With k = 0 this is g dt^2 n (n + 1) / 2, the continuous 0.5 g t^2
    times (n + 1) / n."""
    x = v = 0.0
    for _ in range(n):
        v = v + (G - (DAMPING + DAMPING * abs(v)) * v) * DT
        x = x + v * DT
    return x


def test_an_object_between_two_walls_of_one_concave_hand_falls_freely(pb):
    # The hand is one mesh of two walls 7 cm either side of the object: as the concave triangle
    # mesh of the protocol it never touches the object, as a convex hull it would enclose it.
    walls = trimesh.util.concatenate([_box((0.01, 0.3, 0.2), (x, 0.05, 0.5))
                                      for x in (-0.1, 0.1)])
    r = hasson_simulation(walls.vertices, walls.faces, BOX.vertices, BOX.faces)
    assert not r.failed and r.contacts == 0
    expect = damped_fall(H.STEPS)
    # Each of the 35 steps rounds the velocity and the position a few times (a few ulp of the
    # position's magnitude), and the final difference with the centre once more.
    tol = 4 * (H.STEPS + 1) * EPS * (np.abs(r.centre).max() + expect)
    assert abs(r.displacement_m - expect) <= tol
    np.testing.assert_allclose(r.final_centre - r.centre, [0.0, expect, 0.0], rtol=0, atol=tol)
    # Not the 35 undamped steps, nor 34 or 36 damped ones: each is millimetres away.
    for other in (G * DT * DT * H.STEPS * (H.STEPS + 1) / 2, damped_fall(34), damped_fall(36)):
        assert abs(r.displacement_m - other) > 1e-4
    assert r.displacement_mm == pytest.approx(r.displacement_m * 1e3)


def test_an_object_resting_on_a_flat_static_hand_stays_within_its_contact_slack(pb, tmp_path):
    d = hasson_displacement(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces)
    # The slack, from what the engine was given: the object is pushed out until its V-HACD
    # hull, grown by both collision margins, rests on the plate. The hull reaches past the mesh
    # by less than one voxel diagonal (V-HACD's grid, its log's "dim" cells over the longest
    # side); each step the object may sink g dt^2 before the contact acts.
    client = pb.connect(pb.DIRECT)
    try:
        hand, obj, _ = H._build(pb, client, (PLATE.vertices, PLATE.faces),
                                (BOX.vertices, BOX.faces), tmp_path)
        margins = sum(pb.getDynamicsInfo(b, -1, physicsClientId=client)[11] for b in (hand, obj))
    finally:
        pb.disconnect(physicsClientId=client)
    dim = int(re.search(r"dim = (\d+)", (tmp_path / "vhacd_log.txt").read_text()).group(1))
    voxel = math.sqrt(3) * BOX.extents.max() / dim
    slack = voxel + margins + G * DT * DT
    assert 0 <= d <= slack, (d, slack)
    assert slack < damped_fall(H.STEPS) / 20  # far from the 10.7 cm it would fall unheld


def test_the_protocol_is_what_pybullet_reports(pb, tmp_path):
    client = pb.connect(pb.DIRECT)
    try:
        hand, obj, centre = H._build(pb, client, (PLATE.vertices, PLATE.faces),
                                     (BOX.vertices, BOX.faces), tmp_path)
        par = pb.getPhysicsEngineParameters(physicsClientId=client)
        assert par["fixedTimeStep"] == 1 / 240 and par["numSolverIterations"] == 150
        assert (par["gravityAccelerationX"], par["gravityAccelerationY"],
                par["gravityAccelerationZ"]) == (0.0, 9.8, 0.0)
        info = {b: pb.getDynamicsInfo(b, -1, physicsClientId=client) for b in (hand, obj)}
        # (mass, lateral friction, ..., restitution at 5)
        assert (info[hand][0], info[hand][1], info[hand][5]) == (0.0, 3.0, 0.0)
        assert (info[obj][0], info[obj][1], info[obj][5]) == (1.0, 3.0, 0.5)
        assert info[obj][3] == (0.0, 0.0, 0.0)  # the centre of mass is the base ...
        pos = pb.getBasePositionAndOrientation(obj, physicsClientId=client)[0]
        np.testing.assert_array_equal(pos, BOX.vertices.mean(axis=0))  # ... the vertex mean
        np.testing.assert_array_equal(centre, BOX.vertices.mean(axis=0))
        for b in (hand, obj):
            assert pb.getCollisionShapeData(b, -1, physicsClientId=client)[0][2] == pb.GEOM_MESH
    finally:
        pb.disconnect(physicsClientId=client)
    # V-HACD ran with obman_train's parameters (its log echoes them).
    log = (tmp_path / "vhacd_log.txt").read_text()
    names = {"resolution": "resolution", "concavity": "max. concavity",
             "planeDownsampling": "plane down-sampling",
             "convexhullDownsampling": "convex-hull down-sampling", "alpha": "alpha",
             "beta": "beta", "pca": "pca", "mode": "mode",
             "maxNumVerticesPerCH": "max. vertices per convex-hull",
             "minVolumePerCH": "min. volume to add vertices to convex-hulls"}
    assert set(names) == set(H.VHACD)
    for key, label in names.items():
        got = re.search(rf"^\s*{re.escape(label)}\s+(\S+)\s*$", log, re.M)
        assert got and float(got.group(1)) == H.VHACD[key], key
    assert (H.VHACD["resolution"], H.VHACD["concavity"], H.VHACD["maxNumVerticesPerCH"]) == \
        (1000, 0.001, 64)
    assert H.STEPS == 35


def _spy_tmp(monkeypatch, tmp_path, pb):
    """Temporary files under tmp_path/tmp; the folders seen while V-HACD runs; the clients."""
    root = tmp_path / "tmp"
    root.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(root))
    seen, clients = [], []
    vhacd, connect = pb.vhacd, pb.connect

    def spy_vhacd(*args, **kw):
        seen.extend(os.listdir(root))
        return vhacd(*args, **kw)

    def spy_connect(*args, **kw):
        clients.append(connect(*args, **kw))
        return clients[-1]

    monkeypatch.setattr(pb, "vhacd", spy_vhacd)
    monkeypatch.setattr(pb, "connect", spy_connect)
    return root, seen, clients


def test_the_temporary_folder_is_removed_on_success_and_on_error(pb, tmp_path, monkeypatch,
                                                                 capfd):
    root, seen, clients = _spy_tmp(monkeypatch, tmp_path, pb)
    hasson_displacement(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces)
    assert len(seen) == 1 and seen[0].startswith("hoe_hasson_")  # V-HACD worked in it ...
    assert os.listdir(root) == []  # ... and it is gone
    assert "V-HACD" not in capfd.readouterr().out  # its console output went there too

    def boom(*args, **kw):
        raise RuntimeError("boom")

    monkeypatch.setattr(pb, "stepSimulation", boom)
    with pytest.raises(RuntimeError, match="boom"):
        hasson_displacement(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces)
    assert len(seen) == 2 and os.listdir(root) == []
    assert not pb.getConnectionInfo(physicsClientId=clients[-1])["isConnected"]


def test_a_failed_decomposition_is_nan_and_flagged(pb, tmp_path, monkeypatch):
    root, _, _ = _spy_tmp(monkeypatch, tmp_path, pb)
    monkeypatch.setattr(pb, "vhacd", lambda *args, **kw: None)  # writes no hull
    r = hasson_simulation(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces)
    assert r.failed and math.isnan(r.displacement_m) and "V-HACD" in r.reason
    assert np.isnan(r.final_centre).all()
    assert math.isnan(hasson_displacement(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces))
    # GraspTTA's convention: a failure scores 0.10 m.
    assert hasson_displacement(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces,
                               failure_value_m=0.1) == 0.1
    assert os.listdir(root) == []


def test_bad_meshes_name_the_argument():
    v, f = BOX.vertices, BOX.faces
    nan = v.copy()
    nan[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"obj_vertices: 1 non-finite vertices \(first at row 3"):
        hasson_displacement(PLATE.vertices, PLATE.faces, nan, f)
    with pytest.raises(ValueError, match="hand_faces: no faces"):
        hasson_displacement(PLATE.vertices, np.zeros((0, 3), int), v, f)
    with pytest.raises(ValueError, match="obj_faces: no faces"):
        hasson_displacement(PLATE.vertices, PLATE.faces, v, [])
    with pytest.raises(ValueError, match=r"obj_faces: vertex indices must lie in \[0, 8\)"):
        hasson_displacement(PLATE.vertices, PLATE.faces, v, f + 1)
    with pytest.raises(ValueError, match="hand_faces: expected an integer array"):
        hasson_displacement(PLATE.vertices, PLATE.faces.astype(float), v, f)
    with pytest.raises(ValueError, match=r"hand_vertices: expected shape \(V, 3\)"):
        hasson_displacement(PLATE.vertices[:, :2], PLATE.faces, v, f)
    with pytest.raises(ValueError, match="obj_vertices: all 8 vertices coincide"):
        hasson_displacement(PLATE.vertices, PLATE.faces, np.zeros((8, 3)), f)
    with pytest.raises(ValueError, match="failure_value_m"):
        hasson_displacement(PLATE.vertices, PLATE.faces, v, f, failure_value_m=-1.0)


def test_a_missing_pybullet_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet", None)  # import pybullet -> ImportError
    with pytest.raises(ImportError, match=re.escape("pip install -e .[hasson]")):
        hasson_displacement(PLATE.vertices, PLATE.faces, BOX.vertices, BOX.faces)
