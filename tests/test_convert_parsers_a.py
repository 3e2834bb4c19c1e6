"""FreiHAND, DexYCB and HO3D v3 parsers on synthetic trees in each dataset's real layout.

The fixtures (fixture_freihand / fixture_dexycb / fixture_ho3d) draw a camera-frame truth
(OpenCV axes, metres), write it in the dataset's own files and conventions (FreiHAND's missing
translation, DexYCB's PCA poses and no-hand frames, HO3D's OpenGL axes) and return the truth.
A parser is right when posing its ManoParams with the flags it sets (PCA, flat_hand_mean,
hand_to_camera, align_joint) gives back the fixture's hand within 1e-6 m.
"""

from __future__ import annotations

import json
import os
import pickle

import fixture_dexycb
import fixture_freihand
import fixture_ho3d
import numpy as np
import pytest
from fixture_freihand import mano_model, pose

from hoe_train.data.convert import DatasetRootError, FrameError, get_parser
from hoe_train.mano import ManoLayer


def posed(frame, models: dict):
    """The frame's hand as the pipeline must pose it: (778, 3) vertices, (21, 3) joints [m]."""
    h = frame.hand
    layer = ManoLayer(models[h.side], use_pca=h.use_pca,
                      n_pca=len(h.hand_pose) if h.use_pca else 45,
                      flat_hand_mean=h.flat_hand_mean, fingertips=frame.fingertips)
    v, j, _ = pose(layer, np.concatenate([h.global_orient, h.hand_pose]), h.betas, h.transl)
    if h.hand_to_camera is not None:
        R, t = h.hand_to_camera[:3, :3], h.hand_to_camera[:3, 3]
        v, j = v @ R.T + t, j @ R.T + t
    if h.transl is None:
        d = frame.joints_3d[h.align_joint] - j[h.align_joint]
        v, j = v + d, j + d
    return v, j


def _models(truth):
    return {s: mano_model(raw, s) for s, raw in truth["mano_raw"].items()}


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _corrupt_jpeg(path):
    data = path.read_bytes()
    path.write_bytes(data[:20] + b"\x00" * 64)


# ---------------------------------------------------------------------------------------------
# FreiHAND
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def freihand(tmp_path_factory):
    root = tmp_path_factory.mktemp("freihand")
    return root, fixture_freihand.build(root, n_frames=3, seed=1)


def test_freihand_recovers_camera_frame_hand(freihand):
    root, truth = freihand
    parser = get_parser("freihand")(root)
    models = _models(truth)
    assert parser.frame_ids() == sorted(truth["train"]) and len(parser.frame_ids()) == 12
    for fid, gt in truth["train"].items():
        frame = parser.load(fid)
        assert frame.hand.transl is None and frame.hand.align_joint == 9
        assert not frame.hand.flat_hand_mean and not frame.hand.use_pca
        assert frame.fingertips == "freihand" and frame.object is None
        assert frame.image.shape == (224, 224, 3) and frame.image.dtype == np.uint8
        np.testing.assert_allclose(frame.K, gt["K"], atol=1e-12)
        np.testing.assert_allclose(frame.joints_3d, gt["joints"], atol=1e-12)
        v, j = posed(frame, models)
        np.testing.assert_allclose(v, gt["vertices"], atol=1e-6)
        np.testing.assert_allclose(j, gt["joints"], atol=1e-6)
        assert _iou(frame.hand_mask, gt["mask"]) > 0.97


def test_freihand_versions_and_evaluation(freihand):
    root, truth = freihand
    cls = get_parser("freihand")
    assert cls(root, versions=("hom", "auto")).frame_ids() == [
        f"{i:08d}" for i in (3, 4, 5, 9, 10, 11)]
    with pytest.raises(ValueError, match="versions"):
        cls(root, versions=("green",))
    ev = cls(root, split="evaluation")
    assert ev.frame_ids() == sorted(truth["evaluation"])
    for fid, gt in truth["evaluation"].items():
        frame = ev.load(fid)
        assert frame.hand_mask is None
        np.testing.assert_allclose(posed(frame, _models(truth))[0], gt["vertices"], atol=1e-6)
    with pytest.raises(FrameError, match="below 00000002"):
        ev.load("00000002")


