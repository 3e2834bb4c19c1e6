"""Exact ray-cast rendering of ellipsoid hands and ellipsoid or mesh objects, for synthetic data.

Everything is in the OpenCV camera frame (x right, y down, z forward) with the camera at the
origin; lengths in metres. Pixels follow OpenCV: pixel (row v, column u) has its centre at
integer (u, v), ``u = f_x x / z + s y / z + c_x``, ``v = f_y y / z + c_y``. One Warp kernel
(``_kernels.py``) casts one float32 ray per pixel centre, on the CPU or on CUDA, whichever
device the inputs are on; Warp is imported only when :func:`render` first runs.

:func:`render` gives depth, the id of what each pixel sees and the outward normal there;
:func:`shade` turns that into a Lambert-shaded uint8 image over a background from
:func:`backgrounds`; :func:`visible_masks` gives the hand and object masks; :func:`crop_to_box`
gives the intrinsics that render a square crop directly, without resampling.
"""

from __future__ import annotations

import operator
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["RenderOutput", "render", "shade", "backgrounds", "visible_masks", "crop_to_box"]

_TILE = 8  # [px] side of the culling tiles (see _kernels.py)


class RenderOutput(NamedTuple):
    """Per-pixel results of :func:`render`, on the inputs' device.

    depth (B, H, W) float32 z [m] of the nearest hit, ``inf`` on background; ids (B, H, W) int32,
    ``-1`` background, ``0..E-1`` the ellipsoid, ``E`` the image's mesh; normals (B, H, W, 3)
    float32 unit outward normals in the camera frame (flat face normals on a mesh, outward by its
    winding), zero on background.
    """

    depth: torch.Tensor
    ids: torch.Tensor
    normals: torch.Tensor


def _shape(fn: str, name: str, t, shape: tuple) -> torch.Tensor:
    if not isinstance(t, torch.Tensor) or t.dim() != len(shape) or any(
            n is not None and m != n for m, n in zip(t.shape, shape, strict=True)):
        dims = ", ".join("?" if n is None else str(n) for n in shape)
        got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"{fn}: {name} must be a tensor of shape ({dims}), got {got}")
    return t


def _size(fn: str, name: str, n) -> int:
    try:
        n = operator.index(n)
    except TypeError:
        n = 0
    if n < 1:
        raise ValueError(f"{fn}: {name} must be an integer >= 1")
    return n


def _mesh_constants(meshes, poses: torch.Tensor, device: torch.device):
    """Per image: wp.Mesh id (0 without a mesh), R^T and the camera centre -R^T t in
    mesh-local coordinates, the box of the mesh's projected local AABB (convex, so the box of
    its 8 projected corners holds the silhouette; empty without a mesh) and its lowest z [m];
    and whether a BVH was just built."""
    from ._kernels import INF_BOX, MARGIN, NEAR_SLACK, warp_mesh

    B = len(meshes)
    ids, lohi = np.zeros(B, dtype=np.uint64), torch.zeros(B, 2, 3, dtype=torch.float64)
    has, built = torch.zeros(B, 1, dtype=torch.bool), False
    for b, mesh in enumerate(meshes):
        if mesh is not None:
            (wm, lohi[b]), new = warp_mesh(mesh, device, b)
            has[b], ids[b], built = True, wm.id, built or new
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    pick = torch.cartesian_prod(*[torch.arange(2)] * 3)  # (8, 3): lower or upper per axis
    cam = lohi[:, pick, torch.arange(3)].to(device) @ R.transpose(-1, -2) + t[:, None]
    xy = cam[..., :2] / cam[..., 2:].clamp_min(1e-9)
    box = torch.stack((xy[..., 0].amin(-1) - MARGIN, xy[..., 0].amax(-1) + MARGIN,
                       xy[..., 1].amin(-1) - MARGIN, xy[..., 1].amax(-1) + MARGIN), -1)
    inf = torch.tensor(INF_BOX, dtype=box.dtype, device=device)
    box = torch.where((cam[..., 2] <= 1e-9).any(-1, keepdim=True), inf, box)  # unbounded
    seen = has.to(device) & (cam[..., 2] > 0).any(-1, keepdim=True)  # not wholly behind
    box = torch.where(seen, box, -inf)
    Rt = R.transpose(-1, -2)
    mesh_ids = torch.from_numpy(ids.view(np.int64)).to(device)
    near = cam[..., 2].amin(-1) - NEAR_SLACK
    return mesh_ids, Rt, -(Rt @ t[..., None])[..., 0], box, near, built


