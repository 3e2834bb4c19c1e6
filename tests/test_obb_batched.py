"""The batched torch OBB fit against trimesh's exhaustive hull-face search, and its contracts.

Reference: ``trimesh.bounds.oriented_bounds(points, angle_digits=6)``. Its default
(``angle_digits=1``) merges hull normals and gives boxes up to 20% too large, so it is not used.
trimesh only tries boxes with a face flush with a hull face, which is not always the smallest
box: the batched fit is often smaller, and where both find the same box (volumes within 0.1%) the
radii and the axes that are well defined (radii > 5% apart) are compared.
"""

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from hoe_train.geometry.obb_batched import box_agreement, box_volume, obb_batched, obb_local_minima


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Thousands of small tensor operations: on a shared 2-core machine a second intra-op thread
    # mostly waits for the first (a 40x slowdown was seen under load).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _cloud(rng, kind: str, n: int) -> np.ndarray:
    """n points [m]: uniform in a box or on an ellipsoid of random size, pose and place."""
    r = np.sort(rng.uniform(0.005, 0.03, 3))
    if kind == "box":
        p = rng.uniform(-1, 1, (n, 3)) * r
    else:
        u = rng.normal(size=(n, 3))
        p = u / np.linalg.norm(u, axis=1, keepdims=True) * r
    return p @ Rotation.random(random_state=rng).as_matrix().T + rng.normal(size=3) * 0.05


def _reference(points: np.ndarray):
    """trimesh's box: radii (3,) [m] and axes (3, 3) (columns)."""
    to_box, extents = trimesh.bounds.oriented_bounds(points, angle_digits=6)
    return 0.5 * extents, to_box[:3, :3].T  # rows of to_box's rotation are the box axes


def compare_with_trimesh(points: np.ndarray, radii: torch.Tensor, rotations: torch.Tensor):
    """Volume ratio ours / trimesh (B,), same-volume mask (B,), radii error (B,), angle [deg]
    (B,) of the well-defined axes."""
    ref = [_reference(p) for p in points]
    ref_r = torch.tensor(np.stack([a for a, _ in ref]))
    ref_rot = torch.tensor(np.stack([b for _, b in ref]))
    ratio = (radii.double().prod(-1) / ref_r.prod(-1)).numpy()
    rel, ang = box_agreement(radii.double(), rotations.double(), ref_r, ref_rot)
    return ratio, np.abs(ratio - 1) < 1e-3, rel.numpy(), np.degrees(ang.numpy())


@pytest.mark.parametrize("kind, n", [("box", 40), ("box", 200), ("ellipsoid", 40),
                                     ("ellipsoid", 200)])
def test_matches_or_beats_trimesh_on_random_clouds(kind, n):
    rng = np.random.default_rng(7)
    pts = np.stack([_cloud(rng, kind, n) for _ in range(30)])
    c, r, rot = obb_batched(torch.tensor(pts, dtype=torch.float32))
    ratio, same, rel, ang = compare_with_trimesh(pts, r, rot)
    assert ratio.max() < 1.02  # never much larger than the reference ...
    assert (ratio < 1.001).mean() >= 0.9  # ... and as small or smaller for nearly all
    # Where the volumes agree (within 0.1%) it is mostly the same box; not always: boxes of
    # near-equal volume can differ by a few percent in their radii.
    assert same.sum() >= 2
    assert ((rel < 0.01) & (ang < 1.0))[same].mean() >= 0.7
    # The box bounds every point, and its centre / radii / axes describe it.
    local = (torch.tensor(pts) - c.double()[:, None]) @ rot.double()
    # The box is fit in float32: 1e-7 m ~ 5 ulps (eps 1.2e-7) of coordinates |x| < 0.2 m.
    assert (local.abs() <= r.double()[:, None] * (1 + 1e-5) + 1e-7).all()