def test_freihand_wrong_root(tmp_path):
    with pytest.raises(DatasetRootError, match="no training_K.json"):
        get_parser("freihand")(tmp_path)
    fixture_freihand.build(tmp_path, n_frames=1)
    os.rename(tmp_path / "training" / "rgb", tmp_path / "training" / "images")
    with pytest.raises(DatasetRootError, match="training/rgb/"):
        get_parser("freihand")(tmp_path)


@pytest.mark.parametrize("case", ["short_mano", "nan_xyz", "missing_entry", "bad_jpeg",
                                  "no_mask"])
def test_freihand_bad_input(tmp_path, case):
    fixture_freihand.build(tmp_path, n_frames=2, n_eval=1)
    fid, file, key = "00000005", "training_mano.json", "[1]"  # image 5 shows annotation 1
    if case in ("short_mano", "nan_xyz", "missing_entry"):
        name = {"short_mano": "mano", "nan_xyz": "xyz", "missing_entry": "K"}[case]
        path = tmp_path / f"training_{name}.json"
        data = json.loads(path.read_text())
        if case == "short_mano":
            data[1][0] = data[1][0][:60]
        elif case == "nan_xyz":
            data[1][4][2] = float("nan")
        else:
            data.append(data[0])  # K decides N = 3: annotation 2 exists nowhere else
            fid, key = "00000002", "[2]"
        path.write_text(json.dumps(data))
        file = path.name if case != "missing_entry" else "training_xyz.json"
    elif case == "bad_jpeg":
        _corrupt_jpeg(tmp_path / "training" / "rgb" / f"{fid}.jpg")
        file, key = f"{fid}.jpg", None
    else:
        os.remove(tmp_path / "training" / "mask" / "00000001.jpg")
        file, key = "00000001.jpg", None
    with pytest.raises(FrameError) as err:
        get_parser("freihand")(tmp_path).load(fid)
    assert file in str(err.value) and err.value.frame_id == fid
    assert err.value.key == key
    msg = {"short_mano": "shape (1, 61)", "nan_xyz": "NaN", "missing_entry": "missing",
           "bad_jpeg": "cannot decode", "no_mask": "missing"}[case]
    assert msg in str(err.value)


# ---------------------------------------------------------------------------------------------
# DexYCB
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dexycb(tmp_path_factory):
    root = tmp_path_factory.mktemp("dexycb")
    return root, fixture_dexycb.build(root, n_frames=3, seed=2)


def test_dexycb_frames(dexycb):
    root, truth = dexycb
    parser = get_parser("dexycb")(root)
    assert parser.split == "all"
    assert parser.frame_ids() == list(truth["frames"]) and len(truth["frames"]) == 12
    models = _models(truth)
    assert len(truth["no_hand"]) == 2 and len(truth["left"]) == 6
    for fid, gt in truth["frames"].items():
        frame = parser.load(fid)
        np.testing.assert_allclose(frame.K, gt["K"], atol=1e-12)
        assert frame.image.shape == (480, 640, 3) and frame.fingertips == "dexycb"
        obj = frame.object
        assert obj.object_id == gt["object_id"] and os.path.isfile(obj.mesh_path)
        np.testing.assert_allclose(obj.rotation, gt["rotation"], atol=1e-12)
        np.testing.assert_allclose(obj.translation, gt["translation"], atol=1e-12)
        # trimesh splits vertices along texture seams: the same points, some repeated
        np.testing.assert_allclose(np.unique(obj.rest_points, axis=0),
                                   np.unique(gt["rest_points"], axis=0), atol=1e-9)
        np.testing.assert_array_equal(frame.object_mask, gt["object_mask"])
        np.testing.assert_array_equal(frame.hand_mask, gt["hand_mask"])
        if fid in truth["no_hand"]:
            assert frame.hand is None and frame.joints_3d is None
            assert not frame.hand_mask.any()
            continue
        h = frame.hand
        assert h.side == gt["side"] == ("left" if fid in truth["left"] else "right")
        assert h.use_pca and h.hand_pose.shape == (45,) and not h.flat_hand_mean
        np.testing.assert_allclose(h.betas, truth["betas"], atol=1e-12)
        v, j = posed(frame, models)
        np.testing.assert_allclose(v, gt["vertices"], atol=1e-6)
        np.testing.assert_allclose(frame.joints_3d, gt["joints"], atol=1e-6)
        np.testing.assert_allclose(j, gt["joints"], atol=1e-6)


