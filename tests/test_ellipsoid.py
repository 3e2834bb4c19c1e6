import math

import numpy as np
import pytest
import torch

from hoe_train.geometry import (
    axis_angle_to_matrix,
    ellipsoid_implicit,
    ellipsoid_matrix,
    ellipsoid_volume,
    sphere_directions,
    surface_points,
)
from hoe_train.geometry.sphere import N_SURFACE_SAMPLES


def _random_ellipsoids(gen, n):
    c = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.05
    r = 0.005 + 0.04 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    rot = axis_angle_to_matrix(torch.randn(n, 3, generator=gen, dtype=torch.float64))
    return c, r, rot


def test_directions_fixed_unit_and_near_uniform():
    d = sphere_directions(dtype=torch.float64)
    assert d.shape == (N_SURFACE_SAMPLES, 3) == (872, 3)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(872, dtype=torch.float64))
    torch.testing.assert_close(d, sphere_directions(dtype=torch.float64))
    # Near-uniform: the mean is ~0 and nearest-neighbour spacings vary little.
    assert d.mean(0).norm() < 1e-3
    dist = torch.cdist(d, d) + torch.eye(872, dtype=torch.float64) * 10
    nn = dist.min(1).values
    expected = math.sqrt(4 * math.pi / 872)  # spacing of equal-area cells
    assert 0.8 * expected < nn.min() and nn.max() < 1.2 * expected
    with pytest.raises(ValueError, match="n must be"):
        sphere_directions(0)


def test_surface_points_lie_on_the_surface(gen):
    c, r, rot = _random_ellipsoids(gen, 17)
    x = surface_points(c, r, rot, sphere_directions(dtype=torch.float64))
    assert x.shape == (17, 872, 3)
    e = ellipsoid_implicit(x, c[:, None], r[:, None], rot[:, None])
    assert e.abs().max() < 1e-12


def test_implicit_sign_and_eq1(gen):
    c, r, rot = _random_ellipsoids(gen, 8)
    assert (ellipsoid_implicit(c, c, r, rot) == -1).all()
    far = c + 1.0
    assert (ellipsoid_implicit(far, c, r, rot) > 0).all()
    # the local-coordinate evaluation equals Eq. 1 with A formed explicitly
    x = c + torch.randn(8, 3, generator=gen, dtype=torch.float64) * 0.03
    a = ellipsoid_matrix(r, rot)
    d = (x - c)[..., None]
    eq1 = (d.transpose(-1, -2) @ a @ d)[..., 0, 0] - 1
    torch.testing.assert_close(ellipsoid_implicit(x, c, r, rot), eq1)


def test_matrix_symmetric_positive_definite(gen):
    _, r, rot = _random_ellipsoids(gen, 32)
    a = ellipsoid_matrix(r, rot)
    torch.testing.assert_close(a, a.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(a)
    assert (eig > 0).all()
    # eigenvalues are r^-2
    torch.testing.assert_close(eig.sort(-1).values, (r ** -2).sort(-1).values)


def test_paper_non_uniqueness_example():
    """A((a, b, c), 0) = A((b, a, c), (0, 0, pi/2)), paper Sec. 3.1."""
    a, b, c = 0.03, 0.02, 0.01
    r1 = torch.tensor([a, b, c], dtype=torch.float64)
    r2 = torch.tensor([b, a, c], dtype=torch.float64)
    rot1 = axis_angle_to_matrix(torch.zeros(3, dtype=torch.float64))
    rot2 = axis_angle_to_matrix(torch.tensor([0, 0, math.pi / 2], dtype=torch.float64))
    torch.testing.assert_close(ellipsoid_matrix(r1, rot1), ellipsoid_matrix(r2, rot2))
    assert not torch.allclose(r1, r2)


def test_volume():
    r = torch.tensor([0.01, 0.02, 0.03], dtype=torch.float64)
    assert ellipsoid_volume(r).item() == pytest.approx(4 / 3 * math.pi * 6e-6)
    assert np.isclose(ellipsoid_volume(r[None]).numpy(), 4 / 3 * math.pi * 6e-6).all()


def test_gradcheck_implicit(gen):
    c, r, rot = _random_ellipsoids(gen, 2)
    x = c + 0.01
    args = tuple(t.clone().requires_grad_(True) for t in (x, c, r))
    assert torch.autograd.gradcheck(lambda x, c, r: ellipsoid_implicit(x, c, r, rot), args)