@torch.no_grad()
def render(centres, radii, rotations, K, height, width, *, meshes=None, mesh_poses=None,
           ellipsoid_mask=None) -> RenderOutput:
    """Ray-cast B images of E ellipsoids and at most one triangle mesh each.

    centres (B, E, 3) [m], radii (B, E, 3) [m] (> 0), rotations (B, E, 3, 3) local-to-camera;
    K (B, 3, 3) or (3, 3) pinhole intrinsics [px], upper triangular with last row (0, 0, 1);
    height, width [px]. ``meshes``: None or a list of B ``trimesh.Trimesh`` or None; each mesh's
    BVH is built once per device and cached. ``mesh_poses`` (B, 4, 4) rigid mesh-local-to-camera
    transforms (None: identity). ``ellipsoid_mask`` (B, E) bool, False drops an ellipsoid (e.g.
    the object ellipsoid where the object is a mesh). All tensors on one device, which is where
    the kernel runs. Returns :class:`RenderOutput` (not differentiable); the mesh's id is E.
    """
    fn = "render"
    _shape(fn, "centres", centres, (None, None, 3))
    B, E = centres.shape[:2]
    _shape(fn, "radii", radii, (B, E, 3))
    _shape(fn, "rotations", rotations, (B, E, 3, 3))
    K = _shape(fn, "K", K, (B, 3, 3) if isinstance(K, torch.Tensor) and K.dim() == 3 else (3, 3))
    K = K.expand(B, 3, 3)
    height, width = _size(fn, "height", height), _size(fn, "width", width)
    lower = torch.stack((K[:, 1, 0], K[:, 2, 0], K[:, 2, 1], K[:, 2, 2] - 1.0), -1)
    if (lower != 0).any() or not (K[:, 0, 0] != 0).all() or not (K[:, 1, 1] != 0).all():
        raise ValueError(f"{fn}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy != 0")
    if not (radii > 0).all():
        raise ValueError(f"{fn}: radii must be positive")
    keep = torch.ones(B, E, dtype=torch.bool, device=centres.device)
    if ellipsoid_mask is not None:
        keep = _shape(fn, "ellipsoid_mask", ellipsoid_mask, (B, E))
        if keep.dtype != torch.bool:
            raise ValueError(f"{fn}: ellipsoid_mask must be bool, got {keep.dtype}")
    if meshes is not None and (not isinstance(meshes, list | tuple) or len(meshes) != B):
        raise ValueError(f"{fn}: meshes must be a list of {B} trimesh.Trimesh or None")
    meshes = list(meshes) if meshes is not None else [None] * B
    poses = torch.eye(4, dtype=torch.float64, device=centres.device).expand(B, 4, 4)
    if mesh_poses is not None:
        poses = _shape(fn, "mesh_poses", mesh_poses, (B, 4, 4)).double()
        R = poses[:, :3, :3]
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=R.device)
        if ((R.transpose(-1, -2) @ R - eye).abs().amax() > 1e-4 or (torch.linalg.det(R) <= 0)
                .any() or (poses[:, 3] != bottom).any()):
            raise ValueError(f"{fn}: mesh_poses must be rigid transforms [[R, t], [0, 1]]")
    tensors = {"centres": centres, "radii": radii, "rotations": rotations, "K": K,
               "ellipsoid_mask": keep, "mesh_poses": poses}
    for name, t in tensors.items():
        if t.device != centres.device:
            raise ValueError(f"{fn}: {name} is on {t.device}, centres on {centres.device}")
    device = centres.device
    out = RenderOutput(torch.empty(B, height, width, dtype=torch.float32, device=device),
                       torch.empty(B, height, width, dtype=torch.int32, device=device),
                       torch.empty(B, height, width, 3, dtype=torch.float32, device=device))
    if B == 0:
        return out

    from ..warp_runtime import launch, warp
    from ._kernels import ellipsoid_constants, render_kernel, tile_candidates

    wp = warp()
    M, origin, boxes, near = ellipsoid_constants(centres, radii, rotations, keep)
    mesh_ids, mesh_rot, mesh_origin, mesh_box, mesh_near, built = _mesh_constants(
        meshes, poses, device)
    if built and device.type == "cuda":
        wp.synchronize_device(wp.device_from_torch(device))  # BVHs were built on Warp's stream
    boxes = torch.cat((boxes, mesh_box[:, None]), 1)  # the mesh is primitive E
    near = torch.cat((near, mesh_near[:, None]), 1)
    cand, count = tile_candidates(K, boxes, near, height, width, _TILE)
    # A thread per pixel on CUDA; on the CPU, where Warp runs a launch serially, a thread per
    # tile-wide run of a row spreads the per-thread set-up over the run's pixels.
    run = 1 if device.type == "cuda" else _TILE
    f32 = [t.float().contiguous() for t in (K, M, origin, boxes, near, mesh_rot, mesh_origin)]
    types = (wp.mat33f, wp.mat33f, wp.vec3f, wp.vec4f, None, wp.mat33f, wp.vec3f)
    if E == 0:  # Warp takes no empty vector arrays; primitive 0 is then the mesh
        f32[1:3] = [torch.zeros(B, 1, 3, 3, device=device), torch.zeros(B, 1, 3, device=device)]
    per_image = [*f32, cand, count, mesh_ids, out.depth, out.ids, out.normals]
    dtypes = [*types, None, None, wp.uint64, None, None, wp.vec3f]

    def launch_images(lo: int, hi: int) -> None:
        a = [wp.from_torch(t[lo:hi], dtype=d) for t, d in zip(per_image, dtypes, strict=True)]
        inputs = [*a[:5], a[7], a[8], E, _TILE, run, a[9], *a[5:7], *a[10:]]
        launch(render_kernel, (hi - lo, height, -(-width // run)), inputs, device)

    chunks = _cpu_chunks(B) if device.type == "cpu" else [(0, B)]
    if len(chunks) == 1:
        launch_images(0, B)
    else:
        _parallel(render_kernel, device, launch_images, chunks)
    return out


# Warp runs a CPU launch on one thread, but releases the GIL while it runs, so the images of a
# batch are split over torch's intra-op thread count and launched from that many threads (the
# render 1.7-1.9x faster on 2 cores; the generator's figures are in bench/RESULTS.md); with one
# torch thread (e.g. in hoe-synth's worker processes, which already fill the cores) a batch
# stays one launch.
_POOL: ThreadPoolExecutor | None = None
_LOADED: set = set()
_LOCK = threading.Lock()


def _forget_pool() -> None:  # a forked child has none of the parent's threads
    global _POOL, _LOCK
    _POOL, _LOCK = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_pool)


def _cpu_chunks(B: int) -> list[tuple[int, int]]:
    n = max(1, min(torch.get_num_threads(), B))
    edges = [round(i * B / n) for i in range(n + 1)]
    return [(lo, hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True) if hi > lo]


def _parallel(kernel, device: torch.device, fn, chunks) -> None:
    global _POOL
    key = (kernel.key, str(device))
    with _LOCK:
        if key not in _LOADED:  # the first launch compiles or loads the module: alone
            fn(*chunks[0])
            _LOADED.add(key)
            chunks = chunks[1:]
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=os.cpu_count() or 1,
                                       thread_name_prefix="hoe-render")
    for f in [_POOL.submit(fn, lo, hi) for lo, hi in chunks]:
        f.result()


def shade(out: RenderOutput, *, base_colours, light_dir, ambient: float = 0.3, background=None,
          rng: np.random.Generator | None = None) -> torch.Tensor:
    """Lambert-shaded colour images (B, H, W, 3) uint8 of a :class:`RenderOutput`.

    A pixel seeing part i gets ``base_colours[b, i] * (ambient + (1 - ambient) max(0, n . l))``
    with ``l`` the unit ``light_dir`` (B, 3), the direction *towards* the light in the camera
    frame (e.g. (0, 0, -1): a light at the camera). base_colours (B, E + 1, 3) in [0, 1], index
    E the mesh; ambient in [0, 1]. Background pixels (id -1) are ``background`` (B, H, W, 3)
    uint8 (numpy or torch); None draws :func:`backgrounds` from ``rng`` (its only use here) on
    the images' device, or black without one. Back faces (n . l < 0) get the ambient term alone.
    """
    fn = "shade"
    B, H, W = out.ids.shape
    base = torch.as_tensor(base_colours, dtype=torch.float32, device=out.ids.device)
    _shape(fn, "base_colours", base, (B, None, 3))
    if out.ids.numel() and int(out.ids.max()) >= base.shape[1]:
        raise ValueError(f"{fn}: base_colours has {base.shape[1]} parts, ids reach "
                         f"{int(out.ids.max())}")
    light = _shape(fn, "light_dir", torch.as_tensor(light_dir, dtype=torch.float32,
                                                    device=base.device), (B, 3))
    norm = light.norm(dim=-1, keepdim=True)
    if not (norm > 0).all():
        raise ValueError(f"{fn}: light_dir must be non-zero")
    if not 0.0 <= float(ambient) <= 1.0:
        raise ValueError(f"{fn}: ambient must be in [0, 1], got {ambient!r}")
    if background is None:
        background = (backgrounds(B, H, W, rng=rng, device=base.device) if rng is not None
                      else torch.zeros(B, H, W, 3, dtype=torch.uint8, device=base.device))
    bg = torch.as_tensor(background, device=base.device)
    if bg.dtype != torch.uint8:
        raise ValueError(f"{fn}: background must be uint8, got {bg.dtype}")
    _shape(fn, "background", bg, (B, H, W, 3))
    # As a (B, HW, 3) @ (B, 3, 1) product and a flat row lookup: both several times faster on
    # the CPU than the broadcast sum and the advanced indexing they stand for.
    lam = (out.normals.view(B, -1, 3) @ (light / norm)[..., None]).view(B, H, W)
    rows = out.ids.long().clamp_min(0) + base.shape[1] * torch.arange(
        B, device=base.device)[:, None, None]
    img = base.reshape(-1, 3).index_select(0, rows.view(-1)).view(B, H, W, 3)
    img *= lam.clamp_min_(0.0).mul_((1.0 - ambient) * 255.0).add_(ambient * 255.0)[..., None]
    img = img.add_(0.5).clamp_(0.0, 255.0).to(torch.uint8)
    return torch.where((out.ids >= 0)[..., None], img, bg)


def _smooth_noise(n: int, H: int, W: int, cells: int, rng, device) -> torch.Tensor:
    """Value noise (n, H, W, 3) in [0, 1] on ``device``: random colours (drawn from ``rng``) on
    a (cells + 1)^2 lattice, smoothstep interpolated, as two matrix products (separable
    weights) instead of per-pixel gathers."""
    weights = []
    for size in (H, W):
        g = (torch.arange(size, dtype=torch.float32, device=device) + 0.5) * (cells / size)
        i = g.long().clamp_max(cells - 1)
        f = g - i
        f = f * f * (3.0 - 2.0 * f)
        w = torch.zeros(size, cells + 1, device=device)
        rows = torch.arange(size, device=device)
        w[rows, i], w[rows, i + 1] = 1.0 - f, f
        weights.append(w)
    lattice = torch.from_numpy(rng.random((n, cells + 1, cells + 1, 3), dtype=np.float32))
    lattice = lattice.to(device, non_blocking=True)
    # (n, cells + 1, W, 3) along x, then along y
    rows = torch.einsum("wj,nijc->niwc", weights[1], lattice).reshape(n, cells + 1, W * 3)
    return (weights[0] @ rows).reshape(n, H, W, 3)


def backgrounds(B: int, H: int, W: int, *, rng: np.random.Generator, device=None
                ) -> torch.Tensor:
    """B random backgrounds (B, H, W, 3) uint8 on ``device`` (default the CPU): flat colours,
    linear gradients, smooth value noise (two octaves), checkerboards and stripes at random
    angles and periods [px]. Every random number comes from ``rng`` (numpy, on the host) and
    the pixels are computed on the device, so the images are the same on every device (up to
    float32 rounding) and a GPU generator needs no host-side image work."""
    B, H, W = (_size("backgrounds", n, v) for n, v in (("B", B), ("H", H), ("W", W)))
    if not isinstance(rng, np.random.Generator):
        raise ValueError("backgrounds: rng must be a numpy.random.Generator")
    device = torch.device("cpu") if device is None else torch.device(device)
    kind = rng.integers(0, 5, B)
    out = torch.empty(B, H, W, 3, device=device)
    y = torch.arange(H, dtype=torch.float32, device=device)[:, None]
    x = torch.arange(W, dtype=torch.float32, device=device)

    def host(a) -> torch.Tensor:
        # non_blocking: from pageable memory the copy is staged at once, without the blocking
        # copy's wait for the GPU's queue (a stream synchronisation per call)
        return torch.from_numpy(np.asarray(a, dtype=np.float32)).to(device, non_blocking=True)

    for k in range(5):
        idx = np.flatnonzero(kind == k)
        n = len(idx)
        if n == 0:
            continue
        c0, c1 = host(rng.random((2, n, 1, 1, 3), dtype=np.float32))
        angle = rng.uniform(0.0, 2.0 * np.pi, (n, 1, 1))
        cos, sin = host(np.cos(angle)), host(np.sin(angle))
        if k == 0:
            pattern = c0.expand(n, H, W, 3)
        elif k == 1:
            a = cos * x + sin * y  # (n, H, W) [px] along the gradient
            lo = torch.clamp_max(cos * (W - 1), 0) + torch.clamp_max(sin * (H - 1), 0)
            span = (cos.abs() * (W - 1) + sin.abs() * (H - 1)).clamp_min(1e-6)
            pattern = c0 + ((a - lo) / span)[..., None] * (c1 - c0)
        elif k == 2:
            cells = int(rng.integers(2, 7))
            pattern = (0.7 * _smooth_noise(n, H, W, cells, rng, device)
                       + 0.3 * _smooth_noise(n, H, W, 3 * cells, rng, device))
        else:
            period = host(rng.uniform(4.0, 0.25 * max(H, W), (n, 1, 1)))
            odd = torch.floor((cos * x + sin * y) / period).int()
            if k == 3:
                odd += torch.floor((cos * y - sin * x) / period).int()
            pattern = torch.where((odd & 1).bool()[..., None], c1, c0)
        out[torch.from_numpy(idx).to(device, non_blocking=True)] = pattern
    # Every pattern is a convex mix of colours in [0, 1], so no clipping is needed.
    return out.mul_(255.0).add_(0.5).to(torch.uint8)


def visible_masks(ids: torch.Tensor, hand_ids, object_ids) -> tuple[torch.Tensor, torch.Tensor]:
    """``(hand_mask, object_mask)`` (B, H, W) bool: pixels whose id (B, H, W) from
    :func:`render` is one of ``hand_ids`` / ``object_ids`` (sequences or tensors of ints; e.g.
    1..16 and (0,) for the 17-ellipsoid state, or (17,) for its mesh object)."""
    _shape("visible_masks", "ids", ids, (None, None, None))
    if ids.dtype.is_floating_point or ids.dtype == torch.bool:
        raise ValueError(f"visible_masks: ids must be an integer tensor, got {ids.dtype}")
    sets = [torch.as_tensor(s).reshape(-1).long().cpu() for s in (hand_ids, object_ids)]
    # A lookup table over the ids (-1, the background, to the largest id asked for; smaller and
    # larger ids land on a False entry at either end) read with one int32 index_select, instead
    # of torch.isin: 7x faster on the CPU for a batch of 32 256x256 images (9 against 64 ms for
    # the two sets).
    top = max([int(x.max()) for x in sets if x.numel()] + [-1])
    lut = torch.zeros(2, top + 4, dtype=torch.bool)
    for k, x in enumerate(sets):
        lut[k, x[(x >= -1) & (x <= top)] + 2] = True
    flat = (ids.clamp(-2, top + 1) + 2).to(torch.int32).view(-1)
    lut = lut.to(ids.device)
    return tuple(lut[k].index_select(0, flat).view(ids.shape) for k in range(2))


def crop_to_box(K, box_xyxy, out_size: int = 256, *, margin: float = 1.3):
    """Intrinsics that render a square crop around a box directly: ``(K_crop, affine)``.

    K (..., 3, 3) [px]; box_xyxy (..., 4) = (x0, y0, x1, y1) [px] in continuous image
    coordinates (pixel u spans [u - 1/2, u + 1/2]; a mask over columns i0..i1 is the box
    (i0 - 1/2, ., i1 + 1/2, .)). The box grows to a square of side ``L = margin * max(w, h)``
    around its centre, with left/top edges (x_l, y_t); the crop is out_size x out_size pixels,
    scale ``s = out_size / L`` [crop px / px]. Returns K_crop (..., 3, 3) and affine (..., 2, 3),
    full-image to crop pixel coordinates (as ``cv2.warpAffine`` takes it: cropping a real image
    with it samples the same pixel centres that rendering with K_crop casts rays through).

    Derivation (OpenCV centres): crop pixel j spans [j - 1/2, j + 1/2] and maps to the full-image
    span [x_l + j / s, x_l + (j + 1) / s], so the edges map as ``u' + 1/2 = s (u - x_l)``, i.e.
    ``u' = s (u - x_l) - 1/2``. Split as ``T``: u - (x_l + 1/2), a shift to the centre of the
    first crop pixel at scale 1, then ``S``: s (.) + (s - 1)/2, so ``K_crop = S @ T @ K``. At
    s = 1 with x_l on a pixel edge (x_l = i0 - 1/2) this is u' = u - i0: rendering with K_crop is
    then exactly the crop of the full render (bit for bit when c_x - i0 is exact in float32).
    """
    K = torch.as_tensor(K)
    if not K.dtype.is_floating_point or K.dim() < 2 or tuple(K.shape[-2:]) != (3, 3):
        raise ValueError(f"crop_to_box: K must be a float tensor (..., 3, 3), got {tuple(K.shape)}")
    box = torch.as_tensor(box_xyxy, dtype=K.dtype, device=K.device)
    if box.dim() < 1 or box.shape[-1] != 4:
        raise ValueError(f"crop_to_box: box_xyxy must have shape (..., 4), got {tuple(box.shape)}")
    out_size = _size("crop_to_box", "out_size", out_size)
    if not float(margin) > 0.0:
        raise ValueError(f"crop_to_box: margin must be positive, got {margin!r}")
    x0, y0, x1, y1 = box.unbind(-1)
    side = margin * torch.maximum(x1 - x0, y1 - y0)
    if not (side > 0).all():
        raise ValueError("crop_to_box: box_xyxy must have x1 > x0 or y1 > y0")
    s = out_size / side
    left, top = 0.5 * (x0 + x1 - side), 0.5 * (y0 + y1 - side)
    zero, one = torch.zeros_like(s), torch.ones_like(s)
    A = torch.stack((torch.stack((s, zero, -s * left - 0.5), -1),
                     torch.stack((zero, s, -s * top - 0.5), -1),
                     torch.stack((zero, zero, one), -1)), -2)
    return A @ K, A[..., :2, :]
