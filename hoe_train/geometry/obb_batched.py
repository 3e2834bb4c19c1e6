"""Batched minimum-volume oriented bounding boxes in torch (paper Sec. 3.1, "Mesh conversion").

The paper turns every skinning-weight segment of a hand mesh into the ellipsoid inscribed in the
segment's oriented bounding box (OBB). :func:`~hoe_train.geometry.fitting.fit_obb_ellipsoid`
does this one segment at a time with trimesh and scipy (milliseconds per segment); converting a
dataset of 16 segments per frame needs the same fit for thousands of segments at once. No
library offers a batched OBB in torch, so this one is written by hand here.

Method, vectorised over the batch (a fixed number of tensor operations, no per-element loop):

- the move is an axis sweep: turning a box about one of its axes leaves its extent along that
  axis unchanged, so the best turn is the minimum-area rectangle of the points projected onto
  the plane of the two other axes. That rectangle has a side flush with an edge of the 2D convex
  hull (rotating calipers), so the sweep finds the support points of the projection in
  ``_CALIPER_DIRECTIONS`` directions around the circle, takes the edges between consecutive
  support points as candidate side directions, scores every candidate from those support points
  alone, and measures the best few exactly, together with the current box: a sweep never makes
  a box larger. (Hull vertices that no sampled direction picks make some candidates chords; the
  exact check keeps their error from ever enlarging a box.)
- coordinate descent: sweeps about the three axes in turn, for ``rounds`` rounds; after the
  first round (which mostly decides the basin) only the best few boxes of each element go on,
  swept with more support directions;
- starts. A global search (``init`` None) takes the principal axes and ``n_directions`` axis
  directions spread over the half-sphere, each completed by one sweep about it (trimesh's search
  does the same with the hull's face normals), and descends from the ``keep`` smallest. With
  ``init`` (warm starts, e.g. the boxes of the same segment in another pose, turned by the
  segment's motion) it descends from those and the principal axes.

The smallest box found is kept: never larger than the principal-axes box nor than any start. It
is a local minimum of the volume; the global one is not guaranteed. Against
``trimesh.bounds.oriented_bounds(points, angle_digits=6)`` (which only tries boxes with a face on
a hull face) the global search was as small or smaller (within 0.1%) on 95-100% of random point
clouds and never more than 0.6% larger; often it is smaller by more than 1%
(``tests/test_obb_batched.py``, ``bench/convert.py``).
"""

from __future__ import annotations

import functools
import itertools
import math

import torch

__all__ = ["obb_batched", "obb_local_minima", "box_volume", "box_agreement"]

# Relative spread below which a point set counts as flat (one box extent would be zero).
_FLAT_TOL = 1e-6
_CALIPER_DIRECTIONS = 32  # support directions per sweep (a multiple of 4)
_CHECKED = 3  # candidate rectangles per sweep measured exactly
_ROUNDS = 2
# Global search: half-sphere axis directions, starts that descend, and of those the ones that
# go on after the first round, swept with more support directions there (fewer chords among the
# candidate edges: a closer optimum).
_DIRECTIONS = 64
_KEEP = 8
_SURVIVORS = 4
_POLISH_DIRECTIONS = 128
# Warm starts: the same, for the single box that goes on after the first round.
_WARM_SURVIVORS = 1
_WARM_POLISH_DIRECTIONS = 64
# Bound on the elements of one (chunk, directions, points) projection tensor: a chunk stays in
# the L2 cache.
_CHUNK_ELEMENTS = 1 << 16