def test_matches_trimesh_on_fake_mano_segments():
    """Posed segments of the fake MANO with its vertices on the link ellipsoids (exponent 2):
    sparse samples of near-round shapes, the hard case for a box fit."""
    from hoe_train.mano import ManoLayer, ManoModel
    from hoe_train.mano.fake import fake_mano_raw

    raw = fake_mano_raw(1, exponent=2.0)
    model = ManoModel(
        v_template=raw["v_template"], shapedirs=raw["shapedirs"], posedirs=raw["posedirs"],
        J_regressor=raw["J_regressor"].toarray(), weights=raw["weights"],
        kintree_table=raw["kintree_table"], parents=np.array([-1, *raw["kintree_table"][0, 1:]]),
        faces=raw["f"].astype(np.int64), hands_components=raw["hands_components"],
        hands_mean=raw["hands_mean"], side="right")
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(3, 48, generator=g, dtype=torch.float64) * 0.3
    verts = ManoLayer(model)(pose, torch.zeros(3, 10, dtype=torch.float64)).vertices
    labels = raw["weights"].argmax(1)
    for k in (0, 1, 5, 9, 13):  # palm, index1, middle2, pinky3, thumb1
        pts = verts[:, labels == k].numpy()
        _, r, rot = obb_batched(torch.tensor(pts))
        ratio, _, _, _ = compare_with_trimesh(pts, r, rot)
        assert ratio.max() < 1.01, k


def test_box_corners_and_conventions():
    rng = np.random.default_rng(0)
    r_true = np.array([0.004, 0.011, 0.02])
    rots = Rotation.random(8, random_state=1).as_matrix()
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * r_true
    # A box's corners plus some interior points: the box itself is the answer.
    pts = np.concatenate((corners, rng.uniform(-1, 1, (12, 3)) * r_true))
    centre = rng.normal(size=(8, 3)) * 0.1
    x = torch.tensor(pts[None] @ rots.transpose(0, 2, 1) + centre[:, None])
    c, r, rot = obb_batched(x)
    assert c.dtype == r.dtype == rot.dtype == torch.float64
    torch.testing.assert_close(c, torch.tensor(centre), atol=1e-9, rtol=0)
    torch.testing.assert_close(r, torch.tensor(r_true).expand(8, 3), atol=1e-9, rtol=0)
    torch.testing.assert_close(rot.transpose(1, 2) @ rot, torch.eye(3, dtype=torch.float64)
                               .expand(8, 3, 3), atol=1e-9, rtol=0)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(8, dtype=torch.float64))
    _, ang = box_agreement(r, rot, torch.tensor(r_true).expand(8, 3), torch.tensor(rots))
    assert ang.max() < 1e-6
    # float32 in, float32 out
    assert obb_batched(x.float())[1].dtype == torch.float32


