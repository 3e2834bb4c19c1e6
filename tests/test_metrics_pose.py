"""State-error metrics (hoe_train.metrics.pose) against hand-computed cases."""

import math

import numpy as np
import pytest
import torch

from hoe_train.geometry.silhouette import ellipse_mask, pinhole_ellipse
from hoe_train.hand import HandModel
from hoe_train.metrics import (
    ROOT_MIDDLE_MCP,
    ROOT_WRIST,
    align_reference_mesh,
    mask_iou,
    mpjpe_mm,
    mpvpe_mm,
    state_masks,
    summarise,
)


def joints(seed=0, batch=None):
    rng = np.random.default_rng(seed)
    shape = (21, 3) if batch is None else (batch, 21, 3)
    return rng.normal(0.0, 0.04, shape) + np.array([0.0, 0.0, 0.5])


# -- MPJPE -----------------------------------------------------------------------------------

def test_mpjpe_pure_translation():
    gt = joints(batch=2)
    d = np.array([0.01, -0.02, 0.005])  # [m]
    pred = gt + d
    np.testing.assert_allclose(mpjpe_mm(pred, gt), np.linalg.norm(d) * 1e3, rtol=1e-12)
    for root in (ROOT_WRIST, ROOT_MIDDLE_MCP):
        np.testing.assert_allclose(mpjpe_mm(pred, gt, root=root), 0.0, atol=1e-9)


def test_mpjpe_one_joint_moved():
    gt = joints()
    pred = gt.copy()
    pred[5, 1] += 0.021  # one joint 21 mm off: mean over 21 joints is 1 mm
    assert mpjpe_mm(pred, gt)[0] == pytest.approx(1.0)
    assert mpjpe_mm(pred, gt, root=ROOT_WRIST)[0] == pytest.approx(1.0)
    wrist = gt.copy()
    wrist[0, 0] += 0.021  # re-centred at the wrist, the 20 other joints are each 21 mm off
    assert mpjpe_mm(wrist, gt, root=ROOT_WRIST)[0] == pytest.approx(20.0)
    assert mpjpe_mm(wrist, gt, root=ROOT_MIDDLE_MCP)[0] == pytest.approx(1.0)


def test_mpjpe_missing_annotations_and_torch():
    gt = joints(batch=3)
    pred = gt + 0.003
    gt[1, 4] = np.nan  # absent annotation
    err = mpjpe_mm(torch.tensor(pred, dtype=torch.float32), torch.tensor(gt),
                   valid=torch.tensor([True, True, False]))
    assert err.shape == (3,)
    assert err[0] == pytest.approx(math.sqrt(3) * 3.0, rel=1e-5)
    assert np.isnan(err[1:]).all()
    s = summarise(err)
    assert (s.count, s.missing) == (1, 2)
    assert s.mean == pytest.approx(err[0])
    empty = summarise([np.nan, np.nan])
    assert (empty.count, empty.missing) == (0, 2) and math.isnan(empty.mean)


def test_mpjpe_bad_input():
    with pytest.raises(ValueError, match=r"pred must have shape \(B, 21, 3\)"):
        mpjpe_mm(np.zeros((2, 20, 3)), np.zeros((2, 21, 3)))
    with pytest.raises(ValueError, match="root"):
        mpjpe_mm(joints(), joints(), root=21)
    with pytest.raises(ValueError, match="valid"):
        mpjpe_mm(joints(batch=2), joints(batch=2), valid=[True])


# -- mask IoU --------------------------------------------------------------------------------

def test_mask_iou_known_masks():
    a = np.zeros((2, 20, 10), bool)
    b = np.zeros((2, 20, 10), bool)
    a[0, 0:10] = True  # 100 px
    b[0, 5:15] = True  # 100 px, 50 shared: IoU 50 / 150
    a[1, :2, :2] = True
    b[1, :2, :2] = True
    iou = mask_iou(a, b)
    np.testing.assert_allclose(iou, [1 / 3, 1.0])
    empty = np.zeros((20, 10), bool)
    assert np.isnan(mask_iou(empty, empty)).all()  # undefined, not perfect
    assert mask_iou(a[0], empty)[0] == 0.0
    assert np.isnan(mask_iou(a, b, valid=[False, True])[0])
    with pytest.raises(ValueError, match="same shape|one shape"):
        mask_iou(a, b[:, :10])


@pytest.fixture(scope="module")
def camera_state():
    hm = HandModel().double()
    beta, theta, phi = (x.double() for x in hm.zeros(1))
    phi[0, 6:] = torch.tensor([0.0, 0.0, -0.03])  # object 3 cm nearer the camera than default
    return hm(beta, theta, phi, translation=torch.tensor([[0.0, 0.0, 0.45]]).double())


