"""The torch geometry and hand model on a CUDA device give the CPU's results."""

import pytest
import torch

from hoe_train.geometry.raycast import orthographic_rays, raycast_ellipsoids
from hoe_train.geometry.silhouette import orthographic_ellipse, pinhole_ellipse, soft_union
from hoe_train.hand import HandChain, HandModel, joint_limits, vartheta_to_theta

pytestmark = pytest.mark.cuda


def _state(gen, batch):
    lo, hi = joint_limits(20)
    v = lo + (hi - lo) * torch.rand(batch, 23, generator=gen)
    beta = 0.1 * torch.randn(batch, 16, 3, generator=gen)
    phi = 0.1 * torch.randn(batch, 9, generator=gen)
    return v, vartheta_to_theta(v, 20), beta, phi


def test_hand_model_and_chain_on_cuda(gen):
    v, theta, beta, phi = _state(gen, 256)
    cpu = HandModel()(beta, theta, phi)
    args = [x.cuda().requires_grad_(True) for x in (beta, theta, phi)]
    gpu = HandModel().cuda()(*args)
    for a, b in zip(cpu, gpu, strict=True):
        torch.testing.assert_close(b.cpu(), a, atol=2e-6, rtol=1e-5)
    (gpu.joints.sum() + gpu.centres.sum() + gpu.radii.sum()).backward()
    assert all(torch.isfinite(a.grad).all() for a in args)
    chain = HandChain(beta[0], device="cuda")
    pose = chain(v[:1].cuda())
    torch.testing.assert_close(pose.joints.cpu(), HandModel()(beta[:1], theta[:1]).joints,
                               atol=2e-6, rtol=1e-5)


def test_silhouettes_and_raycast_on_cuda(gen):
    _, theta, beta, phi = _state(gen, 4)
    s = HandModel()(beta, theta, phi)
    s = s._replace(centres=s.centres + torch.tensor([0.0, 0.0, 0.5]))
    k = torch.tensor([[500.0, 0, 128], [0, 500.0, 128], [0, 0, 1]])
    m, sm, valid = pinhole_ellipse(s.centres, s.radii, s.rotations, k)
    mg, smg, validg = pinhole_ellipse(*(x.cuda() for x in (s.centres, s.radii, s.rotations)),
                                      k.cuda())
    assert valid.all(), valid
    assert validg.cpu().equal(valid), (validg, valid)
    torch.testing.assert_close(mg.cpu(), m, atol=1e-3, rtol=1e-4)
    cpu_mask = soft_union(m, sm, 64, 64)
    gpu_mask = soft_union(mg, smg, 64, 64)
    torch.testing.assert_close(gpu_mask.cpu(), cpu_mask, atol=1e-4, rtol=0)
    mo, so = orthographic_ellipse(s.centres, s.radii, s.rotations, scale=800.0, offset=(128, 128))
    assert torch.isfinite(so).all() and torch.isfinite(mo).all()
    o, d = orthographic_rays(128, 128, scale=800.0, offset=(64.0, 64.0))
    hits = raycast_ellipsoids(o, d, s.centres[0], s.radii[0], s.rotations[0])
    hits_g = raycast_ellipsoids(o.cuda(), d.cuda(), *(x[0].cuda() for x in
                                                     (s.centres, s.radii, s.rotations)))
    hit, hit_g = hits.index >= 0, hits_g.index.cpu() >= 0
    assert hit.any()
    agree = (hit == hit_g).float().mean()
    assert agree > 0.999, agree
    # Which ellipsoid is nearest can differ where two surfaces cross; the depth cannot.
    both = hit & hit_g
    torch.testing.assert_close(hits_g.t.cpu()[both], hits.t[both], atol=1e-5, rtol=1e-5)
