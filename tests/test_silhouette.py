"""Analytic ellipsoid silhouettes against exact ray casting, and the soft masks' gradients."""

from __future__ import annotations

import pytest
import torch

from hoe_train.geometry.ellipsoid import ellipsoid_matrix
from hoe_train.geometry.raycast import orthographic_rays, pinhole_rays, raycast_ellipsoids
from hoe_train.geometry.rotations import axis_angle_to_matrix
from hoe_train.geometry.silhouette import (
    ellipse_mask,
    orthographic_ellipse,
    pinhole_ellipse,
    soft_occupancy,
    soft_union,
)

F64 = torch.float64
H = W = 256
SHAPES = {  # radii [m]: round, elongated (3:1) and flat (12:1)
    "round": (0.06, 0.05, 0.04),
    "elongated": (0.09, 0.03, 0.025),
    "flat": (0.07, 0.06, 0.006),
}
CASES = [(shape, seed) for shape in SHAPES for seed in range(3)]
K_TEST = torch.tensor([[260.0, 0.0, 127.5], [0.0, 250.0, 131.0], [0.0, 0.0, 1.0]], dtype=F64)


def _ellipsoid(shape: str, seed: int):
    g = torch.Generator().manual_seed(seed)
    rot = axis_angle_to_matrix(1.5 * torch.randn(3, generator=g, dtype=F64))
    return torch.tensor(SHAPES[shape], dtype=F64), rot


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a & b).sum() / (a | b).sum()).item()


def _raycast_mask(origins, directions, c, r, rot) -> torch.Tensor:
    hits = raycast_ellipsoids(origins, directions, c[None], r[None], rot[None])
    return (hits.index >= 0).reshape(H, W)


@pytest.mark.parametrize(("shape", "seed"), CASES)
def test_orthographic_silhouette_matches_raycast(shape, seed):
    r, rot = _ellipsoid(shape, seed)
    c = torch.tensor([0.01, -0.02, 0.3], dtype=F64)
    scale, offset = 1200.0, (128.0, 120.0)
    ref = _raycast_mask(*orthographic_rays(H, W, scale=scale, offset=offset, dtype=F64), c, r, rot)
    # The analytic side runs in float32, the precision it is trained in.
    m, S = orthographic_ellipse(c.float(), r.float(), rot.float(), scale=scale, offset=offset)
    assert ref.sum() > 2000
    assert _iou(ref, ellipse_mask(m, S, H, W)) > 0.99
    assert _iou(ref, soft_occupancy(m, S, H, W) > 0.5) > 0.98


@pytest.mark.parametrize(("shape", "seed"), CASES)
def test_pinhole_silhouette_matches_raycast(shape, seed):
    r, rot = _ellipsoid(shape, seed)
    # Close and off-axis, so the silhouette centre is far from the projected ellipsoid centre.
    c = torch.tensor([0.08, -0.05, 0.32], dtype=F64)
    ref = _raycast_mask(*pinhole_rays(K_TEST, H, W), c, r, rot)
    m, S, valid = pinhole_ellipse(c.float(), r.float(), rot.float(), K_TEST.float())
    assert bool(valid)
    assert ref.sum() > 1000
    assert _iou(ref, ellipse_mask(m, S, H, W)) > 0.99
    assert _iou(ref, soft_occupancy(m, S, H, W) > 0.5) > 0.98


def test_orthographic_equals_schur_complement():
    rot = axis_angle_to_matrix(torch.randn(5, 3, generator=torch.Generator().manual_seed(1),
                                           dtype=F64))
    r = torch.tensor([[0.05, 0.02, 0.004]], dtype=F64).expand(5, 3)
    A = ellipsoid_matrix(r, rot)
    schur = A[:, :2, :2] - A[:, :2, 2:] @ A[:, 2:, :2] / A[:, 2:, 2:]
    _, S = orthographic_ellipse(torch.zeros(5, 3, dtype=F64), r, rot)
    torch.testing.assert_close(S, schur, rtol=1e-9, atol=0.0)


def test_orthographic_per_sample_scale_and_offset():
    g = torch.Generator().manual_seed(2)
    c, r = torch.randn(2, 4, 3, generator=g), 0.02 + 0.05 * torch.rand(2, 4, 3, generator=g)
    rot = axis_angle_to_matrix(torch.randn(2, 4, 3, generator=g))
    scale, offset = torch.tensor([[500.0], [900.0]]), torch.tensor([[[10.0, 20.0]], [[30.0, 5.0]]])
    m, S = orthographic_ellipse(c, r, rot, scale=scale, offset=offset)
    assert m.shape == (2, 4, 2) and S.shape == (2, 4, 2, 2)
    for b in range(2):
        mb, Sb = orthographic_ellipse(c[b], r[b], rot[b], scale=float(scale[b]),
                                      offset=offset[b, 0].tolist())
        torch.testing.assert_close(m[b], mb)
        torch.testing.assert_close(S[b], Sb)


