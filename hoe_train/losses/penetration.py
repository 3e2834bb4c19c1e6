"""The penetration loss L_in of paper Eq. 4, as a Warp kernel behind a torch op.

    L_in(S) = - sum_i sum_{x in Omega(E_i)} sum_{j != i} w_ij E_j(x | S),  where E_j(x) < 0,

over the 872 fixed surface samples ``x = c_i + R_i diag(r_i) u`` of every ellipsoid i (paper
Sec. 3.1): each point of one ellipsoid that lies inside another adds how deep it lies, in the
implicit function's units (0 on the surface, -1 at the centre). It covers the hand's self
penetration and hand-object penetration.

Pairs (``w_ij``, built by :func:`pair_weights`): for the 17-ellipsoid state (object first, then
the 16 hand links) ``pairs="self"`` counts hand-hand pairs, ``"mutual"`` hand-object pairs in
both directions, ``"both"`` all of them; for 16 ellipsoids (hand only) only self pairs exist.
Kinematically adjacent links (a parent and its child) share a joint on both their surfaces, so
they always touch and any flexion pushes one into the other: these pairs are excluded by default
(``exclude_adjacent=True``) and would otherwise dominate the loss with motion the joint itself
allows. ``pair_mask`` (E, E) or (B, E, E), bool or float, multiplies the weights (e.g. to drop a
sample's object when it has none).

The op is one code path for CPU and CUDA and for float32 and float64; it never materialises the
points-by-pairs tensor. :func:`penetration_loss_reference` is the plain torch broadcast version
that the tests and the benchmark compare against: it is exact but needs B x E x P x E x 3
temporaries (21 GiB at batch 1024).
"""

from __future__ import annotations

import torch

from ..constant_cache import constant_cache
from ..geometry.sphere import N_SURFACE_SAMPLES, sphere_directions
from ..hand.topology import ADJACENT_PAIRS, N_ELLIPSOIDS, N_LINKS, OBJECT
from ..warp_runtime import launch

__all__ = ["PAIRS", "pair_weights", "penetration_loss", "penetration_loss_reference"]

PAIRS = ("self", "mutual", "both")
_REDUCTIONS = ("none", "sum", "mean")


@constant_cache(maxsize=16)
def _pair_weights_cpu(n: int, pairs: str, exclude_adjacent: bool) -> torch.Tensor:
    if pairs not in PAIRS:
        raise ValueError(f"pairs must be one of {PAIRS}, got {pairs!r}")
    if n not in (N_LINKS, N_ELLIPSOIDS):
        raise ValueError(f"expected {N_ELLIPSOIDS} ellipsoids (object + hand) or {N_LINKS} "
                         f"(hand only), got {n}")
    is_hand = torch.ones(n, dtype=torch.bool)
    if n == N_ELLIPSOIDS:
        is_hand[OBJECT] = False
    both_hand = is_hand[:, None] & is_hand[None, :]
    one_each = is_hand[:, None] ^ is_hand[None, :]
    w = {"self": both_hand, "mutual": one_each, "both": both_hand | one_each}[pairs].clone()
    w.fill_diagonal_(False)
    if exclude_adjacent:
        shift = n - N_LINKS  # hand link k is ellipsoid k + shift
        for p, k in ADJACENT_PAIRS:
            w[p + shift, k + shift] = w[k + shift, p + shift] = False
    return w


def pair_weights(n: int = N_ELLIPSOIDS, *, pairs: str = "both", exclude_adjacent: bool = True,
                 dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """The (n, n) pair weights w_ij (0 or 1) of the loss: row i's points against ellipsoid j."""
    return _pair_weights_cpu(n, pairs, exclude_adjacent).to(dtype=dtype, device=device)


@constant_cache(maxsize=32)
def _constants(n: int, pairs: str, exclude_adjacent: bool, n_samples: int, dtype, device):
    """Pair weights and surface directions on the inputs' device, made once per combination:
    copying them there at every call would cost a host-to-device transfer each step. Both are
    only ever read."""
    return (pair_weights(n, pairs=pairs, exclude_adjacent=exclude_adjacent, dtype=dtype,
                         device=device),
            sphere_directions(n_samples, dtype=dtype, device=device))


def _check_inputs(centres, radii, rotations) -> None:
    for name, t, tail in (("centres", centres, (3,)), ("radii", radii, (3,)),
                          ("rotations", rotations, (3, 3))):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"penetration_loss: {name} must be a torch.Tensor, got {type(t)}")
        if t.ndim != 2 + len(tail) or tuple(t.shape[2:]) != tail:
            raise ValueError(f"penetration_loss: {name} must have shape (B, E, "
                             f"{', '.join(map(str, tail))}), got {tuple(t.shape)}")
    if radii.shape[:2] != centres.shape[:2] or rotations.shape[:2] != centres.shape[:2]:
        raise ValueError(f"penetration_loss: centres {tuple(centres.shape)}, radii "
                         f"{tuple(radii.shape)} and rotations {tuple(rotations.shape)} must share "
                         "(B, E)")
    devices = {t.device for t in (centres, radii, rotations)}
    dtypes = {t.dtype for t in (centres, radii, rotations)}
    if len(devices) > 1:
        raise ValueError(f"penetration_loss: inputs are on different devices "
                         f"{sorted(map(str, devices))}")
    if len(dtypes) > 1 or centres.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"penetration_loss: inputs must all be float32 or all float64, got "
                         f"{sorted(map(str, dtypes))}")


