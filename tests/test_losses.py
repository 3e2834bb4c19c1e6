"""Training losses: pixel targets, the weak-perspective projection Pi and L_S1 / L_S2."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hoe_train.data.schema import FLAGS
from hoe_train.data.synthetic import generate_batch
from hoe_train.geometry.rotations import axis_angle_to_matrix
from hoe_train.geometry.silhouette import ellipse_mask, orthographic_ellipse
from hoe_train.hand.model import HandModel
from hoe_train.losses.objective import STAGE1_TERMS, STAGE2_TERMS, LossWeights, StageLoss
from hoe_train.losses.projection import (
    DEFAULT_SCALE,
    fit_weak_perspective,
    project_masks,
    weak_perspective_from_depth,
)
from hoe_train.losses.targets import (
    crop_to_grid,
    gaussian_heatmaps,
    grid_to_crop,
    sample_maps,
    soft_argmax_2d,
)

HAND_FLAGS = ("hand_3d", "hand_2d", "hand_mask", "hand_ellipsoids")
OBJECT_FLAGS = ("object_pose", "object_mask", "object_physics")


# ----------------------------------------------------------------------------------------------
# targets


def test_grid_convention_round_trip():
    u = torch.tensor([[-0.5, 1.5, 127.5, 253.5, 255.5]])
    q = crop_to_grid(u)
    assert torch.allclose(q, torch.tensor([[-0.5, 0.0, 31.5, 63.0, 63.5]]))
    assert torch.allclose(grid_to_crop(q), u)


def test_gaussian_peak_at_the_right_pixel():
    # (u, v) = (101.3, 57.8) lies in grid pixel (col, row) = (25.08, 13.95) -> (25, 14).
    pts = torch.tensor([[[101.3, 57.8], [4 * 10 + 1.5, 4 * 40 + 1.5], [float("nan"), 3.0]]])
    valid = torch.tensor([[True, True, True]])
    h = gaussian_heatmaps(pts, valid, size=64, image_size=256, sigma=2.0)
    assert h.shape == (1, 3, 64, 64)
    row, col = divmod(int(h[0, 0].argmax()), 64)
    assert (row, col) == (14, 25)
    # A point on a grid pixel centre peaks there at exactly 1, with the gaussian's profile.
    assert h[0, 1, 40, 10] == pytest.approx(1.0)
    assert h[0, 1, 40, 12].item() == pytest.approx(math.exp(-4 / 8), rel=1e-5)
    assert h[0, 2].abs().max() == 0  # NaN point: a zero map, no NaN
    h = gaussian_heatmaps(pts, torch.tensor([[False, True, True]]))
    assert h[0, 0].abs().max() == 0 and h[0, 1].max() == pytest.approx(1.0)


def test_soft_argmax_recovers_points(gen):
    pts = torch.rand(8, 22, 2, generator=gen) * 200 + 28
    h = gaussian_heatmaps(pts, torch.ones(8, 22, dtype=torch.bool))
    err = (soft_argmax_2d(h, image_size=256) - pts).norm(dim=-1)
    assert err.max() < 0.5


def test_sample_maps_exact_on_a_linear_map(gen):
    b, p, size = 3, 5, 64
    coef = torch.randn(b, p, 3, generator=gen, dtype=torch.float64)
    q = torch.arange(size, dtype=torch.float64)
    u = grid_to_crop(q)  # crop coordinates of the grid pixel centres
    maps = (coef[..., 0, None, None] * u + coef[..., 1, None, None] * u[:, None]
            + coef[..., 2, None, None])
    pts = torch.rand(b, p, 2, generator=gen, dtype=torch.float64) * (u[-1] - u[0]) + u[0]
    read = sample_maps(maps, pts, image_size=256)
    expect = coef[..., 0] * pts[..., 0] + coef[..., 1] * pts[..., 1] + coef[..., 2]
    assert torch.allclose(read, expect, atol=1e-9)
    pts[0, 0] = float("nan")
    assert torch.isfinite(sample_maps(maps, pts)).all()


# ----------------------------------------------------------------------------------------------
# projection


def test_weak_perspective_fit_recovers_s_and_t(gen):
    xyz = torch.randn(4, 21, 3, generator=gen, dtype=torch.float64) * 0.05
    s = torch.tensor([800.0, 1200.0, 300.0, 2000.0], dtype=torch.float64)
    t = torch.randn(4, 2, generator=gen, dtype=torch.float64) * 50 + 128
    uv = s[:, None, None] * xyz[..., :2] + t[:, None]
    valid = torch.ones(4, 21, dtype=torch.bool)
    valid[1, 5:] = False
    xyz[1, 5:] = float("nan")  # absent points: never touched
    s_fit, t_fit, ok = fit_weak_perspective(xyz, uv, valid)
    assert ok.all()
    assert torch.allclose(s_fit, s, rtol=1e-10)
    assert torch.allclose(t_fit, t, atol=1e-8)
    # Fewer than two valid points: ok False, finite defaults.
    valid[2, 1:] = False
    valid[3] = False
    s_fit, t_fit, ok = fit_weak_perspective(xyz, uv, valid)
    assert ok.tolist() == [True, True, False, False]
    assert torch.isfinite(s_fit).all() and torch.isfinite(t_fit).all()
    assert s_fit[2:].tolist() == [DEFAULT_SCALE, DEFAULT_SCALE]
    assert torch.allclose(t_fit[2], uv[2, 0])


def test_weak_perspective_from_depth():
    K = torch.tensor([[[600.0, 0, 128], [0, 620.0, 128], [0, 0, 1]]]).repeat(2, 1, 1)
    s, t, ok = weak_perspective_from_depth(K, torch.tensor([0.5, float("nan")]),
                                           torch.tensor([[100.0, 90.0], [1.0, 2.0]]))
    assert ok.tolist() == [True, False]
    assert s[0].item() == pytest.approx(610.0 / 0.5)
    assert t[0].tolist() == [100.0, 90.0] and torch.isfinite(s).all()


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_project_masks_matches_the_ellipse_mask(gen):
    centres = torch.tensor([[[0.01, -0.02, 0.05]]], dtype=torch.float64)
    radii = torch.tensor([[[0.04, 0.02, 0.015]]], dtype=torch.float64)
    rot = axis_angle_to_matrix(torch.tensor([[[0.3, -0.5, 0.9]]], dtype=torch.float64))
    s = torch.tensor([900.0], dtype=torch.float64)
    t = torch.tensor([[120.0, 140.0]], dtype=torch.float64)
    soft = project_masks(centres, radii, rot, s, t, size=64, image_size=256, sigma=0.5)
    assert soft.shape == (1, 64, 64)
    # Reference: the exact ellipse at full resolution, area-downsampled to the 64 x 64 grid.
    m, S = orthographic_ellipse(centres, radii, rot, scale=s[:, None], offset=t[:, None])
    full = ellipse_mask(m, S, 256, 256)[:, 0]
    coarse = F.avg_pool2d(full[:, None].double(), 4)[:, 0]
    assert _iou(soft > 0.5, coarse > 0.5) > 0.9
    # The soft edge adds a little area on a curved boundary (here 3 % of a ~110 px ellipse).
    assert abs(float(soft.sum() - coarse.sum())) < 0.05 * float(coarse.sum())
    # At full resolution the 0.5 level set is the exact ellipse.
    soft_full = project_masks(centres, radii, rot, s, t, size=256, image_size=256, sigma=0.5)
    assert _iou(soft_full > 0.5, full) > 0.97


def test_project_masks_union_and_chunks(gen):
    model = HandModel()
    beta = torch.randn(2, 16, 3, generator=gen) * 0.1
    theta = torch.randn(2, 16, 3, generator=gen) * 0.3
    st = model(beta, theta)
    s, t = torch.tensor([1500.0, 1800.0]), torch.tensor([[128.0, 128.0], [110.0, 150.0]])
    a = project_masks(st.centres[:, 1:], st.radii[:, 1:], st.rotations[:, 1:], s, t, chunk=None)
    b = project_masks(st.centres[:, 1:], st.radii[:, 1:], st.rotations[:, 1:], s, t, chunk=3)
    assert torch.allclose(a, b, atol=1e-6)
    assert 20 < float((a > 0.5).sum()) / 2 < 64 * 64 / 2


# ----------------------------------------------------------------------------------------------
# StageLoss


def _stack(samples: list[dict], dtype=torch.float32) -> dict:
    out = {}
    for key, value in samples[0].items():
        if isinstance(value, str) or key == "image":
            continue
        t = torch.as_tensor(np.stack([s[key] for s in samples]))
        out[key] = t.to(dtype) if t.is_floating_point() else t
    return out


def _kind(has: np.ndarray) -> str:
    hand = has[[FLAGS.index(f) for f in HAND_FLAGS]].any()
    obj = has[[FLAGS.index(f) for f in OBJECT_FLAGS]].any()
    return {(True, True): "both", (True, False): "hand", (False, True): "object"}[(hand, obj)]


@pytest.fixture(scope="module")
def synth():
    """Synthetic samples grouped by kind ("both", "hand", "object")."""
    samples = generate_batch(0, 0, 16)
    groups: dict[str, list] = {"both": [], "hand": [], "object": []}
    for s in samples:
        groups[_kind(s["has"])].append(s)
    assert all(groups.values()), {k: len(v) for k, v in groups.items()}
    return groups


def _prediction(batch: dict, *, exact: bool, gen=None, size: int = 64) -> dict:
    """Network outputs: the ground truth itself (``exact``; NaN-free) or random ones."""
    B = batch["has"].shape[0]
    if exact:
        nz = torch.nan_to_num
        pts = torch.cat((batch["joints_2d"], batch["object_centre_2d"][:, None]), 1)
        ok = torch.isfinite(pts).all(-1)
        z = torch.cat((batch["joints_3d"][..., 2], batch["object_centre_3d"][:, None, 2]), 1)
        z = nz(z - batch["palm_centre"][:, None, 2])
        out = {"heatmaps": gaussian_heatmaps(nz(pts), ok, size),
               "zmaps": z[..., None, None].expand(B, 22, size, size).clone(),
               "beta": nz(batch["beta"]), "theta": nz(batch["theta"]), "phi": nz(batch["phi"])}
        for key in ("hand_mask", "object_mask"):
            gt = F.adaptive_avg_pool2d(batch[key][:, None].float(), size)
            out[key] = torch.logit(gt.clamp(1e-4, 1 - 1e-4))
    else:
        out = {"heatmaps": torch.rand(B, 22, size, size, generator=gen) * 0.1,
               "zmaps": torch.randn(B, 22, size, size, generator=gen) * 0.02,
               "hand_mask": torch.randn(B, 1, size, size, generator=gen),
               "object_mask": torch.randn(B, 1, size, size, generator=gen),
               "beta": torch.randn(B, 16, 3, generator=gen) * 0.1,
               "theta": torch.randn(B, 16, 3, generator=gen) * 0.3,
               "phi": torch.randn(B, 9, generator=gen) * 0.1}
    return {k: v.detach().clone().requires_grad_(True) for k, v in out.items()}


def _joints(out: dict) -> torch.Tensor:
    """Stand-in for the joint regressor J(beta, theta): the hand model's own joints."""
    return HandModel()(out["beta"], out["theta"]).joints