def test_mask_ignores_padding_and_results_are_equivariant():
    rng = np.random.default_rng(3)
    pts = torch.tensor(np.stack([_cloud(rng, "ellipsoid", 30) for _ in range(6)]))
    padded = torch.cat((pts, 5.0 + torch.rand(6, 9, 3, dtype=torch.float64)), 1)  # far outliers
    mask = torch.arange(39) < 30
    a = obb_batched(pts)
    b = obb_batched(padded, mask.expand(6, -1))
    # The same box up to rounding: the centroid and covariance sum 39 terms instead of 30, which
    # moves the centred points by ulps of the coordinates (|x| < 0.2 m) and turns the box by
    # those ulps over a hull edge (|x| / edge < ~30): 1e3 eps (float64) leaves room for 30x that.
    tol = 1e3 * torch.finfo(torch.float64).eps
    scale = pts.abs().max().item()  # [m]
    for u, v, unit in zip(a, b, (scale, scale, 1.0), strict=True):
        torch.testing.assert_close(v, u, rtol=0, atol=tol * unit)
    # A rigid motion of the points moves the box with them: the same size (nearly: the search
    # is not exactly equivariant, its grids are).
    q = torch.tensor(Rotation.random(random_state=2).as_matrix())
    c, r, rot = obb_batched(pts @ q.T + 0.3)
    torch.testing.assert_close(r.prod(-1), a[1].prod(-1), rtol=1e-2, atol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_box_is_continuous_in_the_points(dtype):
    """Points moved by 2 ulps give the same box up to rounding, not another local minimum (as
    when support directions lay on the box axes: a flush side's two ends tied there and rounding
    picked one, which moved 24 of 60 boxes here by up to 0.2% in volume). What a CPU's or thread
    count's rounding, or padding, changes in the inputs thus changes the box by rounding only."""
    rng = np.random.default_rng(3)
    pts = torch.tensor(np.stack([_cloud(rng, kind, 30) for kind in ("ellipsoid", "box")
                                 for _ in range(30)]), dtype=dtype)
    eps = torch.finfo(dtype).eps
    nudged = pts * (1 + eps * torch.randint(-2, 3, pts.shape, generator=torch.Generator()
                                            .manual_seed(0)).to(dtype))
    vol, vol_nudged = obb_batched(pts)[1].prod(-1), obb_batched(nudged)[1].prod(-1)
    # 2 ulps of coordinates |x| < 0.2 m on extents > 0.01 m (factor 40), for 3 extents, each
    # also changed through the axes' turn by the same relative amount: 2 * 40 * 3 * 2 ~ 500 eps.
    torch.testing.assert_close(vol_nudged, vol, rtol=500 * eps, atol=0)


def test_never_larger_than_the_starts():
    rng = np.random.default_rng(5)
    pts = torch.tensor(np.stack([_cloud(rng, "box", 50) for _ in range(40)]))
    init = torch.tensor(Rotation.random(40 * 3, random_state=4).as_matrix()).view(40, 3, 3, 3)
    _, r, rot = obb_batched(pts, init=init)
    vol = 8 * r.prod(-1)
    assert torch.allclose(box_volume(pts, rot), vol)
    start_vol = torch.stack([box_volume(pts, init[:, s]) for s in range(3)], 1).amin(1)
    x = pts - pts.mean(1, keepdim=True)
    pca = torch.linalg.eigh(x.transpose(1, 2) @ x)[1]
    assert (vol <= start_vol * (1 + 1e-12)).all()
    assert (vol <= box_volume(pts, pca) * (1 + 1e-12)).all()
    _, r_global, _ = obb_batched(pts)
    assert (8 * r_global.prod(-1) <= box_volume(pts, pca) * (1 + 1e-12)).all()


def test_local_minima_are_distinct_and_sorted():
    rng = np.random.default_rng(11)
    pts = torch.tensor(np.stack([_cloud(rng, "ellipsoid", 40) for _ in range(4)]))
    rots, logv = obb_local_minima(pts, k=4)
    assert rots.shape == (4, 4, 3, 3) and logv.shape == (4, 4)
    assert (logv[:, 1:] >= logv[:, :1] - 1e-12).all()  # the first is the smallest
    for s in range(4):
        torch.testing.assert_close(torch.log(box_volume(pts, rots[:, s])), logv[:, s])
    x = pts - pts.mean(1, keepdim=True)
    pca = torch.linalg.eigh(x.transpose(1, 2) @ x)[1]
    assert (logv[:, 0] <= torch.log(box_volume(pts, pca)) + 1e-12).all()


def test_box_agreement_ignores_symmetries_and_equal_radii():
    q = torch.tensor(Rotation.random(random_state=0).as_matrix())[None]
    flip = torch.tensor([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]], dtype=torch.float64)
    r = torch.tensor([[1.0, 2.0, 3.0]])
    rel, ang = box_agreement(r[:, [1, 0, 2]], q @ flip, r, q)  # the same box, relabelled
    assert rel.item() == 0 and ang.item() < 1e-7
    spin = torch.tensor(Rotation.from_rotvec([0.3, 0, 0]).as_matrix())[None]
    round_ = torch.tensor([[1.0, 2.0, 2.01]])  # axes 1 and 2 undetermined: only axis 0 counts
    assert box_agreement(round_, q @ spin, round_, q)[1].item() < 1e-7
    tilt = torch.tensor(Rotation.from_rotvec([0, 0, 0.02]).as_matrix())[None]
    assert math.isclose(box_agreement(r, q @ tilt, r, q)[1].item(), 0.02, rel_tol=1e-6)


@pytest.mark.parametrize("points, mask, message", [
    (torch.zeros(4, 3), None, "shape (B, P, 3)"),
    (torch.zeros(2, 5, 2), None, "shape (B, P, 3)"),
    (torch.zeros(0, 5, 3), None, "B = 0"),
    (torch.zeros(2, 5, 3, dtype=torch.int64), None, "floating point"),
    (torch.rand(2, 3, 3), None, ">= 4 valid points"),
    (torch.rand(2, 6, 3), torch.tensor([[1, 1, 1, 0, 0, 0]] * 2, dtype=torch.bool),
     ">= 4 valid points"),
    (torch.rand(2, 6, 3), torch.ones(2, 5, dtype=torch.bool), "mask must have shape"),
    (torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.2, 0]]]), None,
     "flat"),
    (torch.full((1, 5, 3), float("nan")), None, "finite"),
])
def test_bad_input_is_refused(points, mask, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        obb_batched(points, mask)


def test_bad_init_is_refused():
    with pytest.raises(ValueError, match="init must have shape"):
        obb_batched(torch.rand(3, 8, 3), init=torch.eye(3).expand(2, 3, 3))
