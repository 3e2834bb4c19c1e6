"""Ray-cast renderer: agreement with the torch ray caster, analytic silhouettes and trimesh's ray
test; occlusion, crop intrinsics, shading, backgrounds, masks, input checks and CPU speed."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from hoe_train.geometry.raycast import pinhole_rays, raycast_ellipsoids
from hoe_train.geometry.rotations import axis_angle_to_matrix
from hoe_train.geometry.silhouette import ellipse_mask, pinhole_ellipse
from hoe_train.render import backgrounds, crop_to_box, render, shade, visible_masks

F64 = torch.float64


def _K(f: float, cx: float, cy: float, skew: float = 0.0) -> torch.Tensor:
    return torch.tensor([[f, skew, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def _scene(seed: int, B: int = 3, E: int = 17):
    """Hand-sized ellipsoids (1-3 cm) cluttered around a point 0.5 m in front of the camera."""
    g = torch.Generator().manual_seed(seed)
    centres = 0.04 * torch.randn(B, E, 3, generator=g) + torch.tensor([0.0, 0.0, 0.5])
    radii = 0.01 + 0.02 * torch.rand(B, E, 3, generator=g)
    rotations = axis_angle_to_matrix(2.0 * torch.randn(B, E, 3, generator=g))
    return centres, radii, rotations


def _pose(axis_angle, t) -> torch.Tensor:
    pose = torch.eye(4, dtype=F64)
    pose[:3, :3] = axis_angle_to_matrix(torch.tensor(axis_angle, dtype=F64))
    pose[:3, 3] = torch.tensor(t, dtype=F64)
    return pose


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ellipsoids_match_torch_reference(seed):
    centres, radii, rotations = _scene(seed)
    K = _K(300.0, 63.5, 64.0, skew=2.0)
    keep = torch.ones(3, 17, dtype=torch.bool)
    keep[:, 5] = False  # a dropped ellipsoid must not show
    out = render(centres, radii, rotations, K, 128, 128, ellipsoid_mask=keep)
    o, d = pinhole_rays(K.double(), 128, 128)
    for b in range(3):
        idx = torch.nonzero(keep[b])[:, 0]
        ref = raycast_ellipsoids(o, d, centres[b, idx].double(), radii[b, idx].double(),
                                 rotations[b, idx].double())
        ref_ids = torch.where(ref.index >= 0, idx[ref.index.clamp_min(0)], -1).view(128, 128)
        same = ref_ids == out.ids[b]
        assert same.float().mean() > 0.999
        both = same & (ref_ids >= 0)
        assert both.sum() > 2000
        depth_err = (ref.t.view(128, 128) - out.depth[b].double()).abs()[both]
        assert depth_err.max() < 1e-5
        cos = (ref.normals.view(128, 128, 3) * out.normals[b].double()).sum(-1)[both]
        assert cos.min() > 0.9999
        miss = out.ids[b] < 0
        assert torch.isinf(out.depth[b][miss]).all() and (out.normals[b][miss] == 0).all()


def test_camera_inside_straddling_and_behind_match_torch_reference():
    # 0 holds the camera (its exit points are seen), 1 crosses z = 0, 2 lies behind the camera.
    c = torch.tensor([[[0.0, 0.0, 0.1], [0.12, 0.0, 0.0], [0.0, 0.0, -0.5], [-0.05, 0.02, 0.3]]])
    r = torch.tensor([[[0.5, 0.4, 0.3], [0.1, 0.1, 0.2], [0.1, 0.1, 0.1], [0.05, 0.02, 0.03]]])
    rot = axis_angle_to_matrix(torch.tensor([[[0.1, 0.2, 0.3], [0.5, 0.1, 0.0], [0.0, 0.0, 0.0],
                                              [1.0, 0.0, 0.5]]]))
    K = _K(60.0, 32.0, 32.0)
    o, d = pinhole_rays(K.double(), 64, 64)
    for sel in ([0, 1, 2, 3], [1, 2, 3]):
        out = render(c[:, sel], r[:, sel], rot[:, sel], K, 64, 64)
        ref = raycast_ellipsoids(o, d, c[0, sel].double(), r[0, sel].double(),
                                 rot[0, sel].double())
        assert torch.equal(out.ids[0].view(-1).long(), ref.index)
        hit = ref.index >= 0
        assert (out.depth[0].view(-1).double() - ref.t)[hit].abs().max() < 1e-5
        assert (out.ids == sel.index(1)).any() and not (out.ids == sel.index(2)).any()


def test_single_ellipsoid_silhouette_matches_pinhole_ellipse():
    c = torch.tensor([[[0.03, -0.02, 0.4]]])
    r = torch.tensor([[[0.06, 0.025, 0.015]]])
    rot = axis_angle_to_matrix(torch.tensor([[[0.4, -0.9, 0.6]]]))
    K = _K(500.0, 127.5, 120.0)
    hit = render(c, r, rot, K, 256, 256).ids[0] == 0
    m, S, valid = pinhole_ellipse(c.double(), r.double(), rot.double(), K.double())
    assert bool(valid.all())
    ref = ellipse_mask(m[0, 0], S[0, 0], 256, 256)
    iou = (hit & ref).sum() / (hit | ref).sum()
    assert ref.sum() > 3000 and iou > 0.99


def _cube_render(pose, K, size):
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    centres, radii = torch.zeros(1, 0, 3), torch.ones(1, 0, 3)
    return cube, render(centres, radii, torch.zeros(1, 0, 3, 3), K, size, size, meshes=[cube],
                        mesh_poses=pose[None])


def test_cube_mesh_depth_and_normal_at_centre():
    # Turned about the optical axis only, so the front face stays at z = 3 - 0.5.
    K = _K(40.0, 32.0, 32.0)  # pixel (32, 32) looks down the optical axis
    _, out = _cube_render(_pose([0.0, 0.0, 0.5], [0.0, 0.0, 3.0]), K, 64)
    assert out.ids[0, 32, 32] == 0  # E = 0 ellipsoids: the mesh's id is 0
    assert out.depth[0, 32, 32].item() == pytest.approx(2.5, abs=1e-6)
    torch.testing.assert_close(out.normals[0, 32, 32], torch.tensor([0.0, 0.0, -1.0]))


def test_cube_mesh_matches_trimesh_ray_test():
    pose = _pose([0.5, -0.7, 0.3], [0.2, -0.1, 3.0])
    K = _K(100.0, 31.5, 31.5)
    cube, out = _cube_render(pose, K, 64)
    o, d = pinhole_rays(K.double(), 64, 64)
    posed = cube.copy()
    posed.apply_transform(pose.numpy())  # the cube in camera coordinates
    ref = posed.ray.intersects_first(o.numpy(), d.numpy()) >= 0
    hit = (out.ids[0] == 0).view(-1).numpy()
    assert (hit == ref).mean() > 0.99 and ref.mean() > 0.2
    # Normals of the hit faces are unit and face the camera (outward on a closed box).
    n = out.normals[0].view(-1, 3)[torch.from_numpy(hit)]
    assert ((n.norm(dim=-1) - 1).abs() < 1e-5).all()
    assert ((n.double() * d[torch.from_numpy(hit)]).sum(-1) < 0).all()


def test_ellipsoid_occludes_mesh_and_mesh_occludes_ellipsoid():
    K = _K(40.0, 32.0, 32.0)
    pose = _pose([0.0, 0.0, 0.0], [0.0, 0.0, 3.0])
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    # Ellipsoid 0 in front of the cube, ellipsoid 1 inside and hidden by it.
    c = torch.tensor([[[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]]])
    r = torch.tensor([[[0.2, 0.2, 0.2], [0.3, 0.3, 0.3]]])
    rot = torch.eye(3).expand(1, 2, 3, 3)
    out = render(c, r, rot, K, 64, 64, meshes=[cube], mesh_poses=pose[None])
    assert out.ids[0, 32, 32] == 0 and out.depth[0, 32, 32].item() == pytest.approx(1.8, abs=1e-6)
    assert out.ids[0, 32, 26] == 2  # the mesh is id E = 2
    assert not (out.ids == 1).any()
    # Dropping ellipsoid 0 shows the cube's front face behind it.
    keep = torch.tensor([[False, True]])
    out = render(c, r, rot, K, 64, 64, meshes=[cube], mesh_poses=pose[None], ellipsoid_mask=keep)
    assert out.ids[0, 32, 32] == 2 and out.depth[0, 32, 32].item() == pytest.approx(2.5, abs=1e-6)


def _crop_scene():
    centres, radii, rotations = _scene(7, B=2)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    poses = torch.stack([_pose([0.3, 0.2, 0.1], [0.02, 0.01, 0.45])] * 2)
    return (centres, radii, rotations), dict(meshes=[mesh, None], mesh_poses=poses)


def test_cpu_batch_split_over_threads_equals_one_launch(monkeypatch):
    """On the CPU a batch is launched in chunks from several threads (one per torch thread):
    the images are bit-identical to one launch, whatever the split, meshes or not."""
    g = torch.Generator().manual_seed(0)
    b = 7
    c = torch.zeros(b, 17, 3)
    c[..., 2] = 0.5
    c[..., :2] = 0.03 * torch.randn(b, 17, 2, generator=g)
    r = 0.005 + 0.01 * torch.rand(b, 17, 3, generator=g)
    rot = axis_angle_to_matrix(torch.randn(b, 17, 3, generator=g))
    k = torch.tensor([[300.0, 0, 31.5], [0, 300.0, 31.5], [0, 0, 1]])
    mesh = trimesh.creation.capsule(height=0.06, radius=0.03, count=[12, 12])
    poses = torch.eye(4).repeat(b, 1, 1)
    poses[:, 2, 3] = 0.45 + 0.01 * torch.arange(b)
    kw = dict(meshes=[mesh if i % 3 else None for i in range(b)], mesh_poses=poses)
    outs = []
    for threads in (1, 2, 3):
        monkeypatch.setattr(torch, "get_num_threads", lambda n=threads: n)
        outs.append(render(c, r, rot, k, 64, 64, **kw))
    for other in outs[1:]:
        for a, o in zip(outs[0], other, strict=True):
            assert torch.equal(a, o)
    assert (outs[0].ids >= 0).any() and (outs[0].ids == 17).any()  # ellipsoids and meshes hit


_FORKED_RENDER = """
import os, torch
from hoe_train.render import render
torch.set_num_threads(2)
c = torch.zeros(4, 17, 3); c[..., 2] = 0.5
r = torch.full((4, 17, 3), 0.01); rot = torch.eye(3).expand(4, 17, 3, 3).contiguous()
k = torch.tensor([[300.0, 0, 31.5], [0, 300.0, 31.5], [0, 0, 1]])
render(c, r, rot, k, 64, 64); render(c, r, rot, k, 64, 64)  # the parent's pool is running
pid = os.fork()
if pid == 0:
    torch.set_num_threads(2)
    os._exit(0 if (render(c, r, rot, k, 64, 64).ids >= 0).any() else 3)