def test_zero_loss_at_the_ground_truth(synth):
    batch = _stack(synth["both"] + synth["hand"])
    out = _prediction(batch, exact=True)
    total, terms = StageLoss(2, LossWeights())(out, batch, _joints(out))
    for key in ("beta", "theta", "phi"):
        assert terms[key].item() == 0.0, key
    assert terms["joints"].item() < 1e-6  # cm^2: float32 kinematics only
    assert terms["heatmaps"].item() < 1e-10
    assert terms["zmaps"].item() < 1e-4  # cm
    assert terms["projection"].item() < 1e-6
    assert torch.isfinite(total)


def test_positive_loss_away_from_the_ground_truth(synth, gen):
    batch = _stack(synth["both"] + synth["hand"] + synth["object"])
    out = _prediction(batch, exact=False, gen=gen)
    total, terms = StageLoss(2, LossWeights())(out, batch, _joints(out))
    assert set(terms) == {*STAGE2_TERMS, "total"}
    for key in STAGE2_TERMS:
        assert terms[key].item() > 0, key
    w = LossWeights()
    expect = sum(getattr(w, k) * terms[k] for k in STAGE2_TERMS)
    assert torch.allclose(total, expect) and terms["total"] is total


def test_stage_terms(synth, gen):
    batch = _stack(synth["both"])
    out = _prediction(batch, exact=False, gen=gen)
    _, t1 = StageLoss(1, LossWeights())(out, batch, _joints(out))
    _, t2 = StageLoss(2, LossWeights())(out, batch, _joints(out))
    assert set(t1) == {*STAGE1_TERMS, "total"}
    assert "phi" not in t1 and "projection" not in t1
    assert {"phi", "projection"} <= set(t2)
    for key in STAGE1_TERMS:
        assert torch.allclose(t1[key], t2[key]), key
    _, t0 = StageLoss(1, LossWeights(), penetration=False)(out, batch, _joints(out))
    assert t0["penetration"].item() == 0.0 and t1["penetration"].item() > 0