def box_volume(points: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """Volume [m^3] (B,) of the box with axes ``rotations`` (B, 3, 3) (columns) that bounds
    ``points`` (B, P, 3) [m]: the product of the extents of the points along the columns."""
    local = points @ rotations
    return (local.amax(1) - local.amin(1)).prod(-1)


def _shape(x) -> object:
    return tuple(x.shape) if hasattr(x, "shape") else type(x).__name__


def _first(flags: torch.Tensor, k: int = 5) -> list[int]:
    return torch.nonzero(flags).flatten()[:k].tolist()


def _prepare(points, mask):
    """Checks; returns the centroids (B, 3), the centred points (B, 3, P) with invalid ones at
    the centroid (inside the hull: they change no extent), and the principal axes (B, 3, 3)."""
    if not torch.is_tensor(points) or points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"obb_batched: points must be a tensor of shape (B, P, 3), got "
                         f"{_shape(points)}")
    if not points.is_floating_point():
        raise ValueError(f"obb_batched: points must be floating point, got {points.dtype}")
    batch, n = points.shape[:2]
    if batch == 0:
        raise ValueError("obb_batched: points must hold at least one point set, got B = 0")
    if mask is None:
        mask = torch.ones(batch, n, dtype=torch.bool, device=points.device)
    elif not torch.is_tensor(mask) or tuple(mask.shape) != (batch, n):
        raise ValueError(f"obb_batched: mask must have shape (B, P) = ({batch}, {n}), got "
                         f"{_shape(mask)}")
    mask = mask.to(device=points.device, dtype=torch.bool)
    bad = (mask & ~torch.isfinite(points).all(-1)).any(-1)
    if bad.any():
        raise ValueError(f"obb_batched: points must be finite where valid; batch elements "
                         f"{_first(bad)} hold NaN or inf")
    count = mask.sum(-1)
    if (count < 4).any():
        few = count < 4
        raise ValueError(f"obb_batched: every batch element needs >= 4 valid points; elements "
                         f"{_first(few)} have {count[few][:5].tolist()}")
    dtype = points.dtype
    w = mask.to(dtype)
    mean = (points * w[..., None]).sum(1) / w.sum(1, keepdim=True)
    x = torch.where(mask[..., None], points - mean[:, None], torch.zeros((), dtype=dtype,
                                                                        device=points.device))
    evals, evecs = torch.linalg.eigh((x.transpose(1, 2) @ x) / w.sum(1)[:, None, None])
    flat = evals[:, 0] <= (_FLAT_TOL**2) * evals[:, 2].clamp_min(torch.finfo(dtype).tiny)
    if flat.any():
        raise ValueError(f"obb_batched: batch elements {_first(flat)} are flat (all valid points "
                         "coplanar or collinear): the box would have a zero extent")
    return mean, x.transpose(1, 2).contiguous(), evecs


def _proper(rot: torch.Tensor) -> torch.Tensor:
    """Flip the first column where det < 0 (the same box, a proper rotation)."""
    sign = torch.where(torch.linalg.det(rot) < 0, -1.0, 1.0).to(rot)
    return torch.cat((rot[..., :1] * sign[..., None, None], rot[..., 1:]), -1)


@functools.lru_cache(maxsize=8)
def _symmetries(dtype, device) -> torch.Tensor:
    """The 24 proper signed permutation matrices (24, 3, 3): R Q is the same box as R."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            q = torch.zeros(3, 3, dtype=torch.float64)
            q[list(perm), [0, 1, 2]] = torch.tensor(signs, dtype=torch.float64)
            if torch.linalg.det(q) > 0:
                mats.append(q)
    return torch.stack(mats).to(dtype=dtype, device=device)


@functools.lru_cache(maxsize=8)
def _circle(m: int, dtype, device) -> torch.Tensor:
    """m support directions (m, 2), half a step off the axes: a sweep leaves a side flush with
    a hull edge, whose two ends then tie along that axis, and an axis direction would pick one
    of them by rounding (a different box after a 1-ulp change of the input)."""
    a = (torch.arange(m, dtype=torch.float64) + 0.5) * (2 * math.pi / m)
    return torch.stack((a.cos(), a.sin()), -1).to(dtype=dtype, device=device)


def _chunks(n: int, per_row: int):
    step = max(1, _CHUNK_ELEMENTS // max(per_row, 1))
    return [slice(lo, lo + step) for lo in range(0, n, step)]


def _widths(uv: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Extents (B, D) of the 2D points ``uv`` (B, 2, P) along the directions ``dirs`` (B, D, 2)."""
    out = uv.new_empty(uv.shape[0], dirs.shape[1])
    for s in _chunks(uv.shape[0], dirs.shape[1] * uv.shape[2]):
        proj = dirs[s] @ uv[s]  # (b, D, P); amax and amin apart: torch.aminmax is slower here
        out[s] = proj.amax(-1) - proj.amin(-1)
    return out


