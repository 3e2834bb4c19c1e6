"""Plausible hand-object grasps without a physics engine, for the synthetic dataset.

A grasp is built in the palm frame of the hand template (``hoe_train/hand/template.py``):

1. a hand shape: a global log-scale ``s ~ U(-0.15, 0.15)`` plus per-axis noise, ``beta = s + eps``;
2. the object ellipsoid (radii = half the object's bounding box) at a random orientation, laid
   against the palmar face (-z) with a small random gap and an offset towards the fingers;
3. random finger spreads within the anatomical limits, then every finger closed joint by joint
   (MCP, PIP, DIP; the thumb's CMC, MCP, IP): each flexion is swept from its lower limit and
   stopped at the first angle where one of the moving segments meets the object (surface
   samples of the segments tested against the object's implicit function, paper Eq. 1), refined
   by a second, finer sweep and set midway into the last step; a joint whose sweep meets nothing
   stops at its closest approach, so that the next joint can still reach;
4. Gaussian pose noise on the flexions, clipped to the limits;
5. rejection of samples whose deepest hand point lies more than ``max_penetration`` inside the
   object (a radial estimate, an upper bound of the true depth).

Everything is batched in torch (float64) and deterministic for a ``torch.Generator``. The result
is in the palm frame; the caller puts it in front of a camera (``root_rotation``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import torch

from ..constant_cache import constant_cache
from ..geometry.fitting import disambiguate_axes
from ..geometry.rotations import matrix_to_axis_angle, quaternion_to_matrix
from ..geometry.sphere import sphere_directions
from ..hand.dof import hinges, joint_limits, vartheta_to_matrices, vartheta_to_theta
from ..hand.model import HandModel
from ..hand.topology import FINGERS

__all__ = ["GraspConfig", "GraspBatch", "sample_grasps", "max_penetration_depth",
           "shared_hand_model"]

F64 = torch.float64


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Knobs of :func:`sample_grasps` (lengths in metres, angles in radians)."""

    shape_scale: float = 0.15  # global log-scale of the hand, uniform in +-this
    shape_noise: float = 0.04  # per-axis log-radius noise (std)
    gap: tuple[float, float] = (0.0, 0.002)  # palm-object gap before closing [m]
    offset_x: tuple[float, float] = (0.0, 0.035)  # object centre towards the fingers [m]
    offset_y: tuple[float, float] = (-0.015, 0.015)
    pose_noise: float = 0.02  # std of the flexion noise after closing [rad]
    max_penetration: float = 0.005  # [m], deeper samples are rejected
    coarse_steps: int = 12
    fine_steps: int = 6
    contact_points: int = 48  # surface samples per segment for the contact tests
    max_rounds: int = 20  # resampling rounds for rejected samples
    # Candidates per rejected sample in each later round (the first that passes is kept): up
    # to retry_candidates, as many as keep a round within retry_share of the batch's rows. On
    # a GPU a round costs about the same at 3 rows as at 256 (it is bound by kernel launches),
    # so fewer, wider retry rounds are faster; on a CPU the rows cost compute, hence the cap.
    retry_candidates: int = 8
    retry_share: float = 0.5

    def __post_init__(self):
        if int(self.retry_candidates) < 1 or int(self.max_rounds) < 1:
            raise ValueError(f"GraspConfig: retry_candidates ({self.retry_candidates}) and "
                             f"max_rounds ({self.max_rounds}) must be >= 1")
        if not 0 < self.retry_share <= 1:
            raise ValueError(f"GraspConfig: retry_share must be in (0, 1], got "
                             f"{self.retry_share}")


