"""Posed ellipsoids -> (beta, theta, phi): the inverse of :class:`~hoe_train.hand.model.HandModel`.

Used to turn ellipsoids fitted to mesh segments (paper Sec. 3.1, "Mesh conversion") into ground
truth. An ellipsoid's (radii, rotation) is one of 24 equivalent descriptions (paper Eq. 1's
non-uniqueness), so each link is brought to the description that makes it the hand link nearest
to its template: the tree is solved top-down from the palm, and for link k each candidate is
scored by

- its rotation away from ``R_parent @ rest_k`` (the link at theta_k = 0), squared [rad^2];
- its log-radii away from the template's, squared;
- how far its own joint point (``anchor``) lies from the joint on the parent, in units of the
  link's smallest template radius, squared and weighted by ten, so that this term decides
  whenever it can: for connected input only the four descriptions with the bone along local x
  and the proximal pole on the joint score near zero. Without it a finger flexed far would be
  read with swapped or reversed axes (an ellipsoid is symmetric under a half turn about any
  axis, and only connectivity tells its proximal end from its distal one); among those four the
  rotation and radius terms choose.

The palm's reference is given, or estimated from where the fingers and the thumb are.

That closed form reproduces each link's radii and axes exactly but places its centre from its
parent's surface, so a hand whose boxes are not joined as the template's (other proportions, a
posed mesh's skinning) gets centres that miss their boxes, by errors that add up down each
finger. ``refine=True`` (the default) then fits (beta, theta, palm centre) to the boxes by
batched Levenberg-Marquardt, from the closed form: the residual of link k is its ellipsoid's
six poles ``c_k +- a_k,i`` (``a_k,i = R_k[:, i] r_k,i``, the half-axes; the poles are where the
ellipsoid touches the faces of its box) against the box's, in metres, all of equal weight, so
that an error counts by how far it moves the label's surface and no unit needs converting
(a turn of a long bone moves its poles further than one of a short bone). Summed over the six,
``|d|^2 = 6 |dc|^2 + 2 sum_i |da_i|^2``: the centre weighs sqrt(3) times each half-axis. The
Jacobian is analytic (:func:`jacobian_blocks`). Every sample is solved on its own (its own damping
and stop), so its result does not depend on the batch. HandModel's theta is a free axis-angle
per joint (no joint limits; the 45-DoF Euler form of :mod:`.dof` represents any rotation), so
the fit is unconstrained.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..geometry.fitting import disambiguate_axes, equivalent_axes
from ..geometry.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    rotation_angle,
    skew,
)
from .model import EllipsoidState, HandModel
from .topology import FINGERS, LEVELS, N_LINKS, PARENTS

__all__ = ["InverseResult", "state_from_ellipsoids", "palm_reference_rotation",
           "jacobian_blocks", "FIT_ITERATIONS"]

# Residual weights of the fit (module docstring): each of a link's six poles weighs 1, so the
# centre weighs sqrt(6) and each half-axis sqrt(2).
_CENTRE_WEIGHT = 6.0 ** 0.5
_AXIS_WEIGHT = 2.0 ** 0.5
FIT_ITERATIONS = 20  # at most; a sample stops when a step gains < _FIT_RTOL of its cost
_FIT_RTOL = 1e-10


class InverseResult(NamedTuple):
    """beta (B, 16, 3); theta (B, 16, 3) [rad]; phi (B, 9) (zeros without an object);
    translation (B, 3) [m], the palm centre; centre_error (B, 16) [m]: distance between each
    given link centre and the centre the model places it at from (beta, theta), which is large
    when the input ellipsoids are not a connected hand; axis_error (B, 16) [m]: the largest of
    the link's three half-axis differences ``|R_i r_i - R*_i r*_i|`` (what the fit gives up
    for the centres; 0 for the closed form)."""

    beta: torch.Tensor
    theta: torch.Tensor
    phi: torch.Tensor
    translation: torch.Tensor
    centre_error: torch.Tensor
    axis_error: torch.Tensor


def _orthonormal(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    x = x / x.norm(dim=-1, keepdim=True)
    y = y - x * (x * y).sum(-1, keepdim=True)
    y = y / y.norm(dim=-1, keepdim=True)
    return torch.stack((x, y, torch.cross(x, y, dim=-1)), -1)


def palm_reference_rotation(centres: torch.Tensor) -> torch.Tensor:
    """A palm orientation (B, 3, 3) estimated from the 16 hand link centres (B, 16, 3) [m]:
    +x towards the four fingers' proximal segments, +y towards the thumb's first segment."""
    palm = centres[:, 0]
    fingers = centres[:, [1, 4, 7, 10]].mean(1) - palm
    thumb = centres[:, 13] - palm
    return _orthonormal(fingers, thumb)


_GAP_WEIGHT = 10.0


def _pick_connected(c, r, rot, ref_rot, tmpl_r, joint, anchor):
    """Per link, the equivalent description with the lowest score (module docstring).

    c, r (B, n, 3); rot, ref_rot (B, n, 3, 3); tmpl_r (B, n, 3); joint (B, n, 3) the joint on
    the parent; anchor (n, 3). Returns (r', rot') (B, n, 3) and (B, n, 3, 3).
    """
    q = equivalent_axes().to(rot)  # (24, 3, 3)
    cand_rot = rot[:, :, None] @ q  # (B, n, 24, 3, 3)
    cand_r = (r[:, :, None, :, None] * q.abs()).sum(-2)  # r'_j = r_perm(j)
    angle = rotation_angle(ref_rot[:, :, None].expand_as(cand_rot), cand_rot)
    log_r = torch.log(cand_r / tmpl_r[:, :, None]).square().sum(-1)
    own_joint = c[:, :, None] + (cand_rot @ (cand_r * anchor[:, None])[..., None])[..., 0]
    scale = tmpl_r.min(-1).values[:, :, None]
    gap = ((own_joint - joint[:, :, None]).norm(dim=-1) / scale).square()
    best = (angle.square() + log_r + _GAP_WEIGHT * gap).argmin(-1)  # (B, n)
    take = best[..., None, None]
    return (cand_r.gather(2, take.expand(*best.shape, 1, 3))[:, :, 0],
            cand_rot.gather(2, take[..., None].expand(*best.shape, 1, 3, 3))[:, :, 0])


def state_from_ellipsoids(
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    *,
    model: HandModel | None = None,
    palm_rotation: torch.Tensor | None = None,
    refine: bool = True,
    iterations: int = FIT_ITERATIONS,
) -> InverseResult:
    """centres (B, E, 3) [m], radii (B, E, 3) [m], rotations (B, E, 3, 3) with E = 16 (hand links
    in MANO order) or E = 17 (object first, as in :class:`EllipsoidState`). ``palm_rotation``
    (B, 3, 3): a reference for the palm's axes (default: :func:`palm_reference_rotation`).
    ``refine``: fit (beta, theta, palm centre) to the ellipsoids by least squares, at most
    ``iterations`` steps, from the closed form (module docstring); False: the closed form. phi
    is taken relative to the resulting palm, so the object is reproduced either way."""
    if centres.ndim != 3 or centres.shape[1] not in (N_LINKS, N_LINKS + 1):
        raise ValueError(f"state_from_ellipsoids: centres must be (B, 16 or 17, 3), "
                         f"got {tuple(centres.shape)}")
    if radii.shape != centres.shape or rotations.shape != (*centres.shape, 3):
        raise ValueError(f"state_from_ellipsoids: radii {tuple(radii.shape)} and rotations "
                         f"{tuple(rotations.shape)} must match centres {tuple(centres.shape)}")
    if not (radii > 0).all():
        raise ValueError("state_from_ellipsoids: every radius must be > 0 (and not NaN)")
    if int(iterations) < 0:
        raise ValueError(f"state_from_ellipsoids: iterations must be >= 0, got {iterations}")
    model = model or HandModel().to(centres.device)
    kw = {"dtype": centres.dtype, "device": centres.device}
    tmpl_r, rest, attach, anchor, offset = (getattr(model, k).to(**kw) for k in (
        "radii", "rest_rotations", "attach", "anchor", "object_offset"))
    has_object = centres.shape[1] == N_LINKS + 1
    h = slice(1, None) if has_object else slice(None)
    c, r, rot = centres[:, h], radii[:, h].clone(), rotations[:, h].clone()
    batch = c.shape[0]
    tmpl_r = tmpl_r.expand(batch, -1, -1)

    ref = palm_reference_rotation(c) if palm_rotation is None else palm_rotation.to(**kw)
    r[:, 0], rot[:, 0] = disambiguate_axes(r[:, 0], rot[:, 0], tmpl_r[:, 0], ref)
    for level in LEVELS:
        idx = list(level)
        par = [PARENTS[k] for k in idx]
        joint = c[:, par] + (rot[:, par] @ (r[:, par] * attach[idx])[..., None])[..., 0]
        r[:, idx], rot[:, idx] = _pick_connected(c[:, idx], r[:, idx], rot[:, idx],
                                                 rot[:, par] @ rest[idx], tmpl_r[:, idx], joint,
                                                 anchor[idx])

    beta = torch.log(r / tmpl_r)
    eye = torch.eye(3, **kw).expand(batch, 1, 3, 3)
    parent_rot = torch.cat((eye, rot[:, list(PARENTS[1:])]), 1)
    joint_rots = (parent_rot @ rest).transpose(-1, -2) @ rot
    translation = c[:, 0]
    if refine and iterations > 0:
        beta, joint_rots, translation = _fit(model, beta, joint_rots, translation, c, r, rot,
                                             int(iterations))
    theta = matrix_to_axis_angle(joint_rots)
    hand = model.pose(beta, joint_rots, translation=translation).hand

    phi = c.new_zeros(batch, 9)
    if has_object:
        palm_r, palm_rot = hand.radii[:, 0], hand.rotations[:, 0]
        obj_r, obj_rot = disambiguate_axes(radii[:, 0], rotations[:, 0], palm_r, palm_rot)
        phi[:, 0:3] = torch.log(obj_r / palm_r)
        phi[:, 3:6] = matrix_to_axis_angle(palm_rot.transpose(-1, -2) @ obj_rot)
        local_c = (palm_rot.transpose(-1, -2) @ (centres[:, 0] - translation)[..., None])[..., 0]
        phi[:, 6:9] = local_c - offset
    error = (hand.centres - c).norm(dim=-1)
    axis_error = (_half_axes(hand.radii, hand.rotations) - _half_axes(r, rot)).norm(dim=-2)
    return InverseResult(beta, theta, phi, translation, error, axis_error.amax(-1))


def _half_axes(radii: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """(..., 3) radii, (..., 3, 3) rotations -> (..., 3, 3) half-axes, column i = R[:, i] r_i."""
    return rotations * radii[..., None, :]


_CHAINS = torch.tensor([(0, *links) for links in FINGERS.values()])  # (5, 4): palm, 3 links


def _finger_structure(model: HandModel, **kw) -> tuple[torch.Tensor, torch.Tensor]:
    """The constant part of :func:`jacobian_blocks`, for finger f's chain ``_CHAINS[f]`` (links
    k = palm, 1st, 2nd, 3rd) and its links m = 1st..3rd: ``below`` (4, 3), 1 where m is k or
    hangs from it; ``lever`` (5, 4, 3, 3), d c_m / d beta_k,i in units of a_k,i: minus
    anchor_m,i for k = m, attach_n,i - anchor_k,i above m (n the child of k towards m: that
    joint moves with k's surface, k's centre with k's own anchor)."""
    attach, anchor = model.attach.to(**kw), model.anchor.to(**kw)
    below = torch.tensor([[float(k <= m + 1) for m in range(3)] for k in range(4)], **kw)
    lever = torch.zeros(len(_CHAINS), 4, 3, 3, **kw)
    for f, chain in enumerate(_CHAINS.tolist()):
        for m in range(3):
            lever[f, m + 1, m] = -anchor[chain[m + 1]]
            for k in range(m + 1):
                lever[f, k, m] = attach[chain[k + 1]] - anchor[chain[k]]
    return below, lever


def jacobian_blocks(model: HandModel, state: EllipsoidState) -> tuple[torch.Tensor, torch.Tensor]:
    """The Jacobian of the posed hand links' centres and half-axes, at ``state`` (the output of
    :meth:`HandModel.pose`, B samples, 16 or 17 ellipsoids), in its nonzero blocks.

    Parameters: beta (16 x 3); delta (16 x 3) [rad], increments of the joint rotations,
    ``exp(theta_k) -> exp(theta_k) exp(delta_k)``; the palm centre (3) [m]. Outputs per link m:
    the centre c_m (3) [m], then the half-axes ``a_m[row, i] = R_m[row, i] r_m,i`` (9,
    row-major) [m]. Returns ``palm`` (B, 12, 9): the palm's outputs by (beta_0, delta_0, palm
    centre); ``fingers`` (B, 5, 36, 27): for the fingers in :data:`~.topology.FINGERS` order,
    the outputs of their three links by (beta_k, delta_k for k = palm, 1st, 2nd, 3rd link; palm
    centre). Nothing else is nonzero: a finger moves with the palm and itself only.

    Analytic: delta_k turns link k and all below it about k's joint (the palm about its
    centre) by ``omega = R_k delta_k``, so a centre there moves by ``omega x (c - joint_k)``
    and a half-axis a by ``omega x a``; beta_k,i scales a_k,i, moves link k's centre by
    ``-anchor_k,i a_k,i`` and everything below k by ``(attach_n,i - anchor_k,i) a_k,i``; the
    palm centre moves every centre.
    """
    kw = {"dtype": state.centres.dtype, "device": state.centres.device}
    s = state.hand if state.centres.shape[1] == N_LINKS + 1 else state
    batch = s.centres.shape[0]
    below, lever = _finger_structure(model, **kw)
    axes = _half_axes(s.radii, s.rotations)  # (B, 16, row, i)
    pivot = s.centres + (axes * model.anchor.to(**kw)[:, None, :]).sum(-1)  # (B, 16, 3) joints
    eye = torch.eye(3, **kw)

    palm_c = s.centres.new_zeros(batch, 3, 9)  # c_0 moves with the palm centre only
    palm_c[:, :, 6:] = eye
    palm_a = s.centres.new_zeros(batch, 3, 3, 9)  # (row, i, parameter)
    for i in range(3):
        palm_a[:, :, i, i] = axes[:, 0, :, i]
    palm_a[..., 3:6] = (-skew(axes[:, 0].transpose(-1, -2)) @ s.rotations[:, :1]).transpose(1, 2)
    palm = torch.cat((palm_c, palm_a.flatten(1, 2)), 1)
    chain, links = _CHAINS.to(kw["device"]), _CHAINS[:, 1:].to(kw["device"])
    axes_k, rot_k, pivot_k = axes[:, chain], s.rotations[:, chain], pivot[:, chain]
    centres_m, axes_m = s.centres[:, links], axes[:, links].transpose(-1, -2)  # (B, 5, m, i, 3)
    mask = below.T[None, None, :, None, :, None]  # (m, k) as (.., m, row, k, j)
    c_beta = torch.einsum("bfkri,fkmi->bfmrki", axes_k, lever)
    c_delta = (torch.einsum("bfmrs,bfksj->bfmrkj", -skew(centres_m), rot_k)
               + (skew(pivot_k) @ rot_k).permute(0, 1, 3, 2, 4)[:, :, None]) * mask
    a_beta = s.centres.new_zeros(batch, 5, 3, 3, 3, 4, 3)  # (.., m, row, i, k, i')
    for m in range(3):
        for i in range(3):
            a_beta[:, :, m, :, i, m + 1, i] = axes_m[:, :, m, i]
    a_delta = torch.einsum("bfmirs,bfksj->bfmrikj", -skew(axes_m), rot_k) * mask[..., None, :, :]
    rows_c = torch.cat((c_beta, c_delta), -1).flatten(-2)  # (B, 5, m, 3, 24)
    rows_a = torch.cat((a_beta, a_delta), -1).flatten(-2).flatten(3, 4)  # (B, 5, m, 9, 24)
    t_cols = torch.cat((eye.expand(batch, 5, 3, 3, 3),
                        s.centres.new_zeros(batch, 5, 3, 9, 3)), 3)
    fingers = torch.cat((torch.cat((rows_c, rows_a), 3), t_cols), -1)  # (B, 5, m, 12, 27)
    return palm, fingers.reshape(batch, 5, 36, 27)


# The palm's parameters among a finger block's 27 columns, and the finger's own.
_PALM_COLS = torch.tensor([0, 1, 2, 3, 4, 5, 24, 25, 26])
_OWN_COLS = torch.arange(6, 24)


def _fit(model: HandModel, beta, joint_rots, translation, c, r, rot, iterations: int):
    """Levenberg-Marquardt (Marquardt's diagonal scaling) of (beta (B, 16, 3), joint_rots
    (B, 16, 3, 3), translation (B, 3)) to the link centres c (B, 16, 3) and the descriptions
    (r, rot) (module docstring). The normal equations are an arrow: the palm's 9 parameters
    against every finger's 18, the fingers' blocks apart, so they are solved through the palm's
    Schur complement. Every sample has its own damping and stop: a step is taken where it
    lowers the sample's cost, and a sample stops once a step gains less than _FIT_RTOL of its
    cost."""
    kw = {"dtype": c.dtype, "device": c.device}
    n, batch = N_LINKS, c.shape[0]
    w = torch.tensor([_CENTRE_WEIGHT] * 3 + [_AXIS_WEIGHT] * 9, **kw)
    target = torch.cat((c, _half_axes(r, rot).flatten(-2)), -1) * w  # (B, 16, 12)
    links = _CHAINS[:, 1:].to(kw["device"])
    palm_cols, own_cols = _PALM_COLS.to(kw["device"]), _OWN_COLS.to(kw["device"])

    def evaluate(b, jr, t):
        s = model.pose(b, jr, translation=t).hand
        res = torch.cat((s.centres, _half_axes(s.radii, s.rotations).flatten(-2)), -1) * w
        res = res - target
        return s, res, res.square().sum((1, 2))

    def solve(state, res, damping):
        palm_j, fing_j = jacobian_blocks(model, state)
        palm_j, fing_j = palm_j * w[:, None], fing_j * w.repeat(3)[:, None]
        res_f = res[:, links].flatten(2)  # (B, 5, 36)
        h_f = fing_j.transpose(-1, -2) @ fing_j  # (B, 5, 27, 27)
        g_f = (fing_j.transpose(-1, -2) @ res_f[..., None])[..., 0]  # (B, 5, 27)
        lam = damping[:, None, None]
        h_pp = palm_j.transpose(1, 2) @ palm_j + h_f[:, :, palm_cols][..., palm_cols].sum(1)
        g_p = (palm_j.transpose(1, 2) @ res[:, 0, :, None])[..., 0] + g_f[:, :, palm_cols].sum(1)
        h_ff = h_f[:, :, own_cols][..., own_cols]  # (B, 5, 18, 18)
        h_fp = h_f[:, :, own_cols][..., palm_cols]  # (B, 5, 18, 9)
        h_pp = h_pp + lam * torch.diag_embed(torch.diagonal(h_pp, dim1=-2, dim2=-1))
        h_ff = h_ff + lam[..., None] * torch.diag_embed(torch.diagonal(h_ff, dim1=-2, dim2=-1))
        # H_ff^-1 [H_fp, g_f] through the inverse: LAPACK's solve with several right-hand sides
        # (trsm) rounds differently with the thread count, and a converted dataset must not.
        inv_f = torch.cholesky_inverse(torch.linalg.cholesky_ex(h_ff)[0])
        sol = inv_f @ torch.cat((h_fp, g_f[:, :, own_cols, None]), -1)
        schur = h_pp - (h_fp.transpose(-1, -2) @ sol[..., :9]).sum(1)
        chol_p, _ = torch.linalg.cholesky_ex(schur)
        x_p = torch.cholesky_solve(g_p[..., None] - (h_fp.transpose(-1, -2) @ sol[..., 9:]).sum(1),
                                   chol_p)  # (B, 9, 1), one right-hand side
        x_f = sol[..., 9] - (sol[..., :9] @ x_p[:, None])[..., 0]  # (B, 5, 18)
        d_beta, d_rot = c.new_zeros(batch, n, 3), c.new_zeros(batch, n, 3)
        d_beta[:, 0], d_rot[:, 0] = -x_p[:, 0:3, 0], -x_p[:, 3:6, 0]
        own = x_f.view(batch, 5, 3, 6)
        d_beta[:, links.flatten()] = -own[..., :3].flatten(1, 2)
        d_rot[:, links.flatten()] = -own[..., 3:].flatten(1, 2)
        return d_beta, d_rot, -x_p[:, 6:, 0]

    state, res, cost = evaluate(beta, joint_rots, translation)
    damping = torch.full((batch,), 1e-3, **kw)
    done = cost == 0
    for _ in range(iterations):
        if bool(done.all()):
            break
        d_beta, d_rot, d_t = solve(state, res, damping)
        new = (beta + d_beta, joint_rots @ axis_angle_to_matrix(d_rot), translation + d_t)
        new_state, new_res, new_cost = evaluate(*new)
        ok = (new_cost < cost) & ~done
        beta = torch.where(ok[:, None, None], new[0], beta)
        joint_rots = torch.where(ok[:, None, None, None], new[1], joint_rots)
        translation = torch.where(ok[:, None], new[2], translation)
        state = EllipsoidState(*(torch.where(ok.view(-1, *[1] * (a.ndim - 1)), a1, a)
                                 for a, a1 in zip(state, new_state, strict=True)))
        done = done | (ok & (cost - new_cost <= _FIT_RTOL * cost))
        res = torch.where(ok[:, None, None], new_res, res)
        cost = torch.where(ok, new_cost, cost)
        damping = torch.where(ok, damping / 3.0, damping * 4.0)
    return beta, joint_rots, translation