def _best_rectangle(uv: torch.Tensor, m: int) -> torch.Tensor:
    """The turn [rad] (B,) in [-pi/4, pi/4] of the smallest-area rectangle around the 2D points
    ``uv`` (B, 2, P), from ``m`` support directions; 0 (the current axes) unless a turn is
    strictly smaller."""
    circle = _circle(m, uv.dtype, uv.device)
    support = torch.empty(uv.shape[0], m, dtype=torch.long, device=uv.device)
    for s in _chunks(uv.shape[0], m * uv.shape[2]):
        support[s] = (circle @ uv[s]).max(-1).indices
    sx, sy = uv.gather(2, support[:, None].expand(-1, 2, -1)).unbind(1)  # (B, M) each, CCW
    # Edge e from support m to m + 1 and its outward normal d = (e_y, -e_x): d lies between
    # directions m and m + 1, so the sides facing d turned by q quarter turns (q = 1, 2, 3)
    # touch support m + q M / 4 or the next one. Unnormalised: |e|^2 divides the area.
    ex, ey = sx.roll(-1, 1) - sx, sy.roll(-1, 1) - sy

    def side(q: int, ux: torch.Tensor, uy: torch.Tensor, pick):
        a, b = -q * m // 4, -q * m // 4 - 1
        return pick(sx.roll(a, 1) * ux + sy.roll(a, 1) * uy,
                    sx.roll(b, 1) * ux + sy.roll(b, 1) * uy)

    width_d = sx * ey - sy * ex - side(2, ey, -ex, torch.minimum)
    width_e = side(1, ex, ey, torch.maximum) - side(3, ex, ey, torch.minimum)
    len2 = ex * ex + ey * ey
    area = (width_d * width_e / len2).masked_fill(len2 == 0, float("inf"))
    top = area.topk(_CHECKED, dim=1, largest=False).indices
    cand = torch.atan2(-ex.gather(1, top), ey.gather(1, top))  # the angle of d
    cand = cand - (math.pi / 2) * torch.round(cand / (math.pi / 2))
    cand = torch.cat((torch.zeros_like(cand[:, :1]), cand), 1)  # the current axes first
    c, s = torch.cos(cand), torch.sin(cand)
    w = _widths(uv, torch.cat((torch.stack((c, s), -1), torch.stack((-s, c), -1)), 1))
    k = cand.shape[1]
    return cand.gather(1, (w[:, :k] * w[:, k:]).argmin(1, keepdim=True))[:, 0]


def _sweep(local: torch.Tensor, rot: torch.Tensor, axis: int, m: int = _CALIPER_DIRECTIONS):
    """Turn every box about its ``axis`` column to the minimum-area cross-section.

    local (B, 3, P): the points in the box frame (rows = box axes); rot (B, 3, 3). Returns both,
    updated."""
    i, j = [a for a in range(3) if a != axis]
    ang = _best_rectangle(local[:, [i, j]], m)
    c, s = torch.cos(ang)[:, None], torch.sin(ang)[:, None]
    # New axes e_i' = c e_i + s e_j, e_j' = -s e_i + c e_j (the rectangle's side normals); only
    # rows i, j of the local points and columns i, j of the rotation change.
    li, lj = local[:, i], local[:, j]
    ri, rj = rot[:, :, i], rot[:, :, j]
    local, rot = local.clone(), rot.clone()
    local[:, i], local[:, j] = c * li + s * lj, c * lj - s * li
    rot[:, :, i], rot[:, :, j] = c * ri + s * rj, c * rj - s * ri
    return local, rot


def _descend(xt: torch.Tensor, rot: torch.Tensor, rounds: int, batch: int, *,
             first_axis: int = 2, survivors: int | None = None,
             polish: int = _CALIPER_DIRECTIONS):
    """Coordinate descent from the boxes ``rot`` (batch * S, 3, 3) around ``xt`` (batch * S, 3,
    P), start-minor. After the first round only the ``survivors`` smallest boxes of each
    element go on, if given (the first round mostly decides the basin), swept with ``polish``
    support directions."""
    local = rot.transpose(1, 2) @ xt
    axes = [(first_axis + n) % 3 for n in range(3)]
    for r in range(rounds):
        n = local.shape[0] // batch
        if r == 1 and survivors is not None and n > survivors:
            rows = _rows(_log_volume(local).view(batch, n), survivors)
            local, rot = local[rows], rot[rows]
        m = _CALIPER_DIRECTIONS if r == 0 else polish
        for axis in axes:
            local, rot = _sweep(local, rot, axis, m)
    return local, rot


def _log_volume(local: torch.Tensor) -> torch.Tensor:
    return torch.log(local.amax(-1) - local.amin(-1)).sum(-1)


@functools.lru_cache(maxsize=8)
def _half_sphere(n: int, dtype, device) -> torch.Tensor:
    """n frames (n, 3, 3) whose third columns are near-uniform directions with z >= 0."""
    k = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - k / n
    rho = torch.sqrt(1.0 - z * z)
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    d = torch.stack((rho * torch.cos(phi), rho * torch.sin(phi), z), -1)
    helper = torch.where(d[:, :1].abs() < 0.9, torch.tensor([1.0, 0.0, 0.0], dtype=d.dtype),
                         torch.tensor([0.0, 1.0, 0.0], dtype=d.dtype))
    a = torch.linalg.cross(helper, d)
    a = a / a.norm(dim=-1, keepdim=True)
    return torch.stack((a, torch.linalg.cross(d, a), d), -1).to(dtype=dtype, device=device)


