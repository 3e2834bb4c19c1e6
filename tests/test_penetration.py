"""L_in (paper Eq. 4): the Warp op against the plain torch reference, its gradients and options."""

import math

import pytest
import torch

from hoe_train.geometry import axis_angle_to_matrix
from hoe_train.hand import HandModel, joint_limits, vartheta_to_theta
from hoe_train.losses import pair_weights, penetration_loss, penetration_loss_reference

F64 = torch.float64


def _random_scene(gen, batch, n=17, spread=0.03):
    c = torch.randn(batch, n, 3, generator=gen, dtype=F64) * spread
    r = 0.005 + 0.03 * torch.rand(batch, n, 3, generator=gen, dtype=F64)
    rot = axis_angle_to_matrix(torch.randn(batch, n, 3, generator=gen, dtype=F64))
    return c, r, rot


def _special_scenes(gen):
    """Touching, disjoint, nested and very flat ellipsoids, 17 per scene, batched."""
    c, r, rot = _random_scene(gen, 4)
    # 0: disjoint: spread far apart on a line
    c[0] = torch.arange(17, dtype=F64)[:, None] * torch.tensor([0.2, 0.0, 0.0], dtype=F64)
    # 1: touching spheres in a chain (each touches the next at one point)
    r[1] = 0.01
    c[1] = torch.arange(17, dtype=F64)[:, None] * torch.tensor([0.02, 0.0, 0.0], dtype=F64)
    # 2: nested: every ellipsoid well inside a large one (ellipsoid 0)
    r[2, 0] = torch.tensor([0.2, 0.15, 0.1], dtype=F64)
    c[2, 1:] *= 0.3
    r[2, 1:] *= 0.5
    # 3: very flat ellipsoids (aspect 1:100) crossing each other
    r[3, :, 2] = 3e-4
    return c, r, rot


def _both(fn, c, r, rot, **kw):
    args = [x.clone().requires_grad_(True) for x in (c, r, rot)]
    loss = fn(*args, **kw)
    (loss * torch.arange(1, len(loss) + 1, dtype=loss.dtype, device=loss.device)).sum().backward()
    return loss.detach(), [a.grad for a in args]


@pytest.fixture(params=["tiled", "atomic"])
def variant(request, monkeypatch):
    """Both kernel families: block-cooperative (the default) and one thread per point."""
    import hoe_train.losses.penetration as pen

    monkeypatch.setattr(pen, "_VARIANT", request.param)
    return request.param


@pytest.mark.parametrize("scene", ["random", "special"])
def test_kernel_matches_reference_float64(gen, scene, variant):
    c, r, rot = _random_scene(gen, 6) if scene == "random" else _special_scenes(gen)
    kw = {"exclude_adjacent": False}
    loss, grads = _both(penetration_loss, c, r, rot, **kw)
    ref, ref_grads = _both(penetration_loss_reference, c, r, rot, **kw)
    torch.testing.assert_close(loss, ref, rtol=1e-6, atol=1e-9)
    for g, rg in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, rg, rtol=1e-6, atol=1e-9)
    if scene == "special":
        assert loss[0] == 0 and all((g[0] == 0).all() for g in grads)  # disjoint
        assert loss[1] < 1e-3 * loss[2]  # touching spheres barely count
        assert loss[2] > 17 * 872 * 0.5  # nested: whole ellipsoids deep inside
        assert loss[3] > 0


def test_float32_close_to_float64(gen):
    c, r, rot = _random_scene(gen, 4)
    l64 = penetration_loss(c, r, rot)
    l32 = penetration_loss(c.float(), r.float(), rot.float())
    assert l32.dtype == torch.float32
    torch.testing.assert_close(l32.double(), l64, rtol=1e-4, atol=1e-3)


def _smooth_scene(n_samples):
    """A random scene with some overlaps but no surface point within 1e-4 (in E) of another
    ellipsoid's surface: L_in has a kink there, which finite differences would straddle."""
    from hoe_train.geometry import ellipsoid_implicit, sphere_directions, surface_points

    for seed in range(100):
        c, r, rot = _random_scene(torch.Generator().manual_seed(seed), 2, spread=0.05)
        x = surface_points(c, r, rot, sphere_directions(n_samples, dtype=F64))  # (B, E, P, 3)
        e = ellipsoid_implicit(x[:, :, :, None], c[:, None, None], r[:, None, None],
                               rot[:, None, None])  # (B, E_i, P, E_j)
        e = e + torch.eye(17, dtype=F64)[None, :, None] * 10  # ignore i == j
        if (e < 0).sum() > 20 and e.abs().min() > 1e-4:
            return c, r, rot
    raise AssertionError("no smooth scene found")