def test_pinhole_float32_close_to_float64():
    r, rot = _ellipsoid("flat", 0)
    K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]], dtype=F64)
    c = torch.tensor([[0.1, -0.05, 0.3], [0.1, -0.05, 0.7], [-0.2, 0.1, 2.0]], dtype=F64)
    r = torch.stack((r, r / 5, r / 2))
    m64, S64, v64 = pinhole_ellipse(c, r, rot, K)
    m32, S32, v32 = pinhole_ellipse(c.float(), r.float(), rot.float(), K.float())
    assert v64.all() and v32.all()
    torch.testing.assert_close(m32.double(), m64, atol=5e-3, rtol=0.0)  # [px]
    torch.testing.assert_close(S32.double(), S64, rtol=1e-3, atol=1e-3 * S64.abs().max().item())


def test_pinhole_invalid_when_not_in_front_of_camera():
    c = torch.tensor([[0.0, 0.01, 0.02],  # contains the camera
                      [0.05, 0.0, -0.5],  # behind it
                      [0.2, 0.0, 0.01],  # crosses z = 0 beside it
                      [0.0, 0.0, 0.5]], dtype=F64, requires_grad=True)
    r = torch.full((4, 3), 0.05, dtype=F64, requires_grad=True)
    rot = torch.eye(3, dtype=F64).expand(4, 3, 3)
    m, S, valid = pinhole_ellipse(c, r, rot, K_TEST)
    assert valid.tolist() == [False, False, False, True]
    assert torch.isfinite(m).all() and torch.isfinite(S).all()
    (m.sum() + S.sum()).backward()
    assert torch.isfinite(c.grad).all() and torch.isfinite(r.grad).all()
    assert c.grad[:3].abs().max() == 0  # placeholders are constants
    # Masking the placeholders out of a union leaves just the valid ellipse.
    torch.testing.assert_close(soft_union(m.detach(), S.detach(), 64, 64, weights=valid),
                               soft_occupancy(m[3].detach(), S[3].detach(), 64, 64))