print("child exit", os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))
"""


def test_threaded_cpu_render_works_in_a_forked_child():
    """A forked process (e.g. a DataLoader worker) has none of its parent's render threads; it
    must make its own instead of waiting on the parent's forever."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _FORKED_RENDER], capture_output=True,
                          text=True, timeout=120)
    assert "child exit 0" in proc.stdout, proc.stderr[-2000:]


def test_crop_at_scale_one_equals_cropped_full_render():
    scene, kw = _crop_scene()
    K = _K(300.0, 64.0, 60.0)
    full = render(*scene, K, 128, 128, **kw)
    i0, j0, n = 30, 41, 48  # crop columns i0.., rows j0..; edges at half-integers
    K_crop, _ = crop_to_box(K, (i0 - 0.5, j0 - 0.5, i0 + n - 0.5, j0 + n - 0.5), n, margin=1.0)
    crop = render(*scene, K_crop, n, n, **kw)
    for a, b in zip(crop, full, strict=True):
        assert torch.equal(a, b[:, j0:j0 + n, i0:i0 + n])
    assert (crop.ids == 17).any()


def test_crop_at_odd_scale_samples_full_pixel_centres():
    # At s = 1/3 crop pixel j's centre is full pixel i0 + 3 j + 1's centre.
    scene, kw = _crop_scene()
    K = _K(300.0, 64.0, 60.0)
    full = render(*scene, K, 128, 128, **kw)
    i0, j0, n = 5, 8, 36
    box = (i0 - 0.5, j0 - 0.5, i0 + 3 * n - 0.5, j0 + 3 * n - 0.5)
    crop = render(*scene, crop_to_box(K, box, n, margin=1.0)[0], n, n, **kw)
    pick = (slice(None), slice(j0 + 1, j0 + 3 * n, 3), slice(i0 + 1, i0 + 3 * n, 3))
    same = crop.ids == full.ids[pick]
    assert same.float().mean() > 0.995
    hit = same & (crop.ids >= 0)
    assert (crop.depth[hit] - full.depth[pick][hit]).abs().max() < 1e-5


