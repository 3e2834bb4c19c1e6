import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hoe_train.geometry import rotations as rt


def _random_aa(gen, n, max_angle=math.pi * 0.999):
    axis = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=gen, dtype=torch.float64) * max_angle
    return axis * angle


def test_axis_angle_matrix_matches_scipy(gen):
    aa = _random_aa(gen, 64)
    ref = Rotation.from_rotvec(aa.numpy()).as_matrix()
    np.testing.assert_allclose(rt.axis_angle_to_matrix(aa).numpy(), ref, atol=1e-12)


def test_round_trips(gen):
    aa = _random_aa(gen, 256)
    # include angles near zero, inside and at the edge of the series branch
    aa[:8] *= torch.logspace(-12, -1, 8, dtype=torch.float64)[:, None] / aa[:8].norm(dim=-1,
                                                                                       keepdim=True)
    m = rt.axis_angle_to_matrix(aa)
    torch.testing.assert_close(rt.matrix_to_axis_angle(m), aa, atol=1e-9, rtol=1e-9)
    q = rt.axis_angle_to_quaternion(aa)
    torch.testing.assert_close(rt.quaternion_to_axis_angle(q), aa, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(rt.quaternion_to_matrix(q), m, atol=1e-12, rtol=0)
    torch.testing.assert_close(rt.matrix_to_quaternion(m), q, atol=1e-9, rtol=0)
    e = rt.matrix_to_euler_xyz(m)
    torch.testing.assert_close(rt.euler_xyz_to_matrix(e), m, atol=1e-10, rtol=0)


def test_euler_is_intrinsic_xyz():
    e = torch.tensor([[0.3, -0.4, 1.1]], dtype=torch.float64)
    ref = Rotation.from_euler("XYZ", e.numpy()).as_matrix()  # upper case: intrinsic
    np.testing.assert_allclose(rt.euler_xyz_to_matrix(e).numpy(), ref, atol=1e-14)


@pytest.mark.parametrize("order", ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"])
def test_every_euler_order_matches_scipy_and_round_trips(gen, order):
    e = (torch.rand(32, 3, generator=gen, dtype=torch.float64) - 0.5) * 2 * torch.tensor(
        [3.0, 1.5, 3.0], dtype=torch.float64)
    m = rt.euler_to_matrix(e, order)
    ref = Rotation.from_euler(order.upper(), e.numpy()).as_matrix()
    np.testing.assert_allclose(m.numpy(), ref, atol=1e-13)
    torch.testing.assert_close(rt.matrix_to_euler(m, order), e)
    with pytest.raises(ValueError, match="permutation of 'xyz'"):
        rt.euler_to_matrix(e, "xxz")


def test_quaternion_convention_is_wxyz():
    q = rt.axis_angle_to_quaternion(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    torch.testing.assert_close(q, torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)],
                                               dtype=torch.float64))


@pytest.mark.parametrize("fn", ["axis_angle_to_matrix", "axis_angle_to_quaternion"])
def test_gradients_finite_at_zero_angle(fn):
    a = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    out = getattr(rt, fn)(a)
    (out * torch.arange(out.numel(), dtype=torch.float64).view_as(out)).sum().backward()
    assert torch.isfinite(a.grad).all()
    # d R / d a at zero is the skew generator: R ~ I + [a]_x
    if fn == "axis_angle_to_matrix":
        jac = torch.autograd.functional.jacobian(rt.axis_angle_to_matrix,
                                                 torch.zeros(3, dtype=torch.float64))
        for i in range(3):
            torch.testing.assert_close(jac[..., i], rt.skew(torch.eye(3, dtype=torch.float64)[i]))


def test_matrix_to_axis_angle_gradient_finite_at_identity():
    m = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1).requires_grad_(True)
    rt.matrix_to_axis_angle(m).sum().backward()
    assert torch.isfinite(m.grad).all()


@pytest.mark.parametrize("scale", [1e-7, 1e-3, 0.5, 2.5])
def test_gradcheck(gen, scale):
    aa = (_random_aa(gen, 3) * scale / math.pi).requires_grad_(True)
    assert torch.autograd.gradcheck(rt.axis_angle_to_matrix, (aa,))
    assert torch.autograd.gradcheck(lambda a: rt.matrix_to_axis_angle(rt.axis_angle_to_matrix(a)),
                                    (aa,))
    assert torch.autograd.gradcheck(rt.axis_angle_to_quaternion, (aa,))
    e = (torch.rand(3, 3, generator=gen, dtype=torch.float64) - 0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(rt.euler_xyz_to_matrix, (e,))
    assert torch.autograd.gradcheck(lambda x: rt.matrix_to_euler_xyz(rt.euler_xyz_to_matrix(x)),
                                    (e,))


def test_rotation_angle(gen):
    aa = _random_aa(gen, 16, max_angle=math.pi * 0.9)
    eye = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    torch.testing.assert_close(rt.rotation_angle(eye, rt.axis_angle_to_matrix(aa)), aa.norm(dim=-1))