def _check_values(centres, radii, rotations) -> None:
    # One device synchronisation for all checks; the details are worked out only on failure.
    with torch.no_grad():
        ok = (torch.isfinite(centres).all() & torch.isfinite(radii).all()
              & torch.isfinite(rotations).all() & (radii > 0).all())
        if bool(ok):
            return
        for name, t in (("centres", centres), ("radii", radii), ("rotations", rotations)):
            if not torch.isfinite(t).all():
                raise ValueError(f"penetration_loss: {name} contains NaN or inf")
        raise ValueError(f"penetration_loss: every radius must be > 0, got min "
                         f"{radii.min().item():.3g}")


def _weights(batch, n, base, pair_mask, like) -> torch.Tensor:
    if pair_mask is None:
        return base.expand(batch, n, n)  # a stride-0 view: Warp reads it in place
    mask = torch.as_tensor(pair_mask, device=like.device)
    if mask.shape not in ((n, n), (batch, n, n)):
        raise ValueError(f"penetration_loss: pair_mask must be ({n}, {n}) or ({batch}, {n}, "
                         f"{n}), got {tuple(mask.shape)}")
    return (base * mask.to(like.dtype)).expand(batch, n, n).contiguous()


def _prepare(centres, radii, rotations, pairs, exclude_adjacent, pair_mask, reduction, n_samples,
             validate):
    """Checks shared by the op and the reference; returns the (B, E, E) pair weights and the
    (P, 3) surface directions on the inputs' device and dtype."""
    _check_inputs(centres, radii, rotations)
    if validate:
        _check_values(centres, radii, rotations)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"penetration_loss: reduction must be one of {_REDUCTIONS}, "
                         f"got {reduction!r}")
    batch, n = centres.shape[:2]
    base, directions = _constants(n, pairs, exclude_adjacent, n_samples, centres.dtype,
                                  centres.device)
    return _weights(batch, n, base, pair_mask, centres), directions