def test_state_masks_match_exact_silhouettes(camera_state):
    K = torch.tensor([[280.0, 0.0, 127.5], [0.0, 280.0, 127.5], [0.0, 0.0, 1.0]])
    hand, obj = state_masks(camera_state, K, 256, 256, hand="ellipsoids")
    assert hand.shape == obj.shape == (1, 256, 256) and hand.dtype == bool
    assert not (hand & obj).any()  # each pixel is one thing: what its ray hits first
    # The visible union equals the union of the exact analytic silhouettes of all 17.
    m, S, ok = pinhole_ellipse(camera_state.centres[0], camera_state.radii[0],
                               camera_state.rotations[0], K.double())
    assert ok.all()
    union = ellipse_mask(m, S, 256, 256).any(0).numpy()
    assert mask_iou(hand | obj, union)[0] > 0.995
    # The object's silhouette alone is exact where the object is in front.
    obj_only = ellipse_mask(m[0], S[0], 256, 256).numpy()
    assert mask_iou(obj, obj_only)[0] > 0.99
    # The paper's hull-smoothed mesh covers at least the ellipsoids' pixels (its creases filled).
    hand_mesh, obj_mesh = state_masks(camera_state, K, 256, 256, hand="mesh")
    assert hand_mesh.sum() >= 0.98 * hand.sum()
    assert (hand & ~hand_mesh).sum() < 0.02 * hand.sum()
    assert mask_iou(obj_mesh, obj)[0] > 0.97
    with pytest.raises(ValueError, match="hand must be"):
        state_masks(camera_state, K, hand="hulls")


# -- MPVPE -----------------------------------------------------------------------------------

A, B, C = 0.04, 0.03, 0.02  # [m] half extents of the reference box
BOX = np.array([[x, y, z] for x in (-A, A) for y in (-B, B) for z in (-C, C)])
CENTRE = np.array([0.01, -0.02, 0.5])


def rz(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def gt_pose(n=1):
    return (np.repeat(np.eye(3)[None], n, 0), np.repeat(CENTRE[None], n, 0),
            (np.repeat(CENTRE[None], n, 0), np.repeat([[A, B, C]], n, 0),
             np.repeat(np.eye(3)[None], n, 0)))


def test_mpvpe_translation_and_rotation():
    rot, centre, ell = gt_pose()
    d = np.array([0.003, 0.004, -0.012])  # 13 mm
    shifted = (CENTRE[None] + d, ell[1], ell[2])
    assert mpvpe_mm(BOX, rot, centre, ell, shifted)[0] == pytest.approx(13.0)
    theta = 0.3  # every corner moves 2 sin(theta/2) sqrt(A^2 + B^2)
    expect = 2 * math.sin(theta / 2) * math.hypot(A, B) * 1e3
    turned = (ell[0], ell[1], rz(theta)[None])
    for axes in ("match", "min", "none"):
        assert mpvpe_mm(BOX, rot, centre, ell, turned, axes=axes)[0] == pytest.approx(expect)
    # A turn by pi - theta is the same ellipsoid as a turn by -theta: resolved to the latter.
    far = (ell[0], ell[1], rz(math.pi - theta)[None])
    assert mpvpe_mm(BOX, rot, centre, ell, far)[0] == pytest.approx(expect)
    posed = align_reference_mesh(BOX, rot, centre, ell, ell)
    np.testing.assert_allclose(posed[0], BOX + CENTRE, atol=1e-12)


def test_mpvpe_axis_relabelling_is_free():
    rot, centre, ell = gt_pose()
    # (B, A, C) along the axes of Rz(pi/2) describes exactly the true ellipsoid.
    relabelled = (ell[0], np.array([[B, A, C]]), rz(math.pi / 2)[None])
    assert mpvpe_mm(BOX, rot, centre, ell, relabelled)[0] == pytest.approx(0.0, abs=1e-9)
    assert mpvpe_mm(BOX, rot, centre, ell, relabelled, axes="min")[0] == pytest.approx(
        0.0, abs=1e-9)
    # Taken literally the box turns by 90 degrees: 2 sin(45 deg) sqrt(A^2 + B^2) per corner.
    literal = mpvpe_mm(BOX, rot, centre, ell, relabelled, axes="none")[0]
    assert literal == pytest.approx(math.sqrt(2) * math.hypot(A, B) * 1e3)


def test_mpvpe_scale_option():
    rot, centre, ell = gt_pose()
    doubled = (ell[0], 2 * ell[1], ell[2])
    assert mpvpe_mm(BOX, rot, centre, ell, doubled)[0] == pytest.approx(0.0, abs=1e-9)
    # Stretched with the estimate, every corner doubles its distance from the centre.
    assert mpvpe_mm(BOX, rot, centre, ell, doubled, scale=True)[0] == pytest.approx(
        math.sqrt(A * A + B * B + C * C) * 1e3)


def test_mpvpe_batched_missing_and_torch():
    rot, centre, ell = gt_pose(3)
    pred = (ell[0] + np.array([0.0, 0.005, 0.0]), ell[1].copy(), ell[2])
    pred[1][1] = np.nan  # no estimate for sample 1
    err = mpvpe_mm(torch.tensor(BOX), torch.tensor(rot), centre, ell, pred,
                   valid=np.array([True, True, False]))
    assert err[0] == pytest.approx(5.0) and np.isnan(err[1:]).all()
    assert summarise(err)[2:] == (1, 2)
    with pytest.raises(ValueError, match="axes"):
        mpvpe_mm(BOX, rot, centre, ell, pred, axes="best")
    with pytest.raises(ValueError, match="vertices"):
        mpvpe_mm(BOX[:, :2], rot, centre, ell, pred)
    with pytest.raises(ValueError, match="same number of samples"):
        mpvpe_mm(BOX, rot[:2], centre, ell, pred)
