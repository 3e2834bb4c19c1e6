import math

import numpy as np
import pytest
import torch

from hoe_train.geometry import axis_angle_to_matrix, ellipsoid_implicit, matrix_to_axis_angle
from hoe_train.hand import HandModel, default_template, joint_limits, vartheta_to_theta
from hoe_train.hand.topology import FINGERS, OPENPOSE_FROM_MANO21, PARENTS, TIP_LINKS


@pytest.fixture(scope="module")
def model():
    return HandModel()


def _random_state(gen, batch, model, *, dof=20, beta_scale=0.2):
    lo, hi = joint_limits(dof, dtype=torch.float64)
    v = lo + (hi - lo) * torch.rand(batch, 3 + dof, generator=gen, dtype=torch.float64)
    v[:, :3] = (torch.rand(batch, 3, generator=gen, dtype=torch.float64) - 0.5) * 2.0
    theta = vartheta_to_theta(v, dof)
    beta = beta_scale * (2 * torch.rand(batch, 16, 3, generator=gen, dtype=torch.float64) - 1)
    phi = 0.3 * torch.randn(batch, 9, generator=gen, dtype=torch.float64)
    phi[:, 6:] *= 0.05
    return beta, theta, phi


def _surface_distance(x, c, r, rot):
    """First-order distance [m] from x to the ellipsoid surface: |E| / |grad E|."""
    e = ellipsoid_implicit(x, c, r, rot)
    local = (rot.transpose(-1, -2) @ (x - c)[..., None])[..., 0] / r**2
    return e.abs() / (2 * local.norm(dim=-1))


def test_zero_state_reproduces_template(model):
    t = default_template()
    s = model(*(x.double() for x in model.zeros(2)))
    assert s.centres.shape == (2, 17, 3) and s.joints.shape == (2, 21, 3)
    np.testing.assert_allclose(s.radii[0, 1:].numpy(), t.radii)
    np.testing.assert_allclose(s.centres[0, 1].numpy(), 0.0)  # palm centre at the origin
    np.testing.assert_allclose(s.rotations[0, 1].numpy(), np.eye(3))
    # every link's rotation is its chain of rest rotations; fingers are straight at rest
    for k in range(1, 16):
        chain, p = t.rest_rotations[k], PARENTS[k]
        while p > 0:
            chain, p = t.rest_rotations[p] @ chain, PARENTS[p]
        np.testing.assert_allclose(s.rotations[0, k + 1].numpy(), chain, atol=1e-12)
    # a finger is a straight chain: its tip is its MCP joint plus twice the half-lengths
    for name, links in FINGERS.items():
        j = OPENPOSE_FROM_MANO21.index(links[0])
        tip = OPENPOSE_FROM_MANO21.index(16 + TIP_LINKS.index(links[2]))
        length = 2 * sum(t.radii[k, 0] for k in links)
        axis = s.rotations[0, links[0] + 1, :, 0]
        np.testing.assert_allclose((s.joints[0, tip] - s.joints[0, j]).numpy(),
                                   (axis * length).numpy(), atol=1e-12, err_msg=name)
    # adult dimensions: wrist to middle tip ~19 cm
    hand_length = (s.joints[0, 12] - s.joints[0, 0]).norm().item()
    assert 0.17 < hand_length < 0.21
    # the object template: the palm's radii and axes, against the palmar face
    np.testing.assert_allclose(s.radii[0, 0].numpy(), t.radii[0])
    np.testing.assert_allclose(s.centres[0, 0].numpy(), t.object_offset)


def test_joints_sit_where_adjacent_links_meet(gen, model):
    beta, theta, phi = _random_state(gen, 64, model)
    s = model(beta, theta, phi)
    c, r, rot = s.centres[:, 1:], s.radii[:, 1:], s.rotations[:, 1:]
    mano21 = torch.empty_like(s.joints)
    mano21[:, list(OPENPOSE_FROM_MANO21)] = s.joints
    for k in range(1, 16):
        joint = mano21[:, k]
        p = PARENTS[k]
        on_parent = _surface_distance(joint, c[:, p], r[:, p], rot[:, p])
        on_child = _surface_distance(joint, c[:, k], r[:, k], rot[:, k])
        assert on_parent.max() < 5e-4 and on_child.max() < 5e-4, k
    assert _surface_distance(mano21[:, 0], c[:, 0], r[:, 0], rot[:, 0]).max() < 5e-4  # wrist
    for n, k in enumerate(TIP_LINKS):
        assert _surface_distance(mano21[:, 16 + n], c[:, k], r[:, k], rot[:, k]).max() < 5e-4


