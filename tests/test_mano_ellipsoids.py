"""MANO meshes to ellipsoids (paper Sec. 3.1, "Mesh conversion") on the fake MANO model.

The fake model (hoe_train.mano.fake) is built from the ellipsoid hand template, so the
conversion has a known answer: at rest the 16 fitted ellipsoids are the template's, and posed by
ManoLayer the state recovered through state_from_ellipsoids reproduces the fitted ellipsoids.
"""

import math
import pickle
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import torch
import trimesh
from scipy.spatial.transform import Rotation

from hoe_train.data.schema import FIELDS, FLAGS, check_sample, empty_sample
from hoe_train.geometry import axis_angle_to_matrix, ellipsoid_matrix, rotation_angle
from hoe_train.geometry.obb_batched import box_agreement
from hoe_train.hand import HandModel
from hoe_train.mano import ManoLayer, detect_side, load_mano
from hoe_train.mano.fake import TEMPLATE_TO_MANO, fake_mano_raw, reproportioned_mano_raw
from hoe_train.mano.to_ellipsoids import (
    fit_hand_ellipsoids,
    mano_to_state,
    object_ellipsoid,
    segment_labels,
)

F64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Many small tensor operations: a second intra-op thread mostly waits on a shared 2-core box.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def write_fake_mano(path, seed=0, side="right", raw=None, **kw):
    """The fake model (or ``raw``) as a MANO-style pickle at ``path``; returns the path."""
    with open(path, "wb") as f:
        pickle.dump(fake_mano_raw(seed, side, **kw) if raw is None else raw, f, protocol=2)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("mano")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "not a known MANO file": it is not
        return {side: load_mano(write_fake_mano(root / f"MANO_{side.upper()}.pkl", side=side))
                for side in ("right", "left")}


@pytest.fixture(scope="module")
def reproportioned(tmp_path_factory):
    """The fake hand re-proportioned (fake.reproportioned_mano_raw), right and left."""
    root = tmp_path_factory.mktemp("mano_reproportioned")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {side: load_mano(write_fake_mano(
            root / f"MANO_{side.upper()}.pkl", raw=reproportioned_mano_raw(fake_mano_raw(
                0, side)))) for side in ("right", "left")}


def _pose(layer, batch, seed, spread=0.25):
    """Random poses: a random global rotation and joint rotations of about ``spread`` rad on top
    of the mean pose; the hand 0.5 m in front of the camera."""
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(batch, 48, generator=g, dtype=F64) * spread
    rot = torch.tensor(Rotation.random(batch, random_state=seed).as_rotvec())
    pose[:, :3] = rot
    out = layer(pose, torch.zeros(batch, 10, dtype=F64),
                torch.tensor([0.0, 0.0, 0.5], dtype=F64).expand(batch, 3))
    return out.vertices, axis_angle_to_matrix(rot)


def test_fake_mano_has_the_official_layout(models):
    raw = fake_mano_raw(3)
    shapes = {"v_template": (778, 3), "f": (1538, 3), "weights": (778, 16),
              "kintree_table": (2, 16), "J": (16, 3), "shapedirs": (778, 3, 10),
              "posedirs": (778, 3, 135), "hands_components": (45, 45), "hands_mean": (45,)}
    for key, shape in shapes.items():
        assert raw[key].shape == shape, key
    assert sp.isspmatrix_csc(raw["J_regressor"]) and raw["J_regressor"].shape == (16, 778)
    assert raw["bs_style"] == "lbs" and raw["bs_type"] == "lrotmin"
    assert raw["f"].dtype == np.uint32 and raw["f"].max() < 778
    np.testing.assert_allclose(raw["J"], raw["J_regressor"] @ raw["v_template"])
    np.testing.assert_allclose(raw["weights"].sum(1), 1.0)
    jreg = raw["J_regressor"].toarray()
    assert (jreg >= 0).all() and np.allclose(jreg.sum(1), 1.0)
    counts = np.bincount(raw["weights"].argmax(1), minlength=16)
    assert counts[0] == 200 and counts[1:].min() >= 25 and counts.sum() == 778
    mesh = trimesh.Trimesh(raw["v_template"], raw["f"], process=False)
    assert mesh.area_faces.min() > 0 and mesh.volume > 0  # real triangles, facing out
    for side, model in models.items():
        assert model.side == side == detect_side(model.v_template, model.J_regressor)
    np.testing.assert_allclose(models["left"].v_template,
                               models["right"].v_template * [-1.0, 1.0, 1.0])