def test_gradcheck():
    c, r, rot = _smooth_scene(64)
    args = tuple(x.clone().requires_grad_(True) for x in (c, r, rot))
    assert torch.autograd.gradcheck(
        lambda *a: penetration_loss(*a, exclude_adjacent=False, n_samples=64), args,
        eps=1e-8, atol=1e-5, rtol=1e-5)


def test_custom_operator_registration(gen):
    """The op is a torch custom operator (so torch.compile keeps it in the graph): its schema,
    fake (meta) kernel, autograd registration and traced forward and backward agree with the
    eager op (torch.library.opcheck), and a compiled function around it traces as one graph
    whose values and gradients are the eager ones (``validate=False``: the value check is a
    host synchronisation, which breaks a graph)."""
    from hoe_train.losses.penetration import _constants, _penetration_op

    c, r, rot = _random_scene(gen, 2)
    w, d = _constants(17, "both", True, 64, F64, c.device)
    w = w.expand(2, 17, 17)
    args = [x.clone().requires_grad_(True) for x in (c, r, rot)]
    torch.library.opcheck(_penetration_op, (*args, w, d))

    def f(c, r, rot):
        return (penetration_loss(c * 1.1, r, rot, n_samples=64, validate=False) ** 2).sum()

    explained = torch._dynamo.explain(f)(*args)
    assert explained.graph_break_count == 0 and explained.graph_count == 1
    compiled = torch.compile(f, backend="aot_eager", fullgraph=True)
    want = f(*args)
    grads = torch.autograd.grad(want, args)
    got = compiled(*args)
    torch.testing.assert_close(got, want)
    for a, b in zip(torch.autograd.grad(got, args), grads, strict=True):
        torch.testing.assert_close(a, b)
    assert float(want.detach()) > 0
    # Once differentiable: a double backward raises instead of returning a silent zero.
    (gc,) = torch.autograd.grad(penetration_loss(*args, n_samples=64).sum(), args[0],
                                create_graph=True)
    with pytest.raises(RuntimeError, match="no autograd formula"):
        gc.sum().backward()