def _rows(vol: torch.Tensor, keep: int) -> torch.Tensor:
    """Flat row ids (B * keep,) of the ``keep`` smallest entries of each row of ``vol`` (B, S),
    for tensors laid out (B * S, ...) start-minor."""
    batch, n = vol.shape
    idx = vol.topk(keep, dim=1, largest=False).indices
    return (torch.arange(batch, device=vol.device)[:, None] * n + idx).reshape(-1)


def _global_search(xt, pca, n_directions, keep, rounds, survivors=_SURVIVORS):
    """Descended boxes (B * n, ...) of the global search: local (., 3, P), rot (., 3, 3); n =
    ``survivors`` (all ``keep`` descents if None)."""
    batch = xt.shape[0]
    frames = pca[:, None] @ _half_sphere(n_directions, xt.dtype, xt.device)
    starts = torch.cat((pca[:, None], frames), 1).reshape(-1, 3, 3)
    n_starts = n_directions + 1
    rep = xt.repeat_interleave(n_starts, 0)
    local, starts = _sweep(starts.transpose(1, 2) @ rep, starts, 2)
    rows = _rows(_log_volume(local).view(batch, n_starts), min(keep, n_starts))
    # The sweep about the third axis is done: the descent starts with the first.
    return _descend(rep[rows], starts[rows], rounds, batch, first_axis=0,
                    survivors=survivors, polish=_POLISH_DIRECTIONS)


def _finish(mean, xt, pca, local, rot):
    """Best of the boxes (B, S, ...) per element, never worse than the principal axes; sorted
    axes, proper rotation, centre."""
    batch = xt.shape[0]
    n = local.shape[0] // batch
    pick = _rows(_log_volume(local).view(batch, n), 1)
    local, rot = local[pick], rot[pick]
    pca_local = pca.transpose(1, 2) @ xt
    worse = _log_volume(local) > _log_volume(pca_local)
    rot = torch.where(worse[:, None, None], pca, rot)
    local = torch.where(worse[:, None, None], pca_local, local)
    order = (local.amax(-1) - local.amin(-1)).argsort(-1)
    rot = _proper(rot.gather(2, order[:, None, :].expand(-1, 3, -1)))
    local = rot.transpose(1, 2) @ xt
    lo, hi = local.amin(-1), local.amax(-1)
    return mean + (rot @ (0.5 * (lo + hi))[..., None])[..., 0], 0.5 * (hi - lo), rot


