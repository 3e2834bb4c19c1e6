"""Mesh segments to OBB ellipsoids, and the 24-fold ambiguity of (radii, rotation)."""

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from hoe_train.geometry import axis_angle_to_matrix, ellipsoid_matrix, rotation_angle
from hoe_train.geometry.fitting import (
    disambiguate_axes,
    equivalent_axes,
    fit_obb_ellipsoid,
    fit_segments,
)
from hoe_train.geometry.meshing import ellipsoids_to_mesh


def _errors(fit, truth):
    """(max relative radius error, angle [deg]) after matching the fit's axes to the truth's."""
    r, R = disambiguate_axes(*(torch.as_tensor(a) for a in (fit[1], fit[2], truth[1], truth[2])))
    rel = np.abs(r.numpy() / truth[1] - 1).max()
    return rel, math.degrees(rotation_angle(R, torch.as_tensor(truth[2])).item())


def _ellipsoid(seed):
    """Random centre [m], distinct radii (axis ratios 1.5 to 2, in random order), rotation."""
    rng = np.random.default_rng(seed)
    ratios = np.cumprod([1.0, *rng.uniform(1.5, 2.0, 2)])
    r = rng.permutation(0.006 * rng.uniform(0.8, 1.2) * ratios)
    return rng.normal(size=3) * 0.05, r, Rotation.random(random_state=seed).as_matrix()


@pytest.mark.parametrize("refine", [False, True])
def test_box_corners_give_the_box_exactly(refine):
    c, r, R = _ellipsoid(0)
    box = trimesh.creation.box(extents=2 * r, transform=np.vstack((np.hstack((R, c[:, None])),
                                                                   [0, 0, 0, 1])))
    fit = fit_obb_ellipsoid(torch.tensor(box.vertices, dtype=torch.float32), refine=refine)
    assert all(a.dtype == np.float64 for a in fit)
    np.testing.assert_allclose(fit[0], c, atol=1e-6)
    assert np.linalg.det(fit[2]) == pytest.approx(1.0)
    assert np.all(np.diff(fit[1]) > 0)  # ascending
    rel, ang = _errors(fit, (c, r, R))
    assert rel < 1e-5 and ang < 1e-3


@pytest.mark.parametrize("refine", [False, True])
def test_box_is_tight_and_rotation_proper_for_any_cloud(refine):
    rng = np.random.default_rng(7)
    for _ in range(16):
        pts = rng.normal(size=(60, 3)) * rng.uniform(0.005, 0.05, 3) + rng.normal(size=3)
        c, r, R = fit_obb_ellipsoid(pts, refine=refine)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        local = (pts - c) @ R  # box coordinates: every point inside, touching all six faces
        np.testing.assert_allclose(local.max(0), r, atol=1e-12)
        np.testing.assert_allclose(local.min(0), -r, atol=1e-12)


# Settings: 128 segments / voxel min(r) / 10. The minimum-volume box of a tessellated
# ellipsoid is itself tilted by the tessellation (1.5 deg at 128 segments, 4 deg at 48 for
# these ratios), and near-round ellipsoids are ill-conditioned (at ratios 1.15 even 128
# segments give 2 deg), hence ratios >= 1.5 here.
@pytest.mark.parametrize("seed", range(4))
def test_roundtrip_through_manifold_mesh(seed):
    c, r, R = _ellipsoid(seed)
    mesh = ellipsoids_to_mesh(c[None], r[None], R[None], segments=128)
    fit = fit_obb_ellipsoid(mesh.vertices)
    np.testing.assert_allclose(fit[0], c, atol=1e-6)
    rel, ang = _errors(fit, (c, r, R))
    assert rel < 0.02 and ang < 2.0


@pytest.mark.parametrize("seed", range(2))
def test_roundtrip_through_marching_cubes_mesh(seed):
    c, r, R = _ellipsoid(10 + seed)
    mesh = ellipsoids_to_mesh(c[None], r[None], R[None], method="marching_cubes",
                              voxel=r.min() / 10)
    fit = fit_obb_ellipsoid(mesh.vertices)
    np.testing.assert_allclose(fit[0], c, atol=r.min() / 20)
    rel, ang = _errors(fit, (c, r, R))
    assert rel < 0.02 and ang < 2.0


def test_refinement_never_enlarges_the_box():
    c, r, R = _ellipsoid(5)
    r = np.array([0.01, 0.0115, 0.0132])  # near-round: trimesh's face-flush search is poor here
    pts = ellipsoids_to_mesh(c[None], r[None], R[None]).vertices
    coarse, fine = fit_obb_ellipsoid(pts, refine=False), fit_obb_ellipsoid(pts)
    assert np.prod(fine[1]) <= np.prod(coarse[1]) * (1 + 1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_paper_example_is_resolved_by_the_template(dtype):
    # A((a, b, c), 0) = A((b, a, c), (0, 0, pi/2)) (paper Sec. 3.1).
    a, b, c = 0.03, 0.02, 0.01
    r_in = torch.tensor([b, a, c], dtype=dtype)
    rot_in = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=dtype))
    ref_r, ref_rot = torch.tensor([a, b, c], dtype=dtype), torch.eye(3, dtype=dtype)
    torch.testing.assert_close(ellipsoid_matrix(r_in, rot_in), ellipsoid_matrix(ref_r, ref_rot))
    r_out, rot_out = disambiguate_axes(r_in, rot_in, ref_r, ref_rot)
    assert r_out.dtype == rot_out.dtype == dtype
    torch.testing.assert_close(r_out, ref_r)
    torch.testing.assert_close(rot_out, ref_rot, atol=1e-6, rtol=0)