def test_shape_change_keeps_links_connected(model):
    beta, theta, phi = (x.double() for x in model.zeros(1))
    beta[0, 1, 0] = 0.3  # lengthen the index proximal segment
    s0, s1 = model(torch.zeros_like(beta), theta, phi), model(beta, theta, phi)
    grow = 2 * default_template().radii[1, 0] * (math.exp(0.3) - 1)
    shift = (s1.centres[0, 3] - s0.centres[0, 3]).norm().item()  # the index middle segment
    assert shift == pytest.approx(grow, rel=1e-9)
    torch.testing.assert_close(s1.centres[0, 5:], s0.centres[0, 5:])  # other fingers unmoved


def test_equivariance_under_global_rigid_motion(gen, model):
    beta, theta, phi = _random_state(gen, 8, model)
    q = axis_angle_to_matrix(torch.randn(8, 3, generator=gen, dtype=torch.float64))
    t = torch.randn(8, 3, generator=gen, dtype=torch.float64) * 0.3
    s = model(beta, theta, phi)
    theta2 = theta.clone()
    theta2[:, 0] = matrix_to_axis_angle(q @ axis_angle_to_matrix(theta[:, 0]))
    moved = model(beta, theta2, phi, translation=t)

    def apply(x):
        return (q[:, None] @ x[..., None])[..., 0] + t[:, None]

    torch.testing.assert_close(moved.centres, apply(s.centres))
    torch.testing.assert_close(moved.joints, apply(s.joints))
    torch.testing.assert_close(moved.rotations, q[:, None] @ s.rotations)
    torch.testing.assert_close(moved.radii, s.radii)


def test_gradcheck_through_S(gen, model):
    beta, theta, phi = _random_state(gen, 2, model)
    args = tuple(x.clone().requires_grad_(True) for x in (beta, theta, phi))

    def f(b, th, ph):
        s = model(b, th, ph)
        return s.centres, s.joints, s.radii, s.rotations

    assert torch.autograd.gradcheck(f, args)
    s = model(*args)
    (s.centres.sum() + s.joints.square().sum() + s.radii.sum()).backward()
    for name, a in zip(("beta", "theta", "phi"), args, strict=True):
        assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0, name


def test_gradients_at_the_template(model):
    args = tuple(x.double().requires_grad_(True) for x in model.zeros(1))
    s = model(*args)
    (s.joints.square().sum() + s.centres[:, 0].square().sum()).backward()
    for a in args:
        assert torch.isfinite(a.grad).all()
    assert args[1].grad.abs().sum() > 0


def test_bad_input_is_named(model):
    beta, theta, phi = model.zeros(2)
    with pytest.raises(ValueError, match=r"beta must have shape \(B, 16, 3\)"):
        model(beta[:, :15], theta, phi)
    with pytest.raises(ValueError, match="phi"):
        model(beta, theta, phi[:, :6])
    with pytest.raises(ValueError, match="batch"):
        model(beta, theta[:1], phi)


def test_pose_from_matrices_equals_forward(gen, model):
    """HandModel.pose takes the joint rotations as matrices (as the hinge form gives them):
    the same state as forward with their axis-angle, and gradients reach vartheta."""
    from hoe_train.hand.dof import vartheta_to_matrices

    lo, hi = joint_limits(20, dtype=torch.float64)
    v = lo + (hi - lo) * torch.rand(5, 23, generator=gen, dtype=torch.float64)
    v[:, :3] = torch.rand(5, 3, generator=gen, dtype=torch.float64) - 0.5
    beta, _, phi = _random_state(gen, 5, model)
    t = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    a = model(beta, vartheta_to_theta(v, 20), phi, translation=t)
    v.requires_grad_()
    b = model.pose(beta, vartheta_to_matrices(v, 20), phi, translation=t)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(y, x, atol=1e-12, rtol=0)
    b.centres.sum().backward()
    assert v.grad is not None and v.grad[:, 3:].abs().sum() > 0
    with pytest.raises(ValueError, match=r"joint_rotations must have shape \(B, 16, 3, 3\)"):
        model.pose(beta, vartheta_to_theta(v, 20))
    with pytest.raises(ValueError, match="batch"):
        model.pose(beta[:2], vartheta_to_matrices(v, 20))


def test_float32_and_module_to(model):
    m32 = HandModel()
    s = m32(*m32.zeros(3))
    assert s.centres.dtype == torch.float32
    ref = model(*(x.double() for x in model.zeros(3))).joints
    torch.testing.assert_close(s.joints.double(), ref, atol=1e-6, rtol=0)