def obb_batched(
    points: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    init: torch.Tensor | None = None,
    n_directions: int | None = None,
    keep: int | None = None,
    rounds: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Oriented bounding boxes of B point sets, as ellipsoids (``fit_obb_ellipsoid``'s convention).

    points: (B, P, 3) [m], float32 or float64, any frame; mask: (B, P) bool or None, the valid
    points (each element needs >= 4 valid, non-coplanar ones). ``init``: None for a global search
    (``n_directions`` axis directions, descents from the ``keep`` best), or warm starts (B, 3, 3)
    / (B, S, 3, 3) (columns = box axes, any order or handedness) to descend from, with the
    principal axes. ``rounds`` of coordinate descent (module docstring). None: the module's
    defaults (64 directions, 8 descents, 2 rounds).

    Returns, in the points' frame and dtype: ``centres`` (B, 3) [m], the box centres; ``radii``
    (B, 3) [m], half the box's edge lengths in ascending order; ``rotations`` (B, 3, 3), proper,
    local-to-outer, column k the direction of the edge of radius k. The box is never larger than
    the principal-axes box, nor than any ``init`` box.
    """
    mean, xt, pca = _prepare(points, mask)
    batch = xt.shape[0]
    n_directions = _DIRECTIONS if n_directions is None else int(n_directions)
    keep = _KEEP if keep is None else int(keep)
    rounds = _ROUNDS if rounds is None else int(rounds)
    if init is None:
        if n_directions < 0 or keep < 1 or rounds < 0:
            raise ValueError(f"obb_batched: need n_directions >= 0, keep >= 1, rounds >= 0, got "
                             f"{n_directions}, {keep}, {rounds}")
        local, rot = _global_search(xt, pca, n_directions, keep, rounds)
    else:
        if not torch.is_tensor(init) or init.ndim not in (3, 4) or init.shape[0] != batch \
                or tuple(init.shape[-2:]) != (3, 3):
            raise ValueError(f"obb_batched: init must have shape (B, 3, 3) or (B, S, 3, 3) with "
                             f"B = {batch}, got {_shape(init)}")
        init = init.to(pca).reshape(batch, -1, 3, 3)
        eye = torch.eye(3, dtype=init.dtype, device=init.device)
        if not torch.allclose(init.transpose(-1, -2) @ init, eye.expand_as(init), atol=1e-4):
            raise ValueError("obb_batched: init must hold orthonormal matrices (box axes as "
                             "columns)")
        starts = torch.cat((pca[:, None], init), 1)
        n = starts.shape[1]
        local, rot = _descend(xt.repeat_interleave(n, 0), starts.reshape(-1, 3, 3), rounds,
                              batch, survivors=_WARM_SURVIVORS, polish=_WARM_POLISH_DIRECTIONS)
    return _finish(mean, xt, pca, local, rot)


def obb_local_minima(
    points: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    k: int = 8,
    n_directions: int = 64,
    keep: int = 16,
    rounds: int = 3,
    min_angle: float = math.radians(3.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``k`` distinct small boxes of each point set, as warm starts for other poses.

    points (B, P, 3) [m], mask (B, P) as in :func:`obb_batched`. A global search with ``keep``
    descents; the results, smallest first, that differ from every smaller one by more than
    ``min_angle`` [rad] (modulo the box's 24 symmetries). Returns proper rotations (B, k, 3, 3)
    (columns = box axes, local-to-outer, in no particular order) and their log-volumes (B, k)
    [log m^3]; where fewer than ``k`` are distinct, the smallest box fills the rest.
    """
    _, xt, pca = _prepare(points, mask)
    batch = xt.shape[0]
    local, rot = _global_search(xt, pca, n_directions, keep, rounds, survivors=None)
    n = local.shape[0] // batch
    lv = _log_volume(local).view(batch, n)
    order = lv.argsort(1)
    lv = lv.gather(1, order)
    rot = rot.view(batch, n, 3, 3).gather(1, order[..., None, None].expand(-1, -1, 3, 3))
    sym = _symmetries(rot.dtype, rot.device)
    # Unfilled slots hold the smallest box, which is chosen anyway.
    out_rot = rot[:, :1].repeat(1, k, 1, 1)
    out_lv = lv[:, :1].repeat(1, k)
    count = torch.ones(batch, dtype=torch.long, device=rot.device)
    for i in range(1, n):
        # cos of the angle between rot_i and a chosen box R Q is (trace(R^T rot_i Q) - 1) / 2.
        rel = out_rot.transpose(-1, -2) @ rot[:, i, None]  # (B, k, 3, 3)
        trace = torch.einsum("bjkl,qlk->bjq", rel, sym).amax(-1)  # (B, k)
        new = ((trace - 1) / 2 < math.cos(min_angle)).all(1) & (count < k)
        b = torch.nonzero(new).flatten()
        out_rot[b, count[b]] = rot[b, i]
        out_lv[b, count[b]] = lv[b, i]
        count[b] += 1
    return _proper(out_rot), out_lv


def box_agreement(
    radii: torch.Tensor,
    rotations: torch.Tensor,
    ref_radii: torch.Tensor,
    ref_rotations: torch.Tensor,
    *,
    distinct: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor]:
    """How closely two boxes agree, up to their symmetries: for comparing with a reference fit.

    radii, ref_radii (B, 3) [m] (any order); rotations, ref_rotations (B, 3, 3), columns the axes
    of the matching radii. Returns the largest relative difference of the sorted radii (B,) and
    the largest angle [rad] (B,) between matching axes (sorted by radius, sign-free), taken only
    over the axes whose reference radius differs from the other two by more than ``distinct``
    (relative): the direction of an axis among equal radii is arbitrary. 0 where no axis is
    distinct (a cube)."""
    r, i = radii.sort(-1)
    q, j = ref_radii.sort(-1)
    a = rotations.gather(-1, i[..., None, :].expand_as(rotations))
    b = ref_rotations.gather(-1, j[..., None, :].expand_as(ref_rotations))
    rel = (r / q - 1).abs().amax(-1)
    cos = (a * b).sum(-2).abs().clamp(max=1.0)
    angle = torch.acos(cos)  # (B, 3)
    gap = (q[..., :, None] / q[..., None, :] - 1).abs()
    gap = gap + torch.eye(3, dtype=q.dtype, device=q.device) * 1e9  # not against itself
    sep = gap.amin(-1) > distinct
    return rel, torch.where(sep, angle, torch.zeros_like(angle)).amax(-1)