def test_rest_pose_gives_the_template_back(models):
    model = models["right"]
    labels = segment_labels(model.weights)
    c, r, rot = fit_hand_ellipsoids(torch.tensor(model.v_template)[None], labels)
    tmpl = HandModel()
    beta, theta, _ = tmpl.zeros(1)
    s = tmpl(beta.double(), theta.double()).hand
    m = torch.tensor(TEMPLATE_TO_MANO)
    rel, ang = box_agreement(r[0], rot[0], s.radii[0], m @ s.rotations[0])
    assert rel.max() < 0.02 and math.degrees(ang.max()) < 20  # near-round sections: roll
    assert math.degrees(ang[0]) < 1  # the palm
    centres = s.centres[0] @ m.T
    offset = c[0, 0] - centres[0]
    assert (c[0] - centres - offset).norm(dim=-1).max() < 5e-4


def test_batched_fit_matches_trimesh_on_posed_segments(models):
    model = models["right"]
    labels = segment_labels(model.weights)
    verts, _ = _pose(ManoLayer(model), 5, seed=1, spread=0.3)
    c, r, rot = fit_hand_ellipsoids(verts.float(), labels, reference=model.v_template)
    assert c.shape == r.shape == (5, 16, 3) and rot.shape == (5, 16, 3, 3)
    ratios = []
    for b in range(5):
        for k in range(16):
            pts = verts[b, labels == k].numpy()
            _, extents = trimesh.bounds.oriented_bounds(pts, angle_digits=6)
            ratios.append(float(r[b, k].double().prod()) * 8 / np.prod(extents))
            local = (torch.tensor(pts) - c[b, k].double()) @ rot[b, k].double()
            assert (local.abs() <= r[b, k].double() * (1 + 1e-4) + 1e-7).all()
    ratios = np.array(ratios)
    assert ratios.max() < 1.02 and (ratios < 1.001).mean() >= 0.8
    # A global search in every frame (no warm starts) is at least as good here.
    _, r0, _ = fit_hand_ellipsoids(verts[:2], labels, warm_starts=0)
    global_ratio = r0.prod(-1).flatten().numpy() / (r[:2].double().prod(-1).flatten().numpy()
                                                    / ratios[:32])
    assert global_ratio.max() < 1.01
    # The one-by-one trimesh path agrees.
    c2, r2, rot2 = fit_hand_ellipsoids(verts[:1], labels, method="trimesh")
    vol = r[:1].double().prod(-1)
    assert (vol <= r2.prod(-1) * 1.02).all() and (vol >= r2.prod(-1) * 0.9).all()


@pytest.mark.parametrize("side", ["right", "left"])
def test_state_reproduces_the_posed_hand(models, side):
    model = models[side]
    labels = segment_labels(model.weights)
    verts, glob = _pose(ManoLayer(model), 8, seed=2)
    gt, fit = mano_to_state(verts, labels, side=side, reference=model.v_template,
                            return_fit=True)
    for key in ("beta", "theta", "phi", "palm_centre", "centres", "radii", "rotations"):
        assert gt[key].shape == (8, *FIELDS[key][1]) and gt[key].dtype == np.float32, key
    # The model posed by (beta*, theta*) puts every link within a few mm of its fitted box.
    err = np.linalg.norm(gt["centres"][:, 1:] - fit["centres"][:, 1:].numpy(), axis=-1)
    assert np.median(err) < 3e-3 and err.max() < 1.2e-2
    torch.testing.assert_close(fit["centre_error"].float(), torch.tensor(err), atol=1e-5,
                               rtol=0, check_dtype=False)
    assert np.abs(gt["beta"]).max() < 0.3
    # theta_0 is the palm's orientation: the global rotation after the template-to-MANO axes
    # (a left hand is mirrored first, which turns its global rotation into S R S).
    s = torch.diag(torch.tensor([-1.0, 1.0, 1.0] if side == "left" else [1.0, 1.0, 1.0],
                                dtype=F64))
    palm = axis_angle_to_matrix(torch.tensor(gt["theta"][:, 0], dtype=F64))
    expected = s @ glob @ s @ torch.tensor(TEMPLATE_TO_MANO)
    assert math.degrees(rotation_angle(palm, expected).max()) < 5
    assert np.isnan(gt["phi"]).all() and np.isnan(gt["centres"][:, 0]).all()