@dataclasses.dataclass
class GraspBatch:
    """N grasps in the palm frame: beta (N, 16, 3), theta (N, 16, 3) with theta[:, 0] = 0,
    phi (N, 9) (object relative to the palm, paper Eq. 2), vartheta (N, 23), object_radii
    (N, 3) [m] (the object's own half-extents, before canonicalisation), object_rotation
    (N, 3, 3) and object_centre (N, 3) [m] of the object's own frame in the palm frame, and
    penetration (N,) [m], the deepest hand point inside the object."""

    beta: torch.Tensor
    theta: torch.Tensor
    phi: torch.Tensor
    vartheta: torch.Tensor
    object_radii: torch.Tensor
    object_rotation: torch.Tensor
    object_centre: torch.Tensor
    penetration: torch.Tensor


def _uniform(gen, shape, lo, hi, device=None):
    # Random numbers always come from the CPU generator, so that a seed gives the same grasps
    # on every device. non_blocking: a copy from pageable memory that does not wait for the
    # GPU's queue (a blocking one synchronises the stream, and the sweeps launch thousands of
    # small kernels that would stop overlapping with the host).
    return (lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=F64)).to(
        device, non_blocking=True)


def _normal(gen, shape, device=None):
    return torch.randn(shape, generator=gen, dtype=F64).to(device, non_blocking=True)


@functools.lru_cache(maxsize=8)
def shared_hand_model(device: torch.device) -> HandModel:
    """The default-template hand model on ``device``, made once (its buffers would be copied
    to the device at every call otherwise). Shared: only called, never modified."""
    return HandModel().to(device)


@constant_cache(maxsize=8)
def _indices(device: torch.device) -> dict:
    """Index tensors of the sweeps on ``device``: indexing a device tensor with a Python list
    copies the list to the device (a stream synchronisation) at every use."""
    flex = _flex_index()
    put = functools.partial(torch.tensor, dtype=torch.long, device=device)
    out = {"spread": put([3 + i for i, h in enumerate(hinges(20)) if h.axis == 2]),
           "flex": put(list(flex.values()))}
    for level in range(3):
        joints = [chain[level] for chain in FINGERS.values()]
        moving = [list(chain[level:]) for chain in FINGERS.values()]
        out[level] = {"cols": put([flex[k] for k in joints]), "moving": moving,
                      "links": put([k + 1 for chain in moving for k in chain])}
    out["up"] = torch.tensor([0.0, 0.0, 1.0], dtype=F64, device=device)
    return out


def random_rotations(n: int, gen: torch.Generator, device=None) -> torch.Tensor:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    return quaternion_to_matrix(_normal(gen, (n, 4), device))


def max_penetration_depth(points: torch.Tensor, centre, radii, rotation) -> torch.Tensor:
    """Deepest of ``points`` (N, P, 3) [m] inside each object ellipsoid (centre (N, 3), radii
    (N, 3), rotation (N, 3, 3)), measured radially from the centre: (N,) [m], 0 if none is inside.
    """
    d = points - centre[:, None]
    u = (d @ rotation) / radii[:, None]  # unit-sphere coordinates
    k = u.norm(dim=-1).clamp_min(1e-9)
    depth = torch.where(k < 1, d.norm(dim=-1) * (1 / k - 1), torch.zeros_like(k))
    return depth.amax(-1)


@functools.lru_cache(maxsize=1)
def _flex_index() -> dict[int, int]:
    """vartheta column of each link's flexion hinge."""
    return {h.link: 3 + n for n, h in enumerate(hinges(20)) if h.axis == 1}


def _min_e(model, beta, vartheta, sel, obj, directions) -> torch.Tensor:
    """min over the surface samples of the ellipsoids ``sel`` (L,) (hand link k is ellipsoid
    k + 1) of E_object: (N, L); < 0 = contact."""
    state = model.pose(beta, vartheta_to_matrices(vartheta, 20))  # no axis-angle round trip
    c, r, rot = state.centres[:, sel], state.radii[:, sel], state.rotations[:, sel]
    oc, o_r, orot = (x[:, None] for x in obj)
    # Map each segment's unit sphere straight into the object's unit-sphere coordinates,
    # q = b + A u, so that the per-point work is one small matrix product per segment.
    to_obj = orot.transpose(-1, -2) / o_r[..., None]  # (N, 1, 3, 3)
    a = to_obj @ rot * r[..., None, :]  # (N, L, 3, 3)
    b = (to_obj @ (c - oc)[..., None])[..., 0]  # (N, L, 3)
    q = b[:, :, None] + directions @ a.transpose(-1, -2)  # (N, L, P, 3)
    return (q.square().sum(-1) - 1).amin(-1)


