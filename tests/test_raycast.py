"""Exact ray-ellipsoid intersection, nearest-hit selection and camera ray generators."""

from __future__ import annotations

import math

import pytest
import torch

from hoe_train.geometry.ellipsoid import ellipsoid_implicit
from hoe_train.geometry.raycast import (
    orthographic_rays,
    pinhole_rays,
    ray_ellipsoid,
    raycast_ellipsoids,
)
from hoe_train.geometry.rotations import axis_angle_to_matrix

F64 = torch.float64


def _scene(seed: int = 0, n_ell: int = 6):
    """Random rotated, elongated and flat ellipsoids spread over a 0.6 m cube."""
    g = torch.Generator().manual_seed(seed)
    centres = 0.6 * torch.rand(n_ell, 3, generator=g, dtype=F64) - 0.3
    radii = torch.tensor([0.1, 0.04, 0.008], dtype=F64) * (0.5 + torch.rand(n_ell, 3, generator=g,
                                                                            dtype=F64))
    rotations = axis_angle_to_matrix(2.0 * torch.randn(n_ell, 3, generator=g, dtype=F64))
    return centres, radii, rotations, g


def test_ray_ellipsoid_sphere_with_non_unit_direction():
    one = torch.ones(3, dtype=F64)
    t_near, t_far, hit = ray_ellipsoid(torch.tensor([0.0, 0.0, -5.0], dtype=F64),
                                       torch.tensor([0.0, 0.0, 2.0], dtype=F64),
                                       torch.zeros(3, dtype=F64), one, torch.eye(3, dtype=F64))
    assert bool(hit)
    torch.testing.assert_close(torch.stack((t_near, t_far)), torch.tensor([2.0, 3.0], dtype=F64))


def test_hits_lie_on_surface_with_unit_outward_normals():
    centres, radii, rotations, g = _scene()
    n = 4000
    # Rays from a far sphere of origins, aimed near the ellipsoids so most of them hit.
    dirs0 = torch.randn(n, 3, generator=g, dtype=F64)
    origins = 3.0 * dirs0 / dirs0.norm(dim=-1, keepdim=True)
    aim = centres[torch.randint(0, len(centres), (n,), generator=g)]
    aim = aim + 0.02 * torch.randn(n, 3, generator=g, dtype=F64)
    directions = 0.5 * (aim - origins)  # not unit on purpose
    hits = raycast_ellipsoids(origins, directions, centres, radii, rotations)
    ok = hits.index >= 0
    assert ok.sum() > n // 2
    i = hits.index[ok]
    x, nrm = hits.points[ok], hits.normals[ok]
    assert ellipsoid_implicit(x, centres[i], radii[i], rotations[i]).abs().max() < 1e-9
    assert (nrm.norm(dim=-1) - 1.0).abs().max() < 1e-12
    assert ((x - centres[i]) * nrm).sum(-1).min() > 0
    # Nearest: the hit point is inside no ellipsoid, and no ellipsoid is entered earlier.
    e_all = ellipsoid_implicit(x[:, None], centres, radii, rotations)
    assert e_all.min() > -1e-9
    t_near, _, _ = ray_ellipsoid(origins[ok, None], directions[ok, None], centres, radii, rotations)
    torch.testing.assert_close(hits.t[ok], t_near.min(-1).values, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(x, origins[ok] + hits.t[ok, None] * directions[ok])
    # The normal is the direction of grad E.
    xg = x.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(ellipsoid_implicit(xg, centres[i], radii[i], rotations[i]).sum(),
                                  xg)
    torch.testing.assert_close(nrm, grad / grad.norm(dim=-1, keepdim=True))


def test_misses_give_minus_one_and_inf():
    centres, radii, rotations, _ = _scene()
    origins = torch.tensor([[0.0, 0.0, 5.0], [4.0, 4.0, 4.0]], dtype=F64)
    directions = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=F64)  # away from all
    hits = raycast_ellipsoids(origins, directions, centres, radii, rotations)
    assert hits.index.tolist() == [-1, -1]
    assert torch.isinf(hits.t).all() and (hits.t > 0).all()
    assert (hits.points == 0).all() and (hits.normals == 0).all()
    _, _, hit = ray_ellipsoid(origins[:, None], directions[:, None], centres, radii, rotations)
    assert not hit.any()
    empty = raycast_ellipsoids(origins, directions, centres[:0], radii[:0], rotations[:0])
    assert empty.index.tolist() == [-1, -1] and torch.isinf(empty.t).all()


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_nearest_of_two_is_chosen(order):
    centres = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]], dtype=F64)[list(order)]
    radii = torch.tensor([[0.2, 0.3, 0.1], [0.5, 0.5, 0.5]], dtype=F64)[list(order)]
    rot = torch.eye(3, dtype=F64).expand(2, 3, 3)
    o, d = torch.zeros(1, 3, dtype=F64), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    hits = raycast_ellipsoids(o, d, centres, radii, rot)
    assert hits.index.item() == order.index(0)
    torch.testing.assert_close(hits.t, torch.tensor([0.9], dtype=F64))
    torch.testing.assert_close(hits.normals, torch.tensor([[0.0, 0.0, -1.0]], dtype=F64))
    # With the near one skipped by t_min, the ray reaches the far one.
    far = raycast_ellipsoids(o, d, centres, radii, rot, t_min=1.2)
    assert far.index.item() == order.index(1)
    torch.testing.assert_close(far.t, torch.tensor([1.5], dtype=F64))