def test_dexycb_frame_step_and_pickling(dexycb):
    root, truth = dexycb
    parser = get_parser("dexycb")(root, frame_step=2)
    ids = parser.frame_ids()
    assert ids == [f for f in truth["frames"] if int(f[-6:]) % 2 == 0] and len(ids) == 8
    parser.load(ids[0])  # fills the caches, which a worker does not receive
    clone = pickle.loads(pickle.dumps(parser))
    assert clone._cache == {} and clone.load(ids[1]).frame_id == ids[1]
    with pytest.raises(ValueError, match="frame_step"):
        get_parser("dexycb")(root, frame_step=0)
    with pytest.raises(ValueError, match="unknown split"):
        get_parser("dexycb")(root, split="s0_train")


def test_dexycb_wrong_root(tmp_path):
    with pytest.raises(DatasetRootError, match="calibration/intrinsics/"):
        get_parser("dexycb")(tmp_path)
    (tmp_path / "calibration" / "intrinsics").mkdir(parents=True)
    (tmp_path / "models").mkdir()
    with pytest.raises(DatasetRootError, match="meta.yml"):
        get_parser("dexycb")(tmp_path)


@pytest.mark.parametrize("case", ["no_pose_m", "pose_y_shape", "nan_pose_m", "seg_dtype",
                                  "truncated_npz", "bad_jpeg", "bad_meta", "no_betas"])
def test_dexycb_bad_input(tmp_path, case):
    truth = fixture_dexycb.build(tmp_path, n_frames=1, seed=3)
    fid = next(iter(truth["frames"]))
    subject, seq, serial, t = fid.split("/")
    cam = tmp_path / subject / seq / serial
    lab = cam / f"labels_{t}.npz"
    z = dict(np.load(lab))
    file, key, msg = lab.name, None, None
    if case == "no_pose_m":
        del z["pose_m"]
        key, msg = "pose_m", "missing"
    elif case == "pose_y_shape":
        z["pose_y"] = z["pose_y"][:2]
        key, msg = "pose_y", "shape (3, 3, 4)"
    elif case == "nan_pose_m":
        z["pose_m"][0, 7] = np.nan
        key, msg = "pose_m", "NaN"
    elif case == "seg_dtype":
        z["seg"] = z["seg"].astype(np.int32)
        key, msg = "seg", "uint8"
    np.savez_compressed(lab, **z)
    if case == "truncated_npz":
        lab.write_bytes(lab.read_bytes()[:100])
        msg = "cannot read the npz"
    elif case == "bad_jpeg":
        _corrupt_jpeg(cam / f"color_{t}.jpg")
        file, msg = f"color_{t}.jpg", "cannot decode"
    elif case == "bad_meta":
        (cam.parent / "meta.yml").write_text("serials: [836212060125\nnum_frames: : 3\n")
        file, msg = "meta.yml", "YAML"
    elif case == "no_betas":
        (tmp_path / "calibration" / f"mano_{subject}" / "mano.yml").write_text("pose: []\n")
        file, key, msg = "mano.yml", "betas", "missing"
    with pytest.raises(FrameError) as err:
        get_parser("dexycb")(tmp_path).load(fid)
    assert file in str(err.value) and msg in str(err.value) and err.value.key == key


# ---------------------------------------------------------------------------------------------
# HO3D v3
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ho3d(tmp_path_factory):
    root = tmp_path_factory.mktemp("ho3d")
    return root, fixture_ho3d.build(root / "HO3D_v3", n_frames=3, seed=4,
                                    models=root / "YCB_Video_Models")