def _posed_box(seed):
    """A box mesh off its frame's origin, and a pose: (vertices (8, 3), R (B, 3, 3), t (B, 3))."""
    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(extents=(0.06, 0.03, 0.1))
    box.apply_translation((0.01, -0.005, 0.02))
    rot = Rotation.random(3, random_state=seed).as_matrix()
    t = rng.normal(size=(3, 3)) * 0.05 + (0.0, 0.0, 0.5)
    return np.asarray(box.vertices), rot, t


def test_object_ellipsoid_from_the_rest_box():
    verts, rot, t = _posed_box(0)
    c, r, R = object_ellipsoid(verts, rot, t)
    np.testing.assert_allclose(r.numpy(), (0.03, 0.015, 0.05))
    np.testing.assert_allclose(R.numpy(), rot)
    np.testing.assert_allclose(c.numpy(), rot @ (0.01, -0.005, 0.02) + t, atol=1e-12)
    # the posed mesh lies in the posed box, touching every face
    posed = np.einsum("bij,vj->bvi", rot, verts) + t[:, None]
    local = np.einsum("bvi,bij->bvj", posed - c.numpy()[:, None], rot)
    np.testing.assert_allclose(np.abs(local).max(1), np.broadcast_to(r.numpy(), (3, 3)))
    # one pose without a batch axis; the 8 corners give the same box
    c1, r1, _ = object_ellipsoid(torch.tensor(verts[:8]), torch.tensor(rot[0]), torch.tensor(t[0]))
    np.testing.assert_allclose(c1.numpy(), c[0].numpy())


def test_state_with_object_and_canonical_sample(models):
    model = models["right"]
    labels = segment_labels(model.weights)
    verts, _ = _pose(ManoLayer(model), 3, seed=4)
    box, rot, t = _posed_box(1)
    gt = mano_to_state(verts, labels, (box, rot, t), reference=model.v_template)
    np.testing.assert_allclose(gt["object_rotation"], rot, atol=1e-6)
    np.testing.assert_allclose(gt["object_centre_3d"], t, atol=1e-6)
    oc, o_r, o_rot = object_ellipsoid(box, rot, t)
    # phi* re-poses the object exactly (relative to the posed palm, paper Eq. 2)
    again = HandModel()(*(torch.tensor(gt[k], dtype=F64) for k in ("beta", "theta", "phi")),
                        translation=torch.tensor(gt["palm_centre"], dtype=F64))
    torch.testing.assert_close(again.centres[:, 0], oc, atol=1e-5, rtol=0)
    torch.testing.assert_close(ellipsoid_matrix(again.radii[:, 0], again.rotations[:, 0]),
                               ellipsoid_matrix(o_r.expand(3, 3), o_rot), atol=1e-1, rtol=1e-4)
    sample = empty_sample()
    k = np.array([[600.0, 0, 128], [0, 600, 128], [0, 0, 1]])
    sample.update({key: gt[key][0] for key in gt}, K=k, sample_id="fake-0", source="test",
                  object_centre_2d=(k @ t[0])[:2] / t[0, 2])
    has = np.zeros(len(FLAGS), dtype=bool)
    has[[FLAGS.index("hand_ellipsoids"), FLAGS.index("object_pose")]] = True
    sample["has"] = has
    check_sample(sample)