def _sweep(model, beta, vartheta, level, obj, directions, cfg) -> torch.Tensor:
    """Close the ``level``-th joint (0 MCP/CMC, 1 PIP/MCP, 2 DIP/IP) of all five fingers."""
    dev = beta.device
    lo, hi = joint_limits(20, dtype=F64, device=dev)
    n = beta.shape[0]
    ix = _indices(dev)[level]
    cols, moving = ix["cols"], ix["moving"]
    start, stop = lo[cols].expand(n, -1).clone(), hi[cols].expand(n, -1).clone()
    contact_any = torch.zeros(n, len(cols), dtype=torch.bool, device=dev)
    for steps in (cfg.coarse_steps, cfg.fine_steps):
        t = torch.linspace(0, 1, steps, dtype=F64, device=dev)
        angles = start[:, :, None] + (stop - start)[:, :, None] * t  # (N, 5, S)
        cand = vartheta[:, None].repeat(1, steps, 1)  # (N, S, 23)
        cand[:, :, cols] = angles.transpose(1, 2)
        flat = cand.reshape(n * steps, -1)
        e = _min_e(model, beta.repeat_interleave(steps, 0), flat, ix["links"],
                   tuple(x.repeat_interleave(steps, 0) for x in obj), directions)
        e = e.view(n, steps, -1)
        # per finger: the closest approach of its moving segments at each candidate angle
        closest, pos = [], 0
        for chain in moving:
            closest.append(e[:, :, pos:pos + len(chain)].amin(-1))
            pos += len(chain)
        closest = torch.stack(closest, -1)  # (N, S, 5)
        touch = closest < 0
        has = touch.any(1)
        if steps == cfg.coarse_steps:
            nearest = angles.gather(-1, closest.argmin(1)[..., None])[..., 0]
        first = torch.where(has, touch.float().argmax(1), torch.full_like(has, steps - 1,
                                                                           dtype=torch.long))
        idx = first[..., None]
        hit_angle = angles.gather(-1, idx)[..., 0]
        prev_angle = angles.gather(-1, (idx - 1).clamp_min(0))[..., 0]
        contact_any |= has
        start = torch.where(has, prev_angle, start)
        stop = torch.where(has, hit_angle, stop)
    # contact: midway between the last free and the first touching angle of the fine sweep;
    # none: the angle of closest approach, so that the next joint can still reach the object
    out = vartheta.clone()
    out[:, cols] = torch.where(contact_any, 0.5 * (start + stop), nearest)
    return out