def test_ho3d_opengl_to_opencv(ho3d):
    root, truth = ho3d
    parser = get_parser("ho3d")(root / "HO3D_v3")
    models = _models(truth)
    assert parser.frame_ids() == list(truth["train"])
    for fid, gt in truth["train"].items():
        assert (gt["meta"]["handJoints3D"][:, 2] < 0).all() and (gt["joints"][:, 2] > 0).all()
        frame = parser.load(fid)
        h = frame.hand
        assert h.side == "right" and h.flat_hand_mean and not h.use_pca
        np.testing.assert_array_equal(h.hand_to_camera, np.diag([1.0, -1.0, -1.0, 1.0]))
        v, j = posed(frame, models)
        np.testing.assert_allclose(v, gt["vertices"], atol=1e-6)
        np.testing.assert_allclose(j, gt["joints"], atol=1e-6)
        np.testing.assert_allclose(frame.joints_3d, gt["joints"], atol=1e-9)
        np.testing.assert_allclose(frame.object.rotation, gt["rotation"], atol=1e-9)
        np.testing.assert_allclose(frame.object.translation, gt["translation"], atol=1e-12)
        np.testing.assert_allclose(frame.object.rest_points, gt["rest_points"], atol=1e-12)
        assert frame.object.mesh_path == "" and frame.object.object_id == "006_mustard_bottle"
        np.testing.assert_array_equal(frame.hand_mask, gt["hand_mask"])
        np.testing.assert_array_equal(frame.object_mask, gt["object_mask"])
        np.testing.assert_allclose(frame.K, gt["K"], atol=1e-12)


def test_ho3d_evaluation_models_and_listing(ho3d, tmp_path):
    root, truth = ho3d
    cls = get_parser("ho3d")
    ev = cls(root / "HO3D_v3", split="evaluation", models=root / "YCB_Video_Models")
    for fid, gt in truth["evaluation"].items():
        frame = ev.load(fid)
        assert frame.hand is None and frame.joints_3d is None and frame.hand_mask is None
        assert frame.object.mesh_path.endswith("models/006_mustard_bottle/textured_simple.obj")
        assert os.path.isfile(frame.object.mesh_path)
        np.testing.assert_allclose(frame.object.translation, gt["translation"], atol=1e-12)
    # without train.txt the parser lists SEQ/meta/*.pkl itself, in the same order
    fixture_ho3d.build(tmp_path, n_frames=3, seed=4)
    os.remove(tmp_path / "train.txt")
    assert cls(tmp_path).frame_ids() == list(truth["train"])
    with pytest.raises(DatasetRootError, match="no folder train/"):
        cls(tmp_path / "train")
    with pytest.raises(DatasetRootError, match="does not exist"):
        cls(tmp_path, models=tmp_path / "nowhere")


def test_ho3d_pickle_variants_and_half_res_seg(tmp_path):
    truth = fixture_ho3d.build(tmp_path, n_frames=1, n_eval=0, seed=5)
    fid, gt = next(iter(truth["train"].items()))
    path = tmp_path / "train" / f"{fid.split('/')[0]}" / "meta" / f"{fid.split('/')[1]}.pkl"
    parser = get_parser("ho3d")(tmp_path)
    ref = parser.load(fid)
    for protocol in (2, 3, 5):
        fixture_ho3d.write_meta(path, gt["meta"], protocol)
        data = path.read_bytes()
        if protocol == 2:  # as numpy 1.x wrote it
            data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
            assert b"numpy.core.multiarray" in data
        path.write_bytes(data)
        np.testing.assert_array_equal(parser.load(fid).hand.hand_pose, ref.hand.hand_pose)
    seg = tmp_path / "train" / fid.split("/")[0] / "seg" / f"{fid.split('/')[1]}.png"
    from PIL import Image
    with Image.open(seg) as im:
        im.resize((320, 240), Image.Resampling.NEAREST).save(seg)
    frame = parser.load(fid)
    assert frame.hand_mask.shape == (480, 640) and _iou(frame.hand_mask, gt["hand_mask"]) > 0.6