@pytest.mark.parametrize("camera", ["orthographic", "pinhole"])
def test_soft_union_fit_moves_towards_target(camera):
    h = w = 64
    rot = axis_angle_to_matrix(torch.tensor([0.4, -0.3, 0.8]))
    if camera == "orthographic":
        def project(c, r):
            m, S = orthographic_ellipse(c, r, rot, scale=540.0, offset=(32.0, 32.0))
            return m, S
        c0, c_target = torch.tensor([0.0, 0.0, 0.5]), torch.tensor([0.012, -0.008, 0.5])
    else:
        K = torch.tensor([[135.0, 0.0, 31.5], [0.0, 135.0, 31.5], [0.0, 0.0, 1.0]])

        def project(c, r):
            m, S, _ = pinhole_ellipse(c, r, rot, K)
            return m, S
        c0, c_target = torch.tensor([0.0, 0.0, 0.5]), torch.tensor([0.03, -0.02, 0.5])
    r0 = torch.tensor([0.025, 0.018, 0.012])
    m_t, S_t = project(c_target, 1.3 * r0)
    target = ellipse_mask(m_t, S_t, h, w).float()
    centre = c0.clone().requires_grad_(True)
    log_r = r0.log().requires_grad_(True)
    opt = torch.optim.Adam([{"params": [centre], "lr": 1e-3}, {"params": [log_r], "lr": 2e-2}])
    losses = []
    for _ in range(40):
        m, S = project(centre, log_r.exp())
        loss = ((soft_union(m[None], S[None], h, w, sigma=1.0) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.25 * losses[0]
    m_end, _ = project(centre.detach(), log_r.detach().exp())
    m_start, _ = project(c0, r0)
    assert (m_end - m_t).norm() < 0.2 * (m_start - m_t).norm()  # [px]
    assert (centre.detach() - c_target)[:2].norm() < 0.2 * (c0 - c_target)[:2].norm()


def test_soft_occupancy_gradient_finite_at_centre_pixel():
    m = torch.tensor([10.0, 12.0], requires_grad=True)  # exactly on pixel (row 12, column 10)
    S = torch.tensor([[0.02, 0.005], [0.005, 0.04]], requires_grad=True)
    occ = soft_occupancy(m, S, 24, 20)
    occ[12, 10].backward(retain_graph=True)
    assert torch.isfinite(m.grad).all() and torch.isfinite(S.grad).all()
    assert 0.5 < occ[12, 10] < 1.0
    m.grad, S.grad = None, None
    occ.sum().backward()
    assert torch.isfinite(m.grad).all() and torch.isfinite(S.grad).all()


def test_gradcheck_projections_and_occupancy():
    g = torch.Generator().manual_seed(3)
    c = (torch.tensor([[0.02, -0.01, 0.4], [-0.03, 0.02, 0.6]], dtype=F64)).requires_grad_()
    log_r = (torch.tensor([[0.04, 0.02, 0.01]], dtype=F64).log().expand(2, 3)).clone()
    aa = torch.randn(2, 3, generator=g, dtype=F64)
    scale = torch.tensor([[700.0], [900.0]], dtype=F64)[:, 0]
    offset = torch.tensor([[30.0, 40.0], [50.0, 45.0]], dtype=F64)
    params = [t.clone().requires_grad_() for t in (log_r, aa, scale, offset)]

    def ortho(c, log_r, aa, scale, offset):
        return orthographic_ellipse(c, log_r.exp(), axis_angle_to_matrix(aa), scale=scale,
                                    offset=offset)

    assert torch.autograd.gradcheck(ortho, (c, *params))
    kp = torch.tensor([500.0, 480.0, 320.0, 240.0, 1.5], dtype=F64, requires_grad=True)

    def pin(c, log_r, aa, kp):
        z = torch.zeros_like(kp[0])
        K = torch.stack((torch.stack((kp[0], kp[4], kp[2])), torch.stack((z, kp[1], kp[3])),
                         torch.stack((z, z, z + 1.0))))
        m, S, valid = pinhole_ellipse(c, log_r.exp(), axis_angle_to_matrix(aa), K)
        assert valid.all()
        return m, S

    assert torch.autograd.gradcheck(pin, (c, params[0], params[1], kp))
    m = torch.tensor([3.3, 4.6], dtype=F64, requires_grad=True)
    S = torch.tensor([[0.3, 0.05], [0.05, 0.15]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda m, S: soft_occupancy(m, S, 8, 9, sigma=0.7), (m, S))


def test_soft_union_chunks_weights_and_single_ellipse():
    g = torch.Generator().manual_seed(4)
    m = (40.0 * torch.rand(2, 7, 2, generator=g)).requires_grad_()
    S = (torch.diag_embed(0.01 + 0.05 * torch.rand(2, 7, 2, generator=g))).requires_grad_()
    full = soft_union(m, S, 40, 40)
    (gm, gS) = torch.autograd.grad(full.square().sum(), (m, S))
    chunked = soft_union(m, S, 40, 40, chunk=3)
    (cm, cS) = torch.autograd.grad(chunked.square().sum(), (m, S))
    torch.testing.assert_close(chunked, full)
    # Chunks regroup each pixel's sum of 7 log terms (<= 7 eps), then the square and the
    # backward (x4); the gradients sum 40 x 40 pixels, so compare against their largest entry
    # (|dS| reaches 3e3: an elementwise rtol fails where pixels cancel). Seen: 1.6 eps.
    eps = torch.finfo(torch.float32).eps
    torch.testing.assert_close(cm, gm, rtol=0, atol=32 * eps * gm.abs().max().item())
    torch.testing.assert_close(cS, gS, rtol=0, atol=32 * eps * gS.abs().max().item())
    with torch.no_grad():
        w = torch.ones(7)
        w[2] = 0.0
        keep = [i for i in range(7) if i != 2]
        torch.testing.assert_close(soft_union(m, S, 40, 40, weights=w, chunk=2),
                                   soft_union(m[:, keep], S[:, keep], 40, 40))
        torch.testing.assert_close(soft_union(m[:, :1], S[:, :1], 40, 40),
                                   soft_occupancy(m[:, 0], S[:, 0], 40, 40))
        many = soft_union(m[:, :1].expand(2, 200, 2), S[:, :1].expand(2, 200, 2, 2), 40, 40)
        assert torch.isfinite(many).all() and many.max() <= 1.0


@pytest.mark.parametrize(
    ("call", "word"),
    [
        (lambda: soft_occupancy(torch.zeros(3), torch.eye(2), 4, 4), "m"),
        (lambda: soft_occupancy(torch.zeros(2), torch.eye(3), 4, 4), "S"),
        (lambda: soft_occupancy(torch.zeros(2), torch.eye(2), 4, 4, sigma=0.0), "sigma"),
        (lambda: soft_occupancy(torch.zeros(2), torch.eye(2), 0, 4), "height"),
        (lambda: ellipse_mask(torch.zeros(2), torch.eye(2), 4, -1), "width"),
        (lambda: soft_union(torch.zeros(2), torch.eye(2), 4, 4), "E, 2"),
        (lambda: soft_union(torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2), 4, 4,
                            weights=torch.ones(4)), "weights"),
        (lambda: soft_union(torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2), 4, 4, chunk=0),
         "chunk"),
        (lambda: orthographic_ellipse(torch.zeros(2), torch.ones(3), torch.eye(3)), "centres"),
        (lambda: orthographic_ellipse(torch.zeros(3), torch.ones(3), torch.eye(3),
                                      offset=(1.0, 2.0, 3.0)), "offset"),
        (lambda: pinhole_ellipse(torch.zeros(3), torch.ones(3), torch.eye(3), torch.eye(2)), "K"),
    ],
)
def test_bad_arguments_raise(call, word):
    with pytest.raises(ValueError, match=word):
        call()