def test_equivalent_axes_are_the_24_proper_signed_permutations():
    q = equivalent_axes()
    assert q.shape == (24, 3, 3) and q.dtype == torch.float64
    torch.testing.assert_close(q[0], torch.eye(3, dtype=torch.float64))
    assert len({tuple(m.flatten().tolist()) for m in q}) == 24
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(q.transpose(-1, -2) @ q, eye.expand(24, 3, 3))
    torch.testing.assert_close(torch.linalg.det(q), torch.ones(24, dtype=torch.float64))
    r = torch.tensor([0.01, 0.02, 0.035], dtype=torch.float64)
    rot = axis_angle_to_matrix(torch.tensor([0.3, -1.0, 0.7], dtype=torch.float64))
    r_eq = ((q * q).transpose(-1, -2) @ r[:, None])[..., 0]  # r'_k = r_perm(k)
    a_ref = ellipsoid_matrix(r, rot)
    torch.testing.assert_close(ellipsoid_matrix(r_eq, rot @ q), a_ref.expand(24, 3, 3))


def test_disambiguate_undoes_random_relabelling_batched(gen):
    n = 64
    r = 0.005 + 0.03 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    rot = axis_angle_to_matrix(torch.randn(n, 3, generator=gen, dtype=torch.float64))
    q = equivalent_axes()[torch.randint(0, 24, (n,), generator=gen)]
    r_s, rot_s = ((q * q).transpose(-1, -2) @ r[..., None])[..., 0], rot @ q
    for dtype in (torch.float64, torch.float32):
        args = (t.to(dtype) for t in (r_s, rot_s, r, rot))
        r_out, rot_out = disambiguate_axes(*args)
        torch.testing.assert_close(r_out, r.to(dtype))
        torch.testing.assert_close(rot_out, rot.to(dtype), atol=1e-5, rtol=0)
        a_ref = ellipsoid_matrix(r_s, rot_s)  # float64, the scrambled description
        a_err = (ellipsoid_matrix(r_out, rot_out).double() - a_ref).abs().amax((-1, -2))
        assert (a_err <= 1e-5 * a_ref.abs().amax((-1, -2))).all()
    # one template broadcast against the whole batch
    r_out, _ = disambiguate_axes(r_s, rot_s, r[0], rot[0])
    assert r_out.shape == (n, 3)


def test_fit_segments_returns_each_labelled_ellipsoid():
    truth = [_ellipsoid(20), _ellipsoid(21)]
    meshes = [ellipsoids_to_mesh(c[None], r[None], R[None], segments=128) for c, r, R in truth]
    verts = np.concatenate([m.vertices for m in meshes])
    labels = np.repeat([1, 0], [len(m.vertices) for m in meshes])  # label 1 listed first
    c, r, R = fit_segments(torch.tensor(verts), torch.tensor(labels), 2)
    assert c.shape == (2, 3) and r.shape == (2, 3) and R.shape == (2, 3, 3)
    for k, t in zip((1, 0), truth, strict=True):
        np.testing.assert_allclose(c[k], t[0], atol=1e-6)
        rel, ang = _errors((c[k], r[k], R[k]), t)
        assert rel < 0.02 and ang < 2.0


def test_fitting_errors_name_the_label_or_count():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="got 3 points"):
        fit_obb_ellipsoid(rng.normal(size=(3, 3)))
    flat = np.column_stack((rng.normal(size=(50, 2)), np.zeros(50)))
    with pytest.raises(ValueError, match="got 50 points, all coplanar"):
        fit_obb_ellipsoid(flat)
    with pytest.raises(ValueError, match="points"):
        fit_obb_ellipsoid(np.zeros((10, 2)))
    verts = rng.normal(size=(40, 3))
    labels = np.zeros(40, dtype=int)
    labels[:3] = 1
    with pytest.raises(ValueError, match="label 1: .*got 3 points"):
        fit_segments(verts, labels, 2)
    labels[:20] = 1
    with pytest.raises(ValueError, match="label 2: .*got 0 points"):
        fit_segments(verts, labels, 3)
    with pytest.raises(ValueError, match="labels must be in"):
        fit_segments(verts, labels, 1)
    with pytest.raises(ValueError, match="labels"):
        fit_segments(verts, labels[:-1], 2)