def test_crop_projection_consistent():
    g = torch.Generator().manual_seed(3)
    K = torch.tensor([[610.0, 1.5, 322.0], [0.0, 605.0, 241.0], [0.0, 0.0, 1.0]], dtype=F64)
    boxes = torch.tensor([[100.0, 80.0, 220.0, 150.0], [300.0, 200.0, 340.0, 290.0]], dtype=F64)
    K_crop, affine = crop_to_box(K, boxes, 256)
    assert K_crop.shape == (2, 3, 3) and affine.shape == (2, 2, 3)
    X = torch.randn(2, 50, 3, generator=g, dtype=F64) * 0.1 + torch.tensor([0, 0, 0.6], dtype=F64)
    p = X @ K.T
    p = p[..., :2] / p[..., 2:]
    q = X @ K_crop.transpose(-1, -2)
    q = q[..., :2] / q[..., 2:]
    mapped = p @ affine[..., :2].transpose(-1, -2) + affine[:, None, :, 2]
    torch.testing.assert_close(mapped, q, rtol=0, atol=1e-9)
    # The box centre lands on the crop's centre, the square's left edge on the crop's left edge.
    def to_crop(pts):
        return (affine[:, :, :2] @ pts[..., None])[..., 0] + affine[:, :, 2]

    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    torch.testing.assert_close(to_crop(centre), torch.full((2, 2), 127.5, dtype=F64))
    side = 1.3 * (boxes[:, 2:] - boxes[:, :2]).amax(-1)
    edge = centre - side[:, None] / 2
    torch.testing.assert_close(to_crop(edge), torch.full((2, 2), -0.5, dtype=F64))