@pytest.mark.parametrize("stage", [1, 2])
def test_every_term_differentiable(synth, gen, stage):
    batch = _stack(synth["both"] + synth["hand"] + synth["object"])
    out = _prediction(batch, exact=False, gen=gen)
    _, terms = StageLoss(stage, LossWeights())(out, batch, _joints(out))
    for key in (STAGE2_TERMS if stage == 2 else STAGE1_TERMS):
        grads = torch.autograd.grad(terms[key], list(out.values()), retain_graph=True,
                                    allow_unused=True)
        grads = [g for g in grads if g is not None]
        assert grads, key
        assert all(torch.isfinite(g).all() for g in grads), key
        assert any(g.abs().max() > 0 for g in grads), key
    terms["total"].backward()
    assert all(torch.isfinite(v.grad).all() for v in out.values())


@pytest.mark.parametrize("stage", [1, 2])
def test_hand_only_batch_leaves_the_object_untouched(synth, gen, stage):
    batch = _stack(synth["hand"])
    assert torch.isnan(batch["phi"]).all()
    out = _prediction(batch, exact=False, gen=gen)
    total, terms = StageLoss(stage, LossWeights())(out, batch, _joints(out))
    total.backward()
    assert out["phi"].grad is None or out["phi"].grad.abs().max() == 0
    assert out["object_mask"].grad.abs().max() == 0
    assert out["heatmaps"].grad[:, 21].abs().max() == 0
    assert out["zmaps"].grad[:, 21].abs().max() == 0
    assert out["heatmaps"].grad[:, :21].abs().max() > 0
    assert out["beta"].grad.abs().max() > 0
    if stage == 2:
        assert terms["phi"].item() == 0.0