def _reduce(loss: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return loss
    return loss.sum() if reduction == "sum" else loss.mean()


# Lanes per (sample, ellipsoid) block in the tiled kernels (CUDA; a CPU block is one lane).
_BLOCK_DIM = 128
_VARIANT = "tiled"  # "tiled" (block reductions) or "atomic" (a thread per point); for benchmarks


def _launch(kernel_name: str, batch: int, n: int, n_points: int, tensors, device) -> None:
    """Launch one of the kernels on ``tensors`` (torch, wrapped without copies)."""
    from . import _penetration_kernels as k

    wp = k.wp
    double = tensors[0].dtype == torch.float64
    vec, mat = (wp.vec3d, wp.mat33d) if double else (wp.vec3f, wp.mat33f)
    # Element types per argument: points and radii as vec3, rotations as mat33, the rest scalar.
    kinds = {"c": vec, "m": mat, "s": None}
    layout = "ccmcs" + ("s" if kernel_name == "forward" else "sccm")
    args = [wp.from_torch(t, dtype=kinds[kind], return_ctype=True)
            for t, kind in zip(tensors, layout, strict=True)]
    kernel = k.concrete(kernel_name, _VARIANT, double)
    if _VARIANT == "tiled":
        dim = (batch, n, _BLOCK_DIM if device.type == "cuda" else 1)
    else:
        dim = (batch, n, n_points)
    launch(kernel, dim, args, device, block_dim=_BLOCK_DIM)


# The op is a torch custom operator (forward and backward each one Warp launch) rather than an
# autograd.Function: torch.compile then keeps it inside the graph instead of breaking the graph
# around it (Dynamo cannot trace Warp's ctypes wrappers), so the losses around it fuse, and a
# CUDA-graph capture of the loss covers it (the launches go to torch's current stream). Inputs
# are wrapped detached (environment note: ``wp.from_torch(..., requires_grad=True)`` would
# allocate ``.grad`` and torch would add the gradient a second time), and the gradients are our
# own fresh buffers.
@torch.library.custom_op("hoe_train::penetration", mutates_args=())
def _penetration_op(centres: torch.Tensor, radii: torch.Tensor, rotations: torch.Tensor,
                    weights: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    batch, n = centres.shape[:2]
    c, r, rot = (t.detach().contiguous() for t in (centres, radii, rotations))
    loss = torch.zeros(batch, dtype=centres.dtype, device=centres.device)
    _launch("forward", batch, n, directions.shape[0], (c, r, rot, directions, weights, loss),
            centres.device)
    return loss


@_penetration_op.register_fake
def _(centres, radii, rotations, weights, directions):
    return centres.new_empty(centres.shape[0])


@torch.library.custom_op("hoe_train::penetration_backward", mutates_args=())
def _penetration_backward_op(centres: torch.Tensor, radii: torch.Tensor,
                             rotations: torch.Tensor, weights: torch.Tensor,
                             directions: torch.Tensor, grad_loss: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    c, r, rot = (t.detach().contiguous() for t in (centres, radii, rotations))
    batch, n = c.shape[:2]
    gc, gr, grot = torch.zeros_like(c), torch.zeros_like(r), torch.zeros_like(rot)
    _launch("backward", batch, n, directions.shape[0],
            (c, r, rot, directions, weights, grad_loss.contiguous(), gc, gr, grot), c.device)
    return gc, gr, grot


@_penetration_backward_op.register_fake
def _(centres, radii, rotations, weights, directions, grad_loss):
    return (torch.empty_like(centres, memory_format=torch.contiguous_format),
            torch.empty_like(radii, memory_format=torch.contiguous_format),
            torch.empty_like(rotations, memory_format=torch.contiguous_format))


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _backward(ctx, grad_loss):
    # Not differentiable again: the backward op has no autograd formula of its own, so a
    # double backward through L_in raises instead of returning a wrong zero.
    gc, gr, grot = _penetration_backward_op(*ctx.saved_tensors, grad_loss)
    return gc, gr, grot, None, None


_penetration_op.register_autograd(_backward, setup_context=_setup_context)


def penetration_loss(
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    *,
    pairs: str = "both",
    exclude_adjacent: bool = True,
    pair_mask: torch.Tensor | None = None,
    reduction: str = "none",
    n_samples: int = N_SURFACE_SAMPLES,
    validate: bool = True,
) -> torch.Tensor:
    """L_in (paper Eq. 4) per sample, differentiable w.r.t. centres, radii and rotations.

    centres (B, E, 3) [m], radii (B, E, 3) [m], rotations (B, E, 3, 3) local-to-outer, E = 17
    (object first, as in :class:`~hoe_train.hand.model.EllipsoidState`) or 16 (hand only); all
    float32 or all float64, on one device (CPU or CUDA). Returns (B,) with ``reduction="none"``
    (dimensionless: a sum of implicit-function depths), else its sum or mean. Options: see the
    module docstring. ``validate=False`` skips the NaN / positive-radius check, which costs one
    device synchronisation per call; shapes, dtypes and devices are always checked.
    """
    weights, directions = _prepare(centres, radii, rotations, pairs, exclude_adjacent, pair_mask,
                                   reduction, n_samples, validate)
    loss = _penetration_op(centres, radii, rotations, weights, directions)
    return _reduce(loss, reduction)


def penetration_loss_reference(
    centres: torch.Tensor,
    radii: torch.Tensor,
    rotations: torch.Tensor,
    *,
    pairs: str = "both",
    exclude_adjacent: bool = True,
    pair_mask: torch.Tensor | None = None,
    reduction: str = "none",
    n_samples: int = N_SURFACE_SAMPLES,
) -> torch.Tensor:
    """The same loss by plain torch broadcasting, for tests and benchmarks only: it stores
    (B, E, P, E, 3) temporaries."""
    weights, u = _prepare(centres, radii, rotations, pairs, exclude_adjacent, pair_mask,
                          reduction, n_samples, True)
    x = centres[:, :, None] + (u * radii[:, :, None]) @ rotations.transpose(-1, -2)  # (B,E,P,3)
    d = x[:, :, :, None] - centres[:, None, None]  # (B, E_i, P, E_j, 3)
    # local coordinates R_j^T d / r_j as one broadcast contraction over the 3 axes
    local = torch.einsum("bipjk,bjkl->bipjl", d, rotations) / radii[:, None, None]
    e = local.square().sum(-1) - 1.0  # (B, E_i, P, E_j)
    depth = torch.clamp(-e, min=0.0) * weights[:, :, None]
    return _reduce(depth.sum((1, 2, 3)), reduction)