def test_ho3d_reads_segr_masks_as_the_toolkit(tmp_path):
    """segr/%04d.png (the toolkit's read_seg), here at half resolution, is upsampled as its
    vis script does (cv2 INTER_NEAREST: each pixel 2 x 2) and preferred over seg/; a frame
    with neither has no masks."""
    from PIL import Image

    from hoe_train.data.convert.ho3d import resize_nearest

    truth = fixture_ho3d.build(tmp_path / "r", n_frames=2, n_eval=0, seed=7, seg="segr")
    seq = tmp_path / "r" / "train" / fixture_ho3d.TRAIN_SEQ
    assert not (seq / "seg").exists() and (seq / "segr").is_dir()
    parser = get_parser("ho3d")(tmp_path / "r")
    for fid, gt in truth["train"].items():
        frame = parser.load(fid)
        assert gt["hand_mask"].any() and gt["object_mask"].any()
        np.testing.assert_array_equal(frame.hand_mask, gt["hand_mask"])
        np.testing.assert_array_equal(frame.object_mask, gt["object_mask"])
    fid = next(iter(truth["train"]))
    (seq / "seg").mkdir()  # an older seg/ beside segr/: segr/ wins
    Image.fromarray(np.full((480, 640, 3), 255, np.uint8)).save(seq / "seg" / "0000.png")
    np.testing.assert_array_equal(parser.load(fid).hand_mask, truth["train"][fid]["hand_mask"])
    (seq / "segr" / "0000.png").unlink()
    assert parser.load(fid).hand_mask.all()
    bare = fixture_ho3d.build(tmp_path / "bare", n_frames=2, n_eval=0, seed=7, seg=None)
    frame = get_parser("ho3d")(tmp_path / "bare").load(next(iter(bare["train"])))
    assert frame.hand_mask is None and frame.object_mask is None
    from hoe_train.data.convert.pipeline import convert  # ... and the summary says so

    summary = convert(get_parser("ho3d")(tmp_path / "bare"), _models(bare), tmp_path / "out",
                      workers=1, progress=False)
    assert summary.converted == 2
    assert summary.without == {"hand_mask": 2, "object_mask": 2}
    assert "2 of the 2 converted frames have no hand_mask" in str(summary)
    # OpenCV's nearest rule at a non-integer ratio: output x <- floor(x * w / W)
    a = np.arange(5)[None, :].repeat(3, 0)
    np.testing.assert_array_equal(resize_nearest(a, (3, 8))[0], [0, 0, 1, 1, 2, 3, 3, 4])


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("case", ["truncated", "evil", "no_beta", "pose_shape", "nan_trans",
                                  "unannotated", "not_dict", "no_rgb"])
def test_ho3d_bad_meta(tmp_path, case):
    truth = fixture_ho3d.build(tmp_path, n_frames=1, n_eval=0, seed=6)
    fid, gt = next(iter(truth["train"].items()))
    seq, num = fid.split("/")
    path = tmp_path / "train" / seq / "meta" / f"{num}.pkl"
    meta = dict(gt["meta"])
    file, key, msg = path.name, None, None
    marker = tmp_path / "pwned"
    if case == "truncated":
        path.write_bytes(path.read_bytes()[:150])
        msg = "cannot unpickle"
    elif case == "evil":
        meta["objName"] = _Evil(marker)
        msg = "refusing to load"
    elif case == "no_beta":
        del meta["handBeta"]
        key, msg = "handBeta", "missing"
    elif case == "pose_shape":
        meta["handPose"] = meta["handPose"][:47]
        key, msg = "handPose", "shape (48,)"
    elif case == "nan_trans":
        meta["handTrans"] = np.array([0.0, np.nan, -0.5])
        key, msg = "handTrans", "NaN"
    elif case == "unannotated":
        meta["objRot"] = None
        key, msg = "objRot", "not annotated"
    elif case == "not_dict":
        meta = [meta]
        msg = "dict"
    else:
        os.remove(tmp_path / "train" / seq / "rgb" / f"{num}.jpg")
        file, msg = f"{num}.jpg", "missing"
    if case not in ("truncated", "no_rgb"):
        fixture_ho3d.write_meta(path, meta)
    with pytest.raises(FrameError) as err:
        get_parser("ho3d")(tmp_path).load(fid)
    assert file in str(err.value) and msg in str(err.value) and err.value.key == key
    assert not marker.exists()