def test_shade_range_light_and_background():
    c = torch.tensor([[[0.0, 0.0, 0.5]], [[0.01, 0.0, 0.4]]])
    r = torch.full((2, 1, 3), 0.05)
    rot = torch.eye(3).expand(2, 1, 3, 3)
    out = render(c, r, rot, _K(200.0, 31.5, 31.5), 64, 64)
    rng = np.random.default_rng(0)
    bg = backgrounds(2, 64, 64, rng=rng)
    base = torch.tensor([[[0.8, 0.4, 0.2], [0.0, 0.0, 0.0]]] * 2)
    light = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 1.0]])  # at the camera; from behind
    img = shade(out, base_colours=base, light_dir=light, ambient=0.3, background=bg)
    assert img.dtype == torch.uint8 and img.shape == (2, 64, 64, 3)
    back = out.ids < 0
    assert torch.equal(img[back], bg[back])
    # Facing the light at the sphere's centre: the full colour; lit from behind: ambient only.
    assert img[0, 31, 31].tolist() == [204, 102, 51]
    assert img[1, 31, 33].tolist() == [61, 31, 15]
    black = shade(out, base_colours=base, light_dir=light)
    assert (black[back] == 0).all()
    drawn = shade(out, base_colours=base, light_dir=light, rng=np.random.default_rng(0))
    assert torch.equal(drawn, img)


def test_backgrounds_kinds_and_determinism():
    a = backgrounds(40, 32, 48, rng=np.random.default_rng(5))
    b = backgrounds(40, 32, 48, rng=np.random.default_rng(5))
    assert a.dtype == torch.uint8 and a.shape == (40, 32, 48, 3) and a.device.type == "cpu"
    assert torch.equal(a, b)
    a = a.numpy()
    spread = a.reshape(40, -1, 3).std(1).max(-1)
    assert (spread == 0).any() and (spread > 10).sum() > 10  # flat ones and textured ones


def test_visible_masks():
    ids = torch.tensor([[[-1, 0, 1], [16, 17, 3]]], dtype=torch.int32)
    hand, obj = visible_masks(ids, range(1, 17), (0, 17))
    assert hand.tolist() == [[[False, False, True], [True, False, True]]]
    assert obj.tolist() == [[[False, True, False], [False, True, False]]]