@pytest.mark.parametrize("stage", [1, 2])
def test_object_only_batch_leaves_the_hand_untouched(synth, gen, stage):
    batch = _stack(synth["object"])
    out = _prediction(batch, exact=False, gen=gen)
    total, terms = StageLoss(stage, LossWeights())(out, batch, _joints(out))
    total.backward()
    for key in ("beta", "theta"):
        assert out[key].grad.abs().max() == 0, key
    for key in ("beta", "theta", "joints", "penetration"):
        assert terms[key].item() == 0.0, key
    assert out["hand_mask"].grad.abs().max() == 0
    assert out["heatmaps"].grad[:, :21].abs().max() == 0
    assert out["heatmaps"].grad[:, 21].abs().max() > 0
    if stage == 2:
        assert out["phi"].grad.abs().max() > 0
        assert terms["projection"].item() > 0


def test_nan_in_absent_fields_never_reaches_the_loss(synth, gen):
    batch = _stack(synth["hand"] + synth["object"] + synth["both"][:2])
    assert any(torch.isnan(v).any() for v in batch.values() if v.is_floating_point())
    out = _prediction(batch, exact=False, gen=gen)
    total, terms = StageLoss(2, LossWeights())(out, batch, _joints(out))
    assert all(torch.isfinite(v) for v in terms.values())
    total.backward()
    assert all(torch.isfinite(v.grad).all() for v in out.values())


def test_batch_without_any_annotation(synth, gen):
    empty = {k: v for k, v in synth["both"][0].items()}
    empty["has"] = np.zeros(len(FLAGS), dtype=bool)
    for key, value in empty.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f" and key != "K":
            empty[key] = np.full_like(value, np.nan)
        elif key.endswith("_mask"):
            empty[key] = np.zeros_like(value)
    batch = _stack([empty, empty])
    out = _prediction(batch, exact=False, gen=gen)
    total, terms = StageLoss(2, LossWeights())(out, batch, _joints(out))
    assert all(v.item() == 0.0 for v in terms.values())
    total.backward()
    assert all(v.grad is None or v.grad.abs().max() == 0 for v in out.values())
