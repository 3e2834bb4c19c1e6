"""Posed ellipsoids -> (beta, theta, phi), and the ellipsoid -> mesh -> box -> ellipsoid loop."""

import numpy as np
import pytest
import torch

from hoe_train.geometry import axis_angle_to_matrix, ellipsoid_matrix
from hoe_train.geometry.fitting import disambiguate_axes, equivalent_axes, fit_obb_ellipsoid
from hoe_train.geometry.meshing import ellipsoid_manifold
from hoe_train.hand import HandModel, joint_limits, vartheta_to_theta
from hoe_train.hand.inverse import state_from_ellipsoids


def _state(gen, batch):
    lo, hi = joint_limits(20, dtype=torch.float64)
    v = lo + (hi - lo) * torch.rand(batch, 23, generator=gen, dtype=torch.float64)
    v[:, :3] = (torch.rand(batch, 3, generator=gen, dtype=torch.float64) - 0.5) * 4
    beta = 0.15 * (2 * torch.rand(batch, 16, 3, generator=gen, dtype=torch.float64) - 1)
    phi = torch.cat((0.3 * torch.randn(batch, 3, generator=gen, dtype=torch.float64),
                     0.8 * torch.randn(batch, 3, generator=gen, dtype=torch.float64),
                     0.02 * torch.randn(batch, 3, generator=gen, dtype=torch.float64)), 1)
    return beta, vartheta_to_theta(v, 20), phi


def _scramble(gen, rot, radii):
    """Replace every ellipsoid's description by a random one of its 24 equivalents."""
    q = equivalent_axes()[torch.randint(0, 24, rot.shape[:-2], generator=gen)]
    return rot @ q, (radii[..., :, None] * q.abs()).sum(-2)


def test_inverse_recovers_parameters_from_scrambled_axes(gen):
    model = HandModel()
    beta, theta, phi = _state(gen, 64)
    t = 0.1 * torch.randn(64, 3, generator=gen, dtype=torch.float64)
    s = model(beta, theta, phi, translation=t)
    rot, radii = _scramble(gen, s.rotations, s.radii)
    # the scrambled descriptions are the same ellipsoids
    torch.testing.assert_close(ellipsoid_matrix(radii, rot), ellipsoid_matrix(s.radii, s.rotations))
    inv = state_from_ellipsoids(s.centres, radii, rot, model=model)
    torch.testing.assert_close(inv.beta, beta)
    torch.testing.assert_close(inv.theta, theta)
    torch.testing.assert_close(inv.translation, t)
    assert inv.centre_error.max() < 1e-9
    again = model(inv.beta, inv.theta, inv.phi, translation=inv.translation)
    torch.testing.assert_close(again.rotations[:, 1:], s.rotations[:, 1:])
    torch.testing.assert_close(again.joints, s.joints)
    # The object has no axes of its own: phi comes back as the description nearest the palm's,
    # which is the same ellipsoid, and a fixed point of the inverse.
    torch.testing.assert_close(again.centres, s.centres)
    torch.testing.assert_close(ellipsoid_matrix(again.radii[:, 0], again.rotations[:, 0]),
                               ellipsoid_matrix(s.radii[:, 0], s.rotations[:, 0]))
    rot2, radii2 = _scramble(gen, again.rotations, again.radii)
    twice = state_from_ellipsoids(again.centres, radii2, rot2, model=model)
    torch.testing.assert_close(twice.phi, inv.phi)


def test_inverse_hand_only_and_errors(gen):
    model = HandModel()
    beta, theta, _ = _state(gen, 4)
    s = model(beta, theta).hand
    inv = state_from_ellipsoids(s.centres, s.radii, s.rotations, model=model)
    torch.testing.assert_close(inv.beta, beta)
    assert (inv.phi == 0).all()
    with pytest.raises(ValueError, match=r"centres must be \(B, 16 or 17, 3\)"):
        state_from_ellipsoids(s.centres[:, :15], s.radii[:, :15], s.rotations[:, :15])
    bad = s.radii.clone()
    bad[0, 3, 1] = -1
    with pytest.raises(ValueError, match="radius must be > 0"):
        state_from_ellipsoids(s.centres, bad, s.rotations)


@pytest.mark.slow
def test_ellipsoid_mesh_box_ellipsoid_loop(gen):
    """ellipsoid -> mesh -> oriented box -> ellipsoid: radii within 2 %, axes within 2 degrees,
    and (beta, theta) of a whole posed hand recovered through the same loop."""
    model = HandModel()
    beta, theta, phi = _state(gen, 2)
    s = model(beta, theta, phi)
    c, r, rot = (x.numpy() for x in (s.centres, s.radii, s.rotations))
    fit_c, fit_r, fit_rot = np.zeros_like(c), np.zeros_like(r), np.zeros_like(rot)
    for b in range(2):
        for k in range(17):
            mesh = ellipsoid_manifold(c[b, k], r[b, k], rot[b, k], segments=160).to_mesh()
            fit_c[b, k], fit_r[b, k], fit_rot[b, k] = fit_obb_ellipsoid(
                np.asarray(mesh.vert_properties)[:, :3])
    inv = state_from_ellipsoids(*(torch.from_numpy(x) for x in (fit_c, fit_r, fit_rot)),
                                model=model)
    again = model(inv.beta, inv.theta, inv.phi, translation=inv.translation)
    # the object's description is the one nearest the palm: compare it in the truth's
    obj_r, obj_rot = disambiguate_axes(again.radii[:, 0], again.rotations[:, 0], s.radii[:, 0],
                                       s.rotations[:, 0])
    radii = torch.cat((obj_r[:, None], again.radii[:, 1:]), 1)
    rots = torch.cat((obj_rot[:, None], again.rotations[:, 1:]), 1)
    rel = (radii / s.radii - 1).abs()
    assert rel.max() < 0.02, rel.max()
    cos = (rots * s.rotations).sum(-2)  # cosines between matching axes
    # An axis is defined by the ellipsoid only where its radius differs from the other two;
    # checked where it does by at least 10 %.
    rr = s.radii[..., :, None] / s.radii[..., None, :]
    distinct = ((rr - 1).abs() + torch.eye(3, dtype=rr.dtype) > 0.1).all(-1)
    angle = torch.rad2deg(torch.acos(cos.clamp(max=1)))
    assert distinct.sum() > 60 and angle[distinct].max() < 2.0, angle[distinct].max()
    assert (again.joints - s.joints).norm(dim=-1).max() < 2e-3  # joints within 2 mm


def test_inverse_prefers_connectivity_for_flexed_fingers():
    """A PIP flexed to 1.8 rad: a half turn reads as -1.34 rad, nearer the rest pose, but its
    proximal end would then hang away from the joint; the connected description must win."""
    model = HandModel()
    beta, theta, phi = (x.double() for x in model.zeros(1))
    theta = theta.clone()
    theta[0, 5] = torch.tensor([0.0, 1.8, 0.0], dtype=torch.float64)  # middle PIP flexion
    s = model(beta, theta).hand
    half_turn = axis_angle_to_matrix(torch.tensor([0.0, torch.pi, 0.0], dtype=torch.float64))
    rot = s.rotations.clone()
    rot[0, 5] = rot[0, 5] @ half_turn
    inv = state_from_ellipsoids(s.centres, s.radii, rot, model=model)
    torch.testing.assert_close(inv.theta[0, 5], theta[0, 5])
