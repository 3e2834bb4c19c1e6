"""Synthetic grasps: deterministic, within limits, barely penetrating, in contact (with the
object's collision geometry: its mesh's convex parts, or an ellipsoid of a bare size), and their
ground truth phi reproduces the object ellipsoid through S(beta, theta, phi)."""

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

from hoe_train.data.grasps import GraspConfig, grasp_objects, sample_grasps
from hoe_train.data.objects import ObjectSpec, catalogue, object_mesh
from hoe_train.geometry import ellipsoid_matrix, sphere_directions
from hoe_train.hand import HandModel, joint_limits
from hoe_train.physics.decompose import collision_parts

SIZES = torch.tensor([[0.05, 0.05, 0.05], [0.066, 0.066, 0.066], [0.03, 0.058, 0.245],
                      [0.152, 0.152, 0.02], [0.049, 0.049, 0.077], [0.023, 0.023, 0.075]] * 4,
                     dtype=torch.float64)


@pytest.fixture(scope="module")
def grasps():
    return sample_grasps(SIZES, generator=torch.Generator().manual_seed(0))


def test_deterministic_for_a_seed(grasps):
    again = sample_grasps(SIZES, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again.vartheta, grasps.vartheta, rtol=0, atol=0)
    other = sample_grasps(SIZES, generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(other.vartheta, grasps.vartheta)


def _hull_values(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """max over the faces of the hull of ``vertices`` of n . x + offset, for points (..., 3):
    minus the exact depth inside the hull, a lower bound of the distance outside (qhull,
    independent of the sampler's support-function test)."""
    eq = ConvexHull(vertices).equations
    return (points @ eq[:, :3].T + eq[:, 3]).max(-1)


def _surface(grasps, n_dirs: int = 200) -> np.ndarray:
    """(N, 16, P, 3) points on the hand's ellipsoids, in the object frames [m]."""
    state = HandModel()(grasps.beta, grasps.theta)
    u = sphere_directions(n_dirs, dtype=torch.float64)
    pts = (state.centres[:, 1:, None] + (u * state.radii[:, 1:, None])
           @ state.rotations[:, 1:].transpose(-1, -2))
    local = (pts - grasps.object_centre[:, None, None]) @ grasps.object_rotation[:, None]
    return local.numpy()


_FINGER_SEGMENTS = (3, 6, 9, 12, 15, 2, 5, 8, 11)  # distal and middle segments (MANO links)


def _check_depth_and_contact(grasps, hulls) -> None:
    """No sampled hand point deeper in its object's hull than max_penetration (the sampler's
    bound is of the whole segment), and two finger segments or more within 2 mm of it in most
    grasps (those that close on the object)."""
    values = np.stack([_hull_values(p, v) for p, v in zip(_surface(grasps), hulls, strict=True)])
    assert -values.min() <= GraspConfig().max_penetration + 1e-9
    touching = values[:, list(_FINGER_SEGMENTS)].min(-1) < 0.002
    assert (touching.sum(-1) >= 2).mean() > 0.8


def _ellipsoid_hull(size) -> np.ndarray:
    spec = ObjectSpec("e", "procedural", "ellipsoid", tuple(size), 1.0, 0.5, "procedural")
    return np.asarray(object_mesh(spec).vertices)


def test_limits_penetration_and_contact(grasps):
    lo, hi = joint_limits(20, dtype=torch.float64)
    assert (grasps.vartheta[:, 3:] >= lo[3:]).all() and (grasps.vartheta[:, 3:] <= hi[3:]).all()
    assert (grasps.vartheta[:, :3] == 0).all()  # palm frame: no root rotation
    assert grasps.penetration.max() <= GraspConfig().max_penetration
    # recompute the depth independently, and check that fingers do reach the object
    _check_depth_and_contact(grasps, [_ellipsoid_hull(s) for s in SIZES.numpy()])


@pytest.fixture(scope="module")
def mesh_grasps():
    """Grasps of catalogue objects whose hull is far from their ellipsoid (cube, column, cone,
    prism, disk, capsule), closed on their collision geometry."""
    specs = {s.id: s for s in catalogue(40, seed=0)}
    ids = ["C0", "F4", "A1", "B0", "E0", "proc_capsule_0006"] * 3
    meshes = [object_mesh(specs[i]) for i in ids]
    geom = grasp_objects([collision_parts(m) for m in meshes], [specs[i].size for i in ids])
    return sample_grasps(geom, generator=torch.Generator().manual_seed(2)), meshes


def test_grasps_close_on_the_collision_geometry(mesh_grasps):
    """Issue 20: the fingers closed on the object's ellipsoid while physics collides with its
    mesh, so a cube's corners went into the fingers (and the fingers floated above a column's
    flat ends). Depth and contact are measured against each mesh's hull."""
    grasps, meshes = mesh_grasps
    _check_depth_and_contact(grasps, [np.asarray(m.vertices) for m in meshes])
    # and the object lies against the palm: never in it (the gap test is a lower bound of the
    # distance), at most the largest gap plus the test's slack away. The slack is largest for
    # the flat palm (radii up to some 60 and 12 mm) against a corner, tested along a uniform
    # direction up to 0.18 rad off: |B n| grows by (60^2 - 12^2) / (2 x 12) mm x 0.18^2 = 4.7 mm
    palm = np.stack([_hull_values(p[0], np.asarray(m.vertices))
                     for p, m in zip(_surface(grasps), meshes, strict=True)]).min(-1)
    assert (palm >= 0).all() and (palm <= GraspConfig().gap[1] + 0.0047).all(), palm


def test_gap_is_the_distance_for_a_face_and_a_bound_elsewhere():
    """The support-function gap of a hand segment to a box equals the exact distance when a
    face is nearest, and is a lower bound of it (within the uniform directions' spacing) when
    an edge or corner is."""
    from hoe_train.data import grasps as g
    from hoe_train.hand.model import EllipsoidState

    box = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * 0.02
    geom = grasp_objects([(box,)], directions=g.GraspConfig.directions)
    # a sphere segment of radius 5 mm at points in front of a face, an edge and a corner
    centres = torch.tensor([[0.0, 0.0, 0.03], [0.025, 0.0, 0.025], [0.024, 0.024, 0.024],
                            [0.0, 0.0, 0.022]], dtype=torch.float64)
    n = len(centres)
    state = EllipsoidState(centres[:, None], torch.full((n, 1, 3), 0.005, dtype=torch.float64),
                           torch.eye(3, dtype=torch.float64).expand(n, 1, 3, 3), None)
    obj = (torch.zeros(n, 3, dtype=torch.float64),
           torch.eye(3, dtype=torch.float64).expand(n, 3, 3))
    gaps = g._gaps(state, torch.tensor([0]), obj, geom.take([0] * n))[:, 0].numpy()
    c = centres.numpy()
    true = np.linalg.norm(np.clip(np.abs(c) - 0.02, 0, None), axis=1) - 0.005
    true[3] = 0.022 - 0.02 - 0.005  # overlapping a face by 3 mm
    # float64 products of a few terms of 0.03 m: some 1e-17 m
    np.testing.assert_allclose(gaps[[0, 3]], true[[0, 3]], atol=1e-15)
    assert (gaps[1:3] <= true[1:3] + 1e-15).all()
    # 128 uniform directions: about 0.31 rad apart, so an edge or corner gap is within
    # (1 - cos 0.31) of the centre's distance to it (some 0.5 mm here)
    assert (gaps[1:3] >= true[1:3] - (1 - np.cos(0.31)) * 0.0075).all()


def test_phi_reproduces_the_object_ellipsoid(grasps):
    s = HandModel()(grasps.beta, grasps.theta, grasps.phi)
    torch.testing.assert_close(s.centres[:, 0], grasps.object_centre)
    torch.testing.assert_close(ellipsoid_matrix(s.radii[:, 0], s.rotations[:, 0]),
                               ellipsoid_matrix(grasps.object_radii, grasps.object_rotation))


def test_bad_sizes_and_exhausted_rounds():
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match=r"object_sizes must be \(N, 3\)"):
        sample_grasps(torch.zeros(2, 3), generator=gen)
    with pytest.raises(RuntimeError, match="still exceed max_penetration"):
        sample_grasps(SIZES[:4], generator=gen,
                      config=GraspConfig(max_penetration=-1.0, max_rounds=2))
    with pytest.raises(ValueError, match="object 1 part 0 .* has no volume"):
        grasp_objects([(np.vstack((np.zeros(3), np.eye(3))) * 0.01,), (np.zeros((4, 3)),)])


def test_retries_keep_each_samples_object_and_pass(monkeypatch):
    """Rejected samples are redrawn as several candidates each; the one kept is a passing
    candidate of the same sample (its own object), and the wide retry rounds need no more rounds
    than one candidate each."""
    from hoe_train.data import grasps as grasps_mod

    sizes = torch.linspace(0.03, 0.09, 48, dtype=torch.float64)[:, None].repeat(1, 3)
    sizes[:, 2] *= 1.5  # distinct objects per row
    cfg = GraspConfig(max_penetration=0.0035)  # strict: 4 of 48 rejected in round one
    rounds = {}

    def run(config, key):
        original = grasps_mod._one_round
        rounds[key] = []

        def counted(n, *a, **kw):
            rounds[key].append(n)
            return original(n, *a, **kw)

        monkeypatch.setattr(grasps_mod, "_one_round", counted)
        out = sample_grasps(sizes, generator=torch.Generator().manual_seed(3), config=config)
        monkeypatch.setattr(grasps_mod, "_one_round", original)
        return out

    g = run(cfg, "wide")
    torch.testing.assert_close(g.object_radii, sizes / 2, rtol=0, atol=0)
    assert g.penetration.max() <= 0.0035
    s = HandModel()(g.beta, g.theta, g.phi)  # each row's phi still describes its own object
    torch.testing.assert_close(ellipsoid_matrix(s.radii[:, 0], s.rotations[:, 0]),
                               ellipsoid_matrix(g.object_radii, g.object_rotation))
    run(GraspConfig(max_penetration=0.0035, retry_candidates=1), "narrow")
    # the same first round (same draws); then several candidates per rejected sample
    assert rounds["wide"][0] == rounds["narrow"][0] == len(sizes)
    assert rounds["wide"][1] >= 2 * rounds["narrow"][1] > 0
    assert len(rounds["wide"]) <= len(rounds["narrow"])
    with pytest.raises(ValueError, match="retry_share"):
        GraspConfig(retry_share=0.0)