def test_visible_masks_match_isin():
    # The lookup table against torch.isin: ids beyond every set and below -1 (to +-2^40), the
    # background id in a set, sets with ids that never occur or below -1, an empty set, int32
    # and int64 ids.
    ids = torch.randint(-3, 25, (3, 17, 19), generator=torch.Generator().manual_seed(0))
    ids[0, 0, :3] = torch.tensor([-(2**40), 2**40, 2**31 + 3])
    for a, b in ((range(1, 17), (17,)), ((-1, 30), ()), ((-7, 4, 4), (0, 24)), ((-1,), (3,))):
        for got, want in zip(visible_masks(ids, a, b), (a, b), strict=True):
            assert got.dtype == torch.bool and got.shape == ids.shape
            assert torch.equal(got, torch.isin(ids, torch.tensor(list(want), dtype=ids.dtype)))
        small = ids.clamp(-100, 100).to(torch.int32)
        i32 = visible_masks(small, a, b)
        want = visible_masks(small.long(), a, b)
        assert all(torch.equal(x, y) for x, y in zip(i32, want, strict=True))


def _good():
    c, r, rot = _scene(0, B=1, E=2)
    return dict(centres=c, radii=r, rotations=rot, K=_K(100.0, 16.0, 16.0), height=32, width=32)


@pytest.mark.parametrize("change, name", [
    (dict(centres=torch.zeros(1, 2, 2)), "centres"),
    (dict(radii=-torch.ones(1, 2, 3)), "radii"),
    (dict(rotations=torch.zeros(1, 2, 3)), "rotations"),
    (dict(K=torch.tensor([[100.0, 0, 16], [1.0, 100, 16], [0, 0, 1]])), "K"),
    (dict(height=0), "height"),
    (dict(width=2.5), "width"),
    (dict(meshes=[None, None]), "meshes"),
    (dict(meshes=["cube"]), "meshes[0]"),
    (dict(mesh_poses=2 * torch.eye(4)[None]), "mesh_poses"),
    (dict(ellipsoid_mask=torch.ones(1, 2)), "ellipsoid_mask"),
])
def test_render_bad_inputs_raise(change, name):
    kw = _good() | change
    with pytest.raises(ValueError, match=name.replace("[", r"\[").replace("]", r"\]")):
        render(kw.pop("centres"), kw.pop("radii"), kw.pop("rotations"), kw.pop("K"),
               kw.pop("height"), kw.pop("width"), **kw)


def test_other_bad_inputs_raise():
    out = render(**_good())
    base, light = torch.rand(1, 3, 3), torch.tensor([[0.0, 0.0, -1.0]])
    cases = [
        (lambda: shade(out, base_colours=torch.rand(1, 3), light_dir=light), "base_colours"),
        (lambda: shade(out, base_colours=base, light_dir=torch.zeros(1, 3)), "light_dir"),
        (lambda: shade(out, base_colours=base, light_dir=light, ambient=2.0), "ambient"),
        (lambda: shade(out, base_colours=base, light_dir=light,
                       background=np.zeros((1, 32, 32, 3))), "background"),
        (lambda: crop_to_box(_K(1.0, 0, 0), (0.0, 0.0, 1.0)), "box_xyxy"),
        (lambda: crop_to_box(_K(1.0, 0, 0), (0.0, 0.0, 1.0, 1.0), 0), "out_size"),
        (lambda: crop_to_box(_K(1.0, 0, 0), (0.0, 0.0, 1.0, 1.0), margin=-1.0), "margin"),
        (lambda: crop_to_box(_K(1.0, 0, 0), (1.0, 1.0, 1.0, 1.0)), "box_xyxy"),
        (lambda: backgrounds(2, 8, 8, rng=0), "rng"),
        (lambda: visible_masks(torch.zeros(1, 2, 2), [1], [0]), "ids"),
    ]
    for call, name in cases:
        with pytest.raises(ValueError, match=name):
            call()


@pytest.mark.cuda
def test_cuda_matches_cpu():
    scene, kw = _crop_scene()
    K = _K(300.0, 64.0, 60.0)
    cpu = render(*scene, K, 128, 128, **kw)
    kw["mesh_poses"] = kw["mesh_poses"].cuda()
    gpu = render(*(t.cuda() for t in scene), K.cuda(), 128, 128, **kw)
    assert (gpu.ids.cpu() == cpu.ids).float().mean() > 0.999
    hit = (gpu.ids.cpu() == cpu.ids) & (cpu.ids >= 0)
    assert (gpu.depth.cpu() - cpu.depth)[hit].abs().max() < 1e-5