def _one_round(n, model, obj_size, cfg, gen, directions) -> GraspBatch:
    dev = obj_size.device
    lo, hi = joint_limits(20, dtype=F64, device=dev)
    s = _uniform(gen, (n, 1, 1), -cfg.shape_scale, cfg.shape_scale, dev)
    beta = s + cfg.shape_noise * _normal(gen, (n, 16, 3), dev)
    palm_r = model.radii[0].to(F64) * torch.exp(beta[:, 0])

    obj_r = obj_size / 2
    obj_rot = random_rotations(n, gen, dev)
    ix = _indices(dev)
    normal = ix["up"]
    support = ((obj_rot.transpose(-1, -2) @ normal) * obj_r).norm(dim=-1)  # half-extent along z
    centre = torch.stack((_uniform(gen, (n,), *cfg.offset_x, dev),
                          _uniform(gen, (n,), *cfg.offset_y, dev),
                          -(palm_r[:, 2] + support + _uniform(gen, (n,), *cfg.gap, dev))), -1)
    obj = (centre, obj_r, obj_rot)

    vartheta = torch.zeros(n, 23, dtype=F64, device=dev)
    spread = ix["spread"]
    vartheta[:, spread] = lo[spread] + (hi[spread] - lo[spread]) * _uniform(
        gen, (n, len(spread)), 0.3, 0.7, dev)
    for level in range(3):
        vartheta = _sweep(model, beta, vartheta, level, obj, directions, cfg)
    flex = ix["flex"]
    vartheta[:, flex] += cfg.pose_noise * _normal(gen, (n, len(flex)), dev)
    vartheta[:, 3:] = torch.maximum(torch.minimum(vartheta[:, 3:], hi[3:]), lo[3:])
    theta = vartheta_to_theta(vartheta, 20)
    state = model(beta, theta)
    pts = (state.centres[:, 1:, None] + (directions * state.radii[:, 1:, None])
           @ state.rotations[:, 1:].transpose(-1, -2)).reshape(n, -1, 3)
    depth = max_penetration_depth(pts, *obj)

    # phi relative to the posed palm, in the description nearest to the palm (as the inverse
    # of the hand model reads it back), so that the ground truth is unique.
    c_r, c_rot = disambiguate_axes(obj_r, obj_rot, palm_r, state.rotations[:, 1])
    phi = torch.cat((torch.log(c_r / palm_r), matrix_to_axis_angle(c_rot),
                     centre - model.object_offset.to(F64)), -1)
    return GraspBatch(beta, theta, phi, vartheta, obj_r, obj_rot, centre, depth)


def sample_grasps(object_sizes: torch.Tensor, *, generator: torch.Generator,
                  config: GraspConfig | None = None, device=None) -> GraspBatch:
    """One grasp per row of ``object_sizes`` (N, 3) [m] (the objects' bounding-box extents),
    computed on ``device`` (default: that of ``object_sizes``) from the CPU ``generator``.

    Rejected samples (too deep) are redrawn with the same object until all pass or
    ``config.max_rounds`` is reached, which raises ``RuntimeError`` naming how many failed;
    after the first round each rejected sample gets up to ``config.retry_candidates``
    candidates (see :class:`GraspConfig`) and keeps the first that passes. The number of
    candidates depends only on the counts, so the grasps are the same on every device.
    """
    cfg = config or GraspConfig()
    sizes = torch.as_tensor(object_sizes, dtype=F64)
    device = torch.device(device) if device is not None else sizes.device
    sizes = sizes.to(device)
    if sizes.ndim != 2 or sizes.shape[1] != 3 or not (sizes > 0).all():
        raise ValueError(f"object_sizes must be (N, 3) positive extents [m], got "
                         f"{tuple(sizes.shape)}")
    model = shared_hand_model(device)
    directions = sphere_directions(cfg.contact_points, dtype=F64, device=device)
    todo = torch.arange(sizes.shape[0], device=device)
    result: GraspBatch | None = None
    for _ in range(cfg.max_rounds):
        k = 1 if result is None else max(1, min(int(cfg.retry_candidates), math.ceil(
            cfg.retry_share * sizes.shape[0] / len(todo))))
        rows = todo.repeat_interleave(k)  # candidates of one sample are adjacent
        batch = _one_round(len(rows), model, sizes[rows], cfg, generator, directions)
        passed = (batch.penetration <= cfg.max_penetration).view(-1, k)
        ok = passed.any(1)
        if result is None:
            result = batch  # rows that failed are overwritten by later rounds
        else:
            first = passed.float().argmax(1)  # the first candidate that passes
            pick = (torch.arange(len(todo), device=device) * k + first)[ok]
            for f in dataclasses.fields(GraspBatch):
                getattr(result, f.name)[todo[ok]] = getattr(batch, f.name)[pick]
        todo = todo[~ok]
        if len(todo) == 0:
            return result
    raise RuntimeError(f"sample_grasps: {len(todo)} of {sizes.shape[0]} grasps still exceed "
                       f"max_penetration={cfg.max_penetration} m after {cfg.max_rounds} rounds")