def test_ray_starting_inside_exits():
    rot = axis_angle_to_matrix(torch.tensor([[0.3, -1.1, 0.6]], dtype=F64))
    c = torch.tensor([[0.1, 0.2, 0.3]], dtype=F64)
    r = torch.tensor([[0.3, 0.1, 0.02]], dtype=F64)
    d = rot[:, :, 0] * 2.0  # along the longest axis, length 2
    hits = raycast_ellipsoids(c, d, c, r, rot)
    assert hits.index.item() == 0
    torch.testing.assert_close(hits.t, torch.tensor([0.15], dtype=F64))
    torch.testing.assert_close(hits.points, c + 0.3 * rot[:, :, 0])
    torch.testing.assert_close(hits.normals, rot[:, :, 0])
    t_near, t_far, _ = ray_ellipsoid(c, d, c, r, rot)
    assert t_near.item() < 0 < t_far.item()


def test_chunking_does_not_change_hits():
    centres, radii, rotations, g = _scene(seed=1)
    o = torch.tensor([0.0, 0.0, -2.0], dtype=F64).expand(500, 3)
    d = torch.randn(500, 3, generator=g, dtype=F64) * 0.2 + torch.tensor([0.0, 0.0, 1.0],
                                                                        dtype=F64)
    a = raycast_ellipsoids(o, d, centres, radii, rotations)
    b = raycast_ellipsoids(o, d, centres, radii, rotations, chunk=37)
    assert torch.equal(a.index, b.index) and (a.index >= 0).any()
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)


def test_pinhole_rays_through_pixel_centres():
    K = torch.tensor([[300.0, 0.5, 20.5], [0.0, 280.0, 11.0], [0.0, 0.0, 1.0]], dtype=F64)
    o, d = pinhole_rays(K, 5, 7)
    assert o.shape == d.shape == (35, 3) and (o == 0).all()
    assert (d[:, 2] == 1).all()
    pix = d @ K.T  # back to (u, v, 1)
    v, u = divmod(3 * 7 + 4, 7)  # ray index -> (row, column), row-major
    torch.testing.assert_close(pix[3 * 7 + 4], torch.tensor([u, v, 1.0], dtype=F64))
    expect = torch.stack(torch.meshgrid(torch.arange(5.0, dtype=F64), torch.arange(7.0, dtype=F64),
                                        indexing="ij")[::-1], -1).reshape(-1, 2)
    torch.testing.assert_close(pix[:, :2], expect)


def test_orthographic_rays_invert_pixel_map():
    o, d = orthographic_rays(4, 6, scale=250.0, offset=(3.0, -1.0), z0=-2.0, dtype=F64)
    assert o.shape == d.shape == (24, 3)
    assert (d == torch.tensor([0.0, 0.0, 1.0], dtype=F64)).all() and (o[:, 2] == -2.0).all()
    u = 250.0 * o[:, 0] + 3.0
    v = 250.0 * o[:, 1] - 1.0
    torch.testing.assert_close(u, torch.arange(6.0, dtype=F64).repeat(4))
    torch.testing.assert_close(v, torch.arange(4.0, dtype=F64).repeat_interleave(6))
    assert math.isclose(o[7, 0].item(), (1 - 3.0) / 250.0)


@pytest.mark.parametrize(
    ("call", "word"),
    [
        (lambda: ray_ellipsoid(torch.zeros(2), torch.ones(3), torch.zeros(3), torch.ones(3),
                               torch.eye(3)), "origins"),
        (lambda: raycast_ellipsoids(torch.zeros(4, 3), torch.ones(4, 3), torch.zeros(2, 3),
                                    torch.ones(2, 3), torch.eye(3)), "rotations"),
        (lambda: raycast_ellipsoids(torch.zeros(4, 3), torch.ones(3, 3), torch.zeros(1, 3),
                                    torch.ones(1, 3), torch.eye(3)[None]), "directions"),
        (lambda: raycast_ellipsoids(torch.zeros(4, 3), torch.ones(4, 3), torch.zeros(1, 3),
                                    torch.ones(1, 3), torch.eye(3)[None], chunk=0), "chunk"),
        (lambda: pinhole_rays(torch.eye(4), 2, 2), "K"),
        (lambda: pinhole_rays(torch.eye(3), 0, 2), "height"),
        (lambda: orthographic_rays(2, 0, scale=1.0), "width"),
        (lambda: orthographic_rays(2, 2, scale=0.0), "scale"),
        (lambda: orthographic_rays(2, 2, scale=1.0, offset=(1.0,)), "offset"),
    ],
)
def test_bad_arguments_raise(call, word):
    with pytest.raises(ValueError, match=word):
        call()


def test_float32_matches_float64_for_distant_origins():
    """Rays from 10 m away onto centimetre ellipsoids: the discriminant must not cancel."""
    gen = torch.Generator().manual_seed(7)
    n = 12
    c = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.03 + torch.tensor(
        [0.0, 0.0, 0.5], dtype=torch.float64)
    r = 0.004 + 0.02 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    rot = axis_angle_to_matrix(torch.randn(n, 3, generator=gen, dtype=torch.float64))
    o, d = orthographic_rays(128, 128, scale=1500.0, offset=(64.0, 64.0), z0=-10.0,
                             dtype=torch.float64)
    h64 = raycast_ellipsoids(o, d, c, r, rot)
    h32 = raycast_ellipsoids(*(x.float() for x in (o, d, c, r, rot)))
    assert (h64.index >= 0).sum() > 1000
    assert ((h32.index >= 0) == (h64.index >= 0)).float().mean() > 0.9995