def test_backward_twice_and_non_leaf_inputs(gen):
    c, r, rot = _random_scene(gen, 3)
    leaf = c.clone().requires_grad_(True)
    scale = torch.tensor(1.5, dtype=F64, requires_grad=True)
    loss = penetration_loss(leaf * scale, r * scale, rot).sum()
    loss.backward(retain_graph=True)
    first = leaf.grad.clone(), scale.grad.clone()
    loss.backward()
    torch.testing.assert_close(leaf.grad, 2 * first[0])
    torch.testing.assert_close(scale.grad, 2 * first[1])
    leaf_r = c.clone().requires_grad_(True)
    scale_r = torch.tensor(1.5, dtype=F64, requires_grad=True)
    penetration_loss_reference(leaf_r * scale_r, r * scale_r, rot).sum().backward()
    torch.testing.assert_close(first[0], leaf_r.grad, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(first[1], scale_r.grad, rtol=1e-6, atol=1e-9)


def test_gradient_steps_separate_overlap_and_leave_disjoint_alone():
    c = torch.zeros(1, 16, 3, dtype=F64)
    c[0, :, 0] = torch.arange(16, dtype=F64) * 0.1  # all disjoint ...
    c[0, 15, 0] = c[0, 14, 0] + 0.012  # ... except the last two, 8 mm deep into each other
    r = torch.full((1, 16, 3), 0.01, dtype=F64)
    rot = torch.eye(3, dtype=F64).expand(1, 16, 3, 3).contiguous()
    mask = torch.zeros(16, 16)
    mask[14, 15] = mask[15, 14] = 1
    mask[:14, :14] = 1
    kw = {"pair_mask": mask, "exclude_adjacent": False}  # generic spheres: no hand topology
    centres = c.clone().requires_grad_(True)
    opt = torch.optim.SGD([centres], lr=1e-6)
    start = penetration_loss(centres, r, rot, **kw).item()
    for _ in range(50):
        opt.zero_grad()
        loss = penetration_loss(centres, r, rot, **kw).sum()
        loss.backward()
        opt.step()
    gap = (centres[0, 15, 0] - centres[0, 14, 0]).item()
    assert start > 0 and loss.item() < 0.05 * start
    assert gap > 0.0185  # pushed apart towards 20 mm
    torch.testing.assert_close(centres[0, :14].detach(), c[0, :14])  # the disjoint ones stay


def _hand_scene(gen, batch=4):
    lo, hi = joint_limits(20, dtype=F64)
    v = lo + (hi - lo) * torch.rand(batch, 23, generator=gen, dtype=F64)
    phi = torch.zeros(batch, 9, dtype=F64)
    phi[:, 8] = 0.012
    s = HandModel()(torch.zeros(batch, 16, 3, dtype=F64), vartheta_to_theta(v, 20), phi)
    return s.centres, s.radii, s.rotations


def test_pair_options_partition_the_loss(gen):
    c, r, rot = _hand_scene(gen)
    both = penetration_loss(c, r, rot, pairs="both")
    self_ = penetration_loss(c, r, rot, pairs="self")
    mutual = penetration_loss(c, r, rot, pairs="mutual")
    torch.testing.assert_close(both, self_ + mutual)
    assert (mutual > 0).all()
    hand_only = penetration_loss(c[:, 1:], r[:, 1:], rot[:, 1:])
    torch.testing.assert_close(hand_only, self_)
    with_adjacent = penetration_loss(c, r, rot, exclude_adjacent=False)
    assert (with_adjacent > both).all()  # flexed joints push parents and children together
    w = pair_weights(17)
    assert w.diagonal().sum() == 0 and w[1, 2] == 0 and w[0, 5] == 1 and w[2, 5] == 1
    # a per-sample mask that drops the object of sample 0 only
    mask = torch.ones(4, 17, 17)
    mask[0, 0, :] = mask[0, :, 0] = 0
    masked = penetration_loss(c, r, rot, pair_mask=mask)
    torch.testing.assert_close(masked[0], self_[0])
    torch.testing.assert_close(masked[1:], both[1:])
    assert penetration_loss(c, r, rot, reduction="sum") == pytest.approx(both.sum().item())
    assert penetration_loss(c, r, rot, reduction="mean") == pytest.approx(both.mean().item())


def test_bad_input_is_named(gen):
    c, r, rot = _random_scene(gen, 2)
    bad = c.clone()
    bad[0, 3, 1] = math.nan
    with pytest.raises(ValueError, match="centres contains NaN"):
        penetration_loss(bad, r, rot)
    zero = r.clone()
    zero[1, 2, 0] = 0
    with pytest.raises(ValueError, match="radius must be > 0"):
        penetration_loss(c, zero, rot)
    with pytest.raises(ValueError, match=r"rotations must have shape \(B, E, 3, 3\)"):
        penetration_loss(c, r, rot[..., :2])
    with pytest.raises(ValueError, match="must share"):
        penetration_loss(c, r[:, :5], rot)
    with pytest.raises(ValueError, match="different devices"):
        penetration_loss(c, r.to("meta"), rot)
    with pytest.raises(ValueError, match="must all be float32 or all float64"):
        penetration_loss(c.float(), r, rot)
    with pytest.raises(ValueError, match="expected 17 ellipsoids"):
        penetration_loss(c[:, :5], r[:, :5], rot[:, :5])
    with pytest.raises(ValueError, match="pairs must be one of"):
        penetration_loss(c, r, rot, pairs="all")
    with pytest.raises(ValueError, match="reduction must be one of"):
        penetration_loss(c, r, rot, reduction="max")
    with pytest.raises(ValueError, match="pair_mask must be"):
        penetration_loss(c, r, rot, pair_mask=torch.ones(3, 3))


@pytest.mark.cuda
def test_cuda_matches_cpu(gen, variant):
    c, r, rot = _hand_scene(gen, 64)
    cpu_loss, cpu_grads = _both(penetration_loss, *(x.float() for x in (c, r, rot)))
    gpu_loss, gpu_grads = _both(penetration_loss, *(x.float().cuda() for x in (c, r, rot)))
    torch.testing.assert_close(gpu_loss.cpu(), cpu_loss, rtol=1e-4, atol=1e-3)
    for g, cg in zip(gpu_grads, cpu_grads, strict=True):
        torch.testing.assert_close(g.cpu(), cg, rtol=1e-3, atol=1e-2)
    l64, g64 = _both(penetration_loss, *(x.cuda() for x in (c, r, rot)))
    ref, ref_g = _both(penetration_loss_reference, *(x.cuda() for x in (c, r, rot)))
    torch.testing.assert_close(l64, ref, rtol=1e-6, atol=1e-9)
    for g, rg in zip(g64, ref_g, strict=True):
        torch.testing.assert_close(g, rg, rtol=1e-6, atol=1e-9)
