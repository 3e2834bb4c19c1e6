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


# ---------------------------------------------------------------------------------------------
# The least-squares fit to the boxes (refine=True)

F64 = torch.float64
EPS = torch.finfo(F64).eps


def _poles(centres, radii, rotations):
    """The six poles c +- R_i r_i (B, 16, 6, 3) of each link (module docstring of inverse)."""
    axes = (rotations * radii[..., None, :]).transpose(-1, -2)  # (B, 16, i, 3)
    return centres[..., None, :] + torch.cat((axes, -axes), -2)


def _dense(palm, fingers):
    """The (B, 192, 99) Jacobian from jacobian_blocks' blocks: rows link-major (centre 3, half-
    axes 9), columns beta (16 x 3), delta (16 x 3), palm centre (3)."""
    from hoe_train.hand.topology import FINGERS

    out = palm.new_zeros(palm.shape[0], 192, 99)
    palm_cols = torch.tensor([0, 1, 2, 48, 49, 50, 96, 97, 98])
    out[:, :12, palm_cols] = palm
    for f, links in enumerate(FINGERS.values()):
        cols = torch.tensor([c for k in (0, *links) for c in (*range(3 * k, 3 * k + 3),
                                                              *range(48 + 3 * k, 51 + 3 * k))]
                            + [96, 97, 98])
        rows = torch.tensor([12 * m + i for m in links for i in range(12)])
        out[:, rows[:, None], cols[None]] = fingers[:, f]
    return out


def _disconnected(gen, batch):
    """Ellipsoids of posed hands (object first) with every link moved by up to 4 mm, its radii
    by up to 10 % and its axes by up to 3 degrees: boxes that no hand of the model joins."""
    model = HandModel()
    beta, theta, phi = _state(gen, batch)
    s = model(beta, theta, phi, translation=0.1 * torch.randn(batch, 3, generator=gen, dtype=F64))
    centres = s.centres + 4e-3 * (2 * torch.rand(s.centres.shape, generator=gen, dtype=F64) - 1)
    radii = s.radii * torch.exp(0.1 * (2 * torch.rand(s.radii.shape, generator=gen,
                                                       dtype=F64) - 1))
    turn = torch.deg2rad(torch.tensor(3.0, dtype=F64)) * (
        2 * torch.rand(s.centres.shape, generator=gen, dtype=F64) - 1) / 3 ** 0.5
    return model, centres, radii, s.rotations @ axis_angle_to_matrix(turn)


def test_jacobian_blocks_are_the_models_derivatives(gen):
    from hoe_train.hand.inverse import jacobian_blocks

    model, batch = HandModel(), 3
    beta, theta, _ = _state(gen, batch)
    rots = axis_angle_to_matrix(theta)
    t = 0.1 * torch.randn(batch, 3, generator=gen, dtype=F64)

    def outputs(x):
        s = model.pose(beta + x[:, :48].view(batch, 16, 3),
                       rots @ axis_angle_to_matrix(x[:, 48:96].view(batch, 16, 3)),
                       translation=t + x[:, 96:]).hand
        return torch.cat((s.centres, (s.rotations * s.radii[..., None, :]).flatten(-2)),
                         -1).flatten(1)

    full = torch.autograd.functional.jacobian(outputs, torch.zeros(batch, 99, dtype=F64))
    want = torch.stack([full[b, :, b] for b in range(batch)])  # samples are independent
    got = _dense(*jacobian_blocks(model, model.pose(beta, rots, translation=t)))
    # Both are exact derivatives evaluated in float64 through a few dozen operations on values
    # of at most 1 (rotations) and 0.1 m: they agree to some 100 ulps of the largest entry.
    torch.testing.assert_close(got, want, rtol=0, atol=100 * EPS * float(want.abs().max()))
    assert (want.abs() > 1e-3).sum() > 1000  # not a comparison of zeros


def test_fit_lowers_every_samples_pole_error_and_keeps_connected_input(gen):
    model, centres, radii, rots = _disconnected(gen, 16)
    closed = state_from_ellipsoids(centres, radii, rots, model=model, refine=False)
    fit = state_from_ellipsoids(centres, radii, rots, model=model)
    assert closed.axis_error.max() < 1e-12  # the closed form keeps every box's axes
    # The closed form places each link from its parent, so the 4 mm moves add up down a finger.
    assert closed.centre_error.max() > 8e-3 and fit.centre_error.max() < 0.5 * \
        closed.centre_error.max()
    # The fit lowers every sample's pole error (the residual it minimises) ...
    boxes = _poles(centres[:, 1:], radii[:, 1:], rots[:, 1:])
    cost = {}
    for name, inv in (("closed", closed), ("fit", fit)):
        s = model(inv.beta, inv.theta, inv.phi, translation=inv.translation)
        # ... with the descriptions the inverse picked: compare as sets of poles per link
        d = (_poles(s.centres[:, 1:], s.radii[:, 1:], s.rotations[:, 1:])[..., :, None, :]
             - boxes[..., None, :, :]).norm(dim=-1).amin(-1)
        cost[name] = d.square().sum((1, 2))
        # phi re-poses the object exactly, relative to whichever palm the hand got
        torch.testing.assert_close(s.centres[:, 0], centres[:, 0])
    assert (cost["fit"] < cost["closed"]).all()
    # A connected hand is a fixed point of the fit: its closed form is exact already.
    beta, theta, phi = _state(gen, 4)
    s = model(beta, theta, phi)
    inv = state_from_ellipsoids(s.centres, s.radii, s.rotations, model=model)
    torch.testing.assert_close(inv.beta, beta)
    assert inv.centre_error.max() < 1e-9 and inv.axis_error.max() < 1e-9


def test_fit_is_per_sample_whatever_the_batch(gen):
    from hoe_train.hand.inverse import jacobian_blocks

    model, centres, radii, rots = _disconnected(gen, 24)
    whole = state_from_ellipsoids(centres, radii, rots, model=model)
    before = torch.get_num_threads()
    try:  # deterministic, whatever the threads: a resumed conversion must reproduce a whole one
        torch.set_num_threads(1 if before > 1 else 2)
        again = state_from_ellipsoids(centres, radii, rots, model=model)
    finally:
        torch.set_num_threads(before)
    for key in ("beta", "theta", "translation"):
        torch.testing.assert_close(getattr(again, key), getattr(whole, key), rtol=0, atol=0)
    for part in (slice(3, 4), slice(5, 19)):
        alone = state_from_ellipsoids(centres[part], radii[part], rots[part], model=model)
        # A sample's steps use its own rows only, so the batch changes no more than rounding
        # in the batched products: bounded by eps times the condition number of its normal
        # equations at the solution (the sensitivity of a least-squares solution to a relative
        # perturbation of its data; some 5e5 here), times 10 for the few products on the way,
        # relative to parameters of size ~1 (beta, theta [rad]).
        s = model(alone.beta, alone.theta, translation=alone.translation)
        jac = _dense(*jacobian_blocks(model, s))
        cond = torch.linalg.cond(jac.transpose(1, 2) @ jac)  # (n,)
        tol = 10 * EPS * cond[:, None, None]
        for key in ("beta", "theta"):
            diff = (getattr(alone, key) - getattr(whole, key)[part]).abs()
            assert (diff <= tol).all(), (key, diff.max(), tol.min())
        # the palm centre [m]: the same bound relative to its size
        torch.testing.assert_close(alone.translation, whole.translation[part], rtol=0,
                                   atol=float(tol.max() * alone.translation.abs().max()))