def test_bad_input_is_refused(models):
    labels = segment_labels(models["right"].weights)
    verts = torch.zeros(2, 778, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"vertices must have shape \(B, 778, 3\), got \(778, 3\)"):
        fit_hand_ellipsoids(verts[0], labels)
    with pytest.raises(ValueError, match=r"labels must have shape \(778,\), got \(777,\)"):
        fit_hand_ellipsoids(verts, labels[:777])
    with pytest.raises(ValueError, match="method must be"):
        fit_hand_ellipsoids(verts, labels, method="fast")
    with pytest.raises(ValueError, match=r"weights must have shape \(778, 16\), got \(778, 15\)"):
        segment_labels(np.ones((778, 15)))
    with pytest.raises(ValueError, match=">= 4 vertices"):
        segment_labels(np.eye(16)[np.zeros(778, dtype=int)])
    with pytest.raises(ValueError, match=r"translation must have shape \(3,\), got \(2,\)"):
        object_ellipsoid(np.eye(4, 3), np.eye(3), np.zeros(2))
    with pytest.raises(ValueError, match="proper rotation"):
        object_ellipsoid(np.eye(8, 3) + 0.1, -np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="side must be"):
        mano_to_state(verts, labels, side="both")
    with pytest.raises(ValueError, match="object must be"):
        mano_to_state(verts, labels, object=np.zeros((8, 3)))
    with pytest.raises(ValueError, match=r"rotation must have shape \(2, 3, 3\), got \(3, 3\)"):
        mano_to_state(verts, labels, object=(np.zeros((8, 3)), np.eye(3), np.zeros((2, 3))))


def test_reproportioned_hand_has_other_proportions(models, reproportioned):
    """Its boxes at rest: fingers 0.85-1.2 times as long, the palm 15 % wider, as made."""
    boxes = {}
    for name, group in (("fake", models), ("reproportioned", reproportioned)):
        model = group["right"]
        boxes[name] = fit_hand_ellipsoids(torch.tensor(model.v_template)[None],
                                          segment_labels(model.weights),
                                          reference=model.v_template)[1][0]
    ratio = boxes["reproportioned"] / boxes["fake"]  # radii ascending: [:, 2] the longest
    assert ratio[0, 1] == pytest.approx(1.15, abs=0.01)  # the palm's width
    for links, factor in ((2, 1.15), (5, 0.85), (8, 1.2), (11, 0.88), (14, 1.12)):
        assert ratio[links, 2] == pytest.approx(factor, abs=0.01)  # a middle segment's length
    raw = reproportioned_mano_raw()
    np.testing.assert_allclose(raw["J"], raw["J_regressor"] @ raw["v_template"])
    mesh = trimesh.Trimesh(raw["v_template"], raw["f"], process=False)
    assert mesh.area_faces.min() > 0 and mesh.volume > 0
    with pytest.raises(ValueError, match="factors must have the keys"):
        reproportioned_mano_raw(factors={"index": 1.1})


@pytest.mark.parametrize("side", ["right", "left"])
def test_label_residual_on_a_reproportioned_hand(reproportioned, side):
    """Issue 20.7's target: the model's link centres from the fitted (beta, theta) within 2 mm
    of the boxes on average and 5 mm at most, at rest and in random poses, on a hand whose
    proportions the template has not (the closed form alone misses by up to a centimetre)."""
    model = reproportioned[side]
    labels = segment_labels(model.weights)
    posed, _ = _pose(ManoLayer(model), 32, seed=5)
    for name, verts in (("rest", torch.tensor(model.v_template)[None]), ("posed", posed)):
        err = {}
        for refine in (False, True):
            gt, fit = mano_to_state(verts, labels, side=side, reference=model.v_template,
                                    return_fit=True, refine=refine)
            err[refine] = fit["centre_error"].numpy()
            # the residual is the stored state's: its centres against the fitted boxes
            np.testing.assert_allclose(err[refine], np.linalg.norm(
                gt["centres"][:, 1:] - fit["centres"][:, 1:].numpy(), axis=-1), atol=1e-6)
        # the closed form misses the target (so that this test can fail)
        assert err[False].mean() > 2e-3 or err[False].max() > 5e-3, name
        assert err[True].mean() <= 2e-3 and err[True].max() <= 5e-3, (name, err[True].max())
        assert (fit["axis_error"].numpy() < 1e-2).all()  # what the fit gives up: < 1 cm
