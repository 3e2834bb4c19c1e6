"""ContactPose, GRAB and ObMan parsers on fixtures built in each dataset's real layout.

Each parsed Frame is posed the way the pipeline does it (MANO with the frame's flags, then
``hand_to_camera``: p_cam = R p + t) and compared with the fixture's camera-frame ground truth.
"""

from __future__ import annotations

import json
import pickle
import shutil

import fixture_contactpose
import fixture_grab
import fixture_obman
import numpy as np
import pytest

from hoe_train.data.convert import DatasetRootError, FrameError, get_parser


def pose_frame(frame):
    """(778, 3) vertices and (21, 3) joints [m] of ``frame.hand`` in the camera frame."""
    h = frame.hand
    raw = fixture_grab.default_mano_raw(h.side)
    pose = np.concatenate([h.global_orient, h.hand_pose])[None]
    v, j = fixture_grab.posed(raw, h.side, pose, h.betas[None],
                              None if h.transl is None else h.transl[None], use_pca=h.use_pca,
                              flat_hand_mean=h.flat_hand_mean, v_template=h.v_template,
                              fingertips=frame.fingertips)
    T = np.eye(4) if h.hand_to_camera is None else h.hand_to_camera
    return v[0] @ T[:3, :3].T + T[:3, 3], j[0] @ T[:3, :3].T + T[:3, 3]


def copy_tree(src, tmp_path):
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def test_registry_names():
    for name, cls in (("contactpose", "ContactPose"), ("grab", "GRAB"), ("obman", "ObMan")):
        parser = get_parser(name)
        assert parser.__name__ == cls and parser.name == name


# ---------------------------------------------------------------------------------------------
# ContactPose
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cp(tmp_path_factory):
    root = tmp_path_factory.mktemp("cp") / "contactpose_data"
    root.mkdir()
    return root, fixture_contactpose.build(root)


def test_contactpose_reproduces_ground_truth(cp):
    root, gt = cp
    parser = get_parser("contactpose")(root)
    assert parser.frame_ids() == gt["ids"]
    assert set(parser.skipped) == gt["skipped"] and "ffmpeg" in next(iter(parser.skipped.values()))
    for fid in gt["ids"]:
        g, fr = gt["frames"][fid], parser.load(fid)
        assert fr.hand.side == fid.rsplit("_", 1)[1] and fr.fingertips == "ho3d"
        assert fr.hand.use_pca and not fr.hand.flat_hand_mean and fr.hand.hand_pose.shape == (15,)
        verts, _ = pose_frame(fr)
        np.testing.assert_allclose(verts, g["hand_vertices"], atol=1e-6, rtol=0)
        np.testing.assert_allclose(fr.joints_3d, g["joints_3d"], atol=1e-12, rtol=0)
        np.testing.assert_allclose(fr.object.rotation, g["object_rotation"], atol=1e-12)
        np.testing.assert_allclose(fr.object.translation, g["object_translation"], atol=1e-12)
        np.testing.assert_allclose(fr.object.rest_points, g["object_points"], atol=0)
        np.testing.assert_allclose(fr.K, g["K"], atol=1e-12)
        assert fr.K[0, 0] > 0 and fr.K[1, 1] > 0  # the stored image's turn is in the rotation
        assert fr.image.shape == (g["image_size"][1], g["image_size"][0], 3)
        # markers drawn into the raw Kinect image sit where the parsed camera projects them
        first = fid.endswith("_left") or "mouse" in fid  # the wrist marker is the first hand's
        for name, colour, q in (("object", (255, 0, 0), fr.object.translation),
                                ("wrist", (0, 255, 0), fr.joints_3d[0] if first else None)):
            u, v, _ = g["markers"][name]
            rows, cols = np.nonzero((fr.image == colour).all(-1))
            assert (rows.tolist(), cols.tolist()) == ([v], [u]), name
            if q is not None:
                assert np.abs((fr.K @ q / q[2])[:2] - (u, v)).max() <= 0.5 + 1e-9, name


def test_contactpose_options(cp):
    root, gt = cp
    cls = get_parser("contactpose")
    ids = cls(root, hands=("right",), cameras=("kinect2_middle",)).frame_ids()
    assert ids == [i for i in gt["ids"] if i.endswith("_right") and "middle" in i]
    ids = cls(root, participants=(28,), frame_step=2).frame_ids()
    assert ids and all(i.startswith("full28_use/bowl/") and "/frame000_" in i for i in ids)
    with pytest.raises(ValueError, match="hands"):
        cls(root, hands=("both",))


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


CP_FID = "full28_use/bowl/kinect2_left/frame001_right"


@pytest.mark.parametrize("file, edit, key", [
    ("annotations.json", lambda d: d["frames"][1].pop("oTw"), "frames[1].oTw"),
    ("annotations.json", lambda d: d["frames"][1]["hTo"][1].pop("rotation"),
     "frames[1].hTo[1]"),
    ("annotations.json", lambda d: d["hands"][1]["joints"].pop(), "hands[1].joints"),
    ("annotations.json", lambda d: d["cameras"]["kinect2_left"]["wTc"].update(
        rotation=[0, 0, 0, 0]), "cameras.kinect2_left.wTc"),
    ("annotations.json", lambda d: d["cameras"]["kinect2_left"]["K"].pop("fx"),
     "cameras.kinect2_left.K"),
    ("mano_fits_15.json", lambda d: d[1]["pose"].__setitem__(4, float("nan")), "[1].pose"),
    ("mano_fits_15.json", lambda d: d[1]["betas"].pop(), "[1].betas"),
    ("mano_fits_15.json", lambda d: d[1].update(valid=False), "[1].valid"),
])
def test_contactpose_bad_annotations(cp, tmp_path, file, edit, key):
    root = copy_tree(cp[0], tmp_path)
    path = root / "full28_use" / "bowl" / file
    _edit_json(path, edit)
    with pytest.raises(FrameError) as e:
        get_parser("contactpose")(root).load(CP_FID)
    assert e.value.key == key and e.value.path == str(path) and key in str(e.value)


def test_contactpose_bad_files(cp, tmp_path):
    root = copy_tree(cp[0], tmp_path)
    parser = get_parser("contactpose")(root)
    grasp = root / "full28_use" / "bowl"
    png = grasp / "images_full" / "kinect2_left" / "color" / "frame001.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(FrameError, match="cannot decode") as e:
        parser.load(CP_FID)
    assert e.value.path == str(png)
    png.unlink()
    with pytest.raises(FrameError, match="missing"):
        parser.load(CP_FID)
    (grasp / "bowl.ply").write_bytes(b"ply\nformat ascii 1.0\ngarbage")
    with pytest.raises(FrameError) as e:
        parser.load("full28_use/bowl/kinect2_middle/frame000_left")
    assert e.value.path == str(grasp / "bowl.ply")
    ann = grasp / "annotations.json"
    ann.write_text(ann.read_text()[:-40])
    with pytest.raises(FrameError, match="JSON") as e:
        parser.load("full28_use/bowl/kinect2_middle/frame000_left")
    assert e.value.path == str(ann)
    assert "full28_use/bowl" in parser.frame_ids() or "full28_use/bowl" in parser.skipped
    with pytest.raises(FrameError, match="frame id"):
        parser.load("full28_use/bowl/frame000_left")


def test_contactpose_image_size_comes_from_the_image(cp, tmp_path):
    """ContactPose's K has no width / height (its toolkit hard-codes 960 x 540): the size is
    the image file's; a K that carries one must agree with the image, else the frame names
    the image file."""
    root, gt = cp
    ann = json.loads((root / "full28_use" / "bowl" / "annotations.json").read_text())
    assert all(set(c["K"]) == {"fx", "fy", "cx", "cy"} for c in ann["cameras"].values())
    sized = tmp_path / "sized"
    sized.mkdir()
    gt_sized = fixture_contactpose.build(sized, k_size=True)
    parser = get_parser("contactpose")(sized)
    for fid in (CP_FID, "full28_use/bowl/kinect2_middle/frame000_left"):
        fr = parser.load(fid)
        np.testing.assert_allclose(fr.K, gt_sized["frames"][fid]["K"], atol=1e-12)
        np.testing.assert_allclose(fr.K, gt["frames"][fid]["K"], atol=1e-12)  # same cameras
    grasp = sized / "full28_use" / "bowl"
    _edit_json(grasp / "annotations.json",
               lambda d: d["cameras"]["kinect2_left"]["K"].update(width=960, height=540))
    png = grasp / "images_full" / "kinect2_left" / "color" / "frame001.png"
    with pytest.raises(FrameError, match=r"raw 64 x 48.*960 x 540") as e:
        parser.load(CP_FID)
    assert e.value.path == str(png) and e.value.key == "cameras.kinect2_left.K"
    assert "annotations.json" in str(e.value)
    from PIL import Image  # a kinect2_left image stored landscape: not ContactPose's turn
    with Image.open(png) as im:
        im.transpose(Image.Transpose.TRANSPOSE).save(png)
    with pytest.raises(FrameError, match="stored portrait") as e:
        parser.load(CP_FID)
    assert e.value.path == str(png)


def test_contactpose_wrong_root(tmp_path):
    (tmp_path / "full1_use").mkdir()
    with pytest.raises(DatasetRootError, match="annotations.json"):
        get_parser("contactpose")(tmp_path)


# ---------------------------------------------------------------------------------------------
# GRAB
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grab(tmp_path_factory):
    root = tmp_path_factory.mktemp("grab") / "GRAB"
    root.mkdir()
    return root, fixture_grab.build(root)


def _grab_check(parser, gt, fid, atol=1e-6):
    seq, f = fid.rsplit("/", 1)
    g, f = gt["sequences"][seq], int(f)
    fr = parser.load(fid)
    T = fr.hand.hand_to_camera
    R, t = T[:3, :3], T[:3, 3]
    verts, _ = pose_frame(fr)
    np.testing.assert_allclose(verts, g["hand_vertices_world"][f] @ R.T + t, atol=atol, rtol=0)
    np.testing.assert_allclose(fr.object.rotation, R @ g["object_rotation_world"][f], atol=1e-9)
    np.testing.assert_allclose(fr.object.translation, R @ g["object_translation_world"][f] + t,
                               atol=1e-9)
    return fr, g, f, R, t


def test_grab_rh50_reproduces_ground_truth(grab):
    root, gt = grab
    parser = get_parser("grab")(root)
    assert parser.frame_ids() == gt["ids"] == ["s1/airplane_lift_1/00010",
                                               "s1/airplane_lift_1/00060",
                                               "s1/airplane_lift_1/00090"]
    assert set(parser.skipped) == gt["skipped"]
    reason = parser.skipped["s2/mug_pass_1"]
    assert "right hand" in reason and "GRAB_rh50" in reason
    for fid in gt["ids"]:
        fr, g, f, R, t = _grab_check(parser, gt, fid)
        assert fr.image is None and fr.fingertips == "smplx" and fr.hand.side == "right"
        assert fr.hand.flat_hand_mean and not fr.hand.use_pca and fr.hand.betas.shape == (0,)
        np.testing.assert_array_equal(fr.hand.v_template, g["v_template"])
        np.testing.assert_allclose(fr.K, [[615, 0, 320], [0, 615, 240], [0, 0, 1]])
        np.testing.assert_allclose(R @ -gt["up"], [0, 1, 0], atol=1e-12)  # gravity along +y
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        # the camera looks at the hand-object centre from 0.6 m
        R_wo = g["object_rotation_world"][f]
        centre = 0.5 * (R_wo @ g["object_points"].mean(0) + g["object_translation_world"][f]
                        + g["v_template"].mean(0) + fr.hand.transl)
        np.testing.assert_allclose(R @ centre + t, [0, 0, 0.6], atol=1e-9)
        pts = np.concatenate([g["hand_vertices_world"][f], g["object_points"] @ R_wo.T
                              + g["object_translation_world"][f]]) @ R.T + t
        uv = pts @ fr.K.T
        uv = uv[:, :2] / uv[:, 2:]
        assert (pts[:, 2] > 0.3).all() and (uv >= 0).all() and (uv < (640, 480)).all()


def test_grab_options(grab):
    root, gt = grab
    cls = get_parser("grab")
    p = cls(root, require_contact=False)
    assert p.frame_ids() == [f"{s}/{f:05d}" for s in ("s1/airplane_lift_1", "s2/mug_pass_1")
                             for f in (0, 50, 100)] and not p.skipped
    left = cls(root, side="left")
    assert left.frame_ids() == ["s1/airplane_lift_1/00070", "s2/mug_pass_1/00010",
                                "s2/mug_pass_1/00060", "s2/mug_pass_1/00110"]
    fr = left.load("s2/mug_pass_1/00060")
    assert fr.hand.side == "left" and not left.skipped
    assert cls(root, split="train").frame_ids() == gt["ids"]
    test = cls(root, split="test")
    assert test.frame_ids() == [] and set(test.skipped) == {"s2/mug_pass_1"}
    assert cls(root, frame_step=30).frame_ids() == [f"s1/airplane_lift_1/{f:05d}"
                                                    for f in (10, 40, 90, 120)]
    with pytest.raises(ValueError, match="parallel"):
        cls(root, view_direction=(0, 0, 1))


def _rewrite_npz(path, edit):
    with np.load(path, allow_pickle=True) as z:  # the test's own trusted file
        data = {k: z[k] for k in z.files}
    edit(data)
    np.savez_compressed(path, **data)


def test_grab_pca_fallback(grab, tmp_path):
    root = copy_tree(grab[0], tmp_path)
    _rewrite_npz(root / "grab/s1/airplane_lift_1.npz",
                 lambda d: d["rhand"].item()["params"].pop("fullpose"))
    fr, *_ = _grab_check(get_parser("grab")(root), grab[1], "s1/airplane_lift_1/00060", 1e-6)
    assert fr.hand.use_pca and fr.hand.hand_pose.shape == (24,)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",)


def _set_rhand_params(key, fn):
    return lambda d: d["rhand"].item()["params"].__setitem__(
        key, fn(d["rhand"].item()["params"][key]))


@pytest.mark.parametrize("edit, key, match", [
    (lambda d: d.pop("object"), "object", "missing"),
    (_set_rhand_params("transl", lambda a: a[:, :2]), "rhand.params.transl", "shape"),
    (lambda d: d["rhand"].item().pop("vtemp"), "rhand.vtemp", "missing"),
    (_set_rhand_params("global_orient", lambda a: np.where(np.arange(len(a))[:, None] == 60,
                                                             np.nan, a)),
     "rhand.params.global_orient", "NaN"),
    (lambda d: d.__setitem__("n_frames", np.array(20)), "rhand.params.global_orient",
     r"expected shape \(20, 3\)"),
])
def test_grab_bad_sequence(grab, tmp_path, edit, key, match):
    root = copy_tree(grab[0], tmp_path)
    path = root / "grab/s1/airplane_lift_1.npz"
    _rewrite_npz(path, edit)
    parser = get_parser("grab")(root, require_contact=False)
    with pytest.raises(FrameError, match=match) as e:
        parser.load("s1/airplane_lift_1/00060")
    assert e.value.key == key and e.value.path == str(path)


def test_grab_corrupt_and_unsafe_files(grab, tmp_path):
    root = copy_tree(grab[0], tmp_path)
    parser = get_parser("grab")(root)
    with pytest.raises(FrameError, match="outside the sequence's 130 frames") as e:
        parser.load("s1/airplane_lift_1/00130")
    assert e.value.key == "n_frames"
    mesh = root / "tools/object_meshes/contact_meshes/airplane.ply"
    mesh.unlink()
    with pytest.raises(FrameError, match="missing") as e:
        parser.load("s1/airplane_lift_1/00010")
    assert e.value.path == str(mesh)
    path = root / "grab/s1/airplane_lift_1.npz"
    marker = tmp_path / "pwned"
    _rewrite_npz(path, lambda d: d.__setitem__("rhand", np.array(_Evil(marker), dtype=object)))
    with pytest.raises(FrameError, match=r"refusing to load (__builtin__|builtins)\.exec") as e:
        parser.load("s1/airplane_lift_1/00010")
    assert e.value.key == "rhand" and not marker.exists()
    path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(FrameError, match="npz") as e:
        parser.load("s1/airplane_lift_1/00010")
    assert e.value.path == str(path)
    assert parser.frame_ids() == [] and str(path) in parser.skipped["s1/airplane_lift_1"]


def test_grab_wrong_root(tmp_path):
    (tmp_path / "grab").mkdir()
    with pytest.raises(DatasetRootError, match=r"grab/s\{N\}/\*\.npz"):
        get_parser("grab")(tmp_path)


def test_grab_virtual_camera_elevation():
    from hoe_train.data.convert.grab import virtual_camera

    c = np.array([0.2, -0.1, 0.9])
    T = virtual_camera(c, distance=0.7, elevation_deg=30)
    np.testing.assert_allclose(T[:3, :3] @ c + T[:3, 3], [0, 0, 0.7], atol=1e-12)
    g = T[:3, :3] @ [0, 0, -1.0]  # gravity: down in the image, partly along the axis
    np.testing.assert_allclose(g, [0, np.cos(np.pi / 6), np.sin(np.pi / 6)], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# ObMan
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def obman(tmp_path_factory):
    root = tmp_path_factory.mktemp("obman") / "obman"
    return root, fixture_obman.build(root)


def test_obman_reproduces_ground_truth(obman):
    root, gt = obman
    with pytest.raises(UnicodeDecodeError):  # the fixture really is a latin1 (Python 2) pickle
        pickle.loads((root / "train/meta/00000000.pkl").read_bytes())
    parser = get_parser("obman")(root, shapenet=gt["shapenet"])
    assert parser.frame_ids() == gt["ids"]
    for fid in gt["ids"]:
        g, fr = gt["frames"][fid], parser.load(fid)
        assert fr.hand is None and fr.fingertips == "manopth"
        np.testing.assert_allclose(fr.hand_vertices, g["true_hand_vertices"], atol=1e-6, rtol=0)
        np.testing.assert_allclose(fr.hand_vertices, g["hand_vertices"], atol=1e-12)
        np.testing.assert_allclose(fr.joints_3d, g["joints_3d"], atol=1e-12)
        assert (fr.hand_vertices[:, 2] > 0).all()  # in front of an OpenCV camera
        np.testing.assert_allclose(fr.object.rotation, g["object_rotation"], atol=1e-12)
        np.testing.assert_allclose(fr.object.translation, g["object_translation"], atol=1e-12)
        np.testing.assert_allclose(fr.object.rest_points, g["object_points"], atol=1e-12)
        assert fr.object.object_id == g["object_id"] and fr.object.mesh_path.endswith(".obj")
        np.testing.assert_array_equal(fr.hand_mask, g["hand_mask"])
        np.testing.assert_array_equal(fr.object_mask, g["object_mask"])
        np.testing.assert_allclose(fr.K, [[480, 0, 128], [0, 480, 128], [0, 0, 1]])
        assert np.abs(fr.image.astype(float) - g["image"]).mean() < 3.0


def test_obman_without_shapenet(obman):
    root, gt = obman
    fid = gt["ids"][1]
    fr = get_parser("obman")(root).load(fid)
    assert fr.object is None and fr.object_mask.sum() == gt["frames"][fid]["object_mask"].sum()


def _edit_meta(path, edit):
    meta = pickle.loads(path.read_bytes(), encoding="latin1")  # the test's own trusted file
    edit(meta)
    path.write_bytes(fixture_obman.dump_py2(meta))


@pytest.mark.parametrize("edit, key, match", [
    (lambda m: m.pop("verts_3d"), "verts_3d", "missing"),
    (lambda m: m.__setitem__("coords_3d", m["coords_3d"][:20]), "coords_3d", "shape"),
    (lambda m: m["verts_3d"].__setitem__((5, 1), np.nan), "verts_3d", "NaN"),
    (lambda m: m.__setitem__("side", "left"), "side", "right"),
    (lambda m: m["affine_transform"].__setitem__((0, 0), 2.0), "affine_transform", "rigid"),
    (lambda m: m.__setitem__("sample_id", "../../etc"), "sample_id", "ShapeNet id"),
])
def test_obman_bad_meta(obman, tmp_path, edit, key, match):
    root = copy_tree(obman[0], tmp_path)
    path = root / "train/meta/00000001.pkl"
    _edit_meta(path, edit)
    with pytest.raises(FrameError, match=match) as e:
        get_parser("obman")(root, shapenet=obman[1]["shapenet"]).load("train/00000001")
    assert e.value.key == key and e.value.path == str(path)


def test_obman_corrupt_and_unsafe_files(obman, tmp_path):
    root = copy_tree(obman[0], tmp_path)
    parser = get_parser("obman")(root, shapenet=obman[1]["shapenet"])
    meta = root / "train/meta/00000000.pkl"
    marker = tmp_path / "pwned"
    meta.write_bytes(pickle.dumps({"coords_3d": _Evil(marker)}, protocol=2))
    with pytest.raises(FrameError, match=r"refusing to load (__builtin__|builtins)\.exec") as e:
        parser.load("train/00000000")
    assert e.value.path == str(meta) and not marker.exists()
    meta.write_bytes(fixture_obman.dump_py2({"a": np.zeros(100)})[:60])
    with pytest.raises(FrameError, match="cannot unpickle") as e:
        parser.load("train/00000000")
    assert e.value.path == str(meta)
    jpg = root / "train/rgb/00000001.jpg"
    jpg.write_bytes(b"\xff\xd8\xff not a jpeg")
    with pytest.raises(FrameError, match="cannot decode") as e:
        parser.load("train/00000001")
    assert e.value.path == str(jpg)
    segm = root / "train/segm/00000002.png"
    segm.unlink()
    with pytest.raises(FrameError, match="missing") as e:
        parser.load("train/00000002")
    assert e.value.path == str(segm)
    fid = obman[1]["ids"][1]
    model = obman[1]["shapenet"] / obman[1]["frames"][fid]["object_id"] / "models"
    shutil.move(model, tmp_path / "moved")
    try:
        with pytest.raises(FrameError, match="ShapeNet model is missing"):
            get_parser("obman")(copy_tree(obman[0], tmp_path / "b"),
                                shapenet=obman[1]["shapenet"]).load(fid)
    finally:
        shutil.move(tmp_path / "moved", model)


def test_obman_wrong_root(tmp_path):
    (tmp_path / "train" / "meta").mkdir(parents=True)
    with pytest.raises(DatasetRootError, match="train/rgb/"):
        get_parser("obman")(tmp_path)
    with pytest.raises(ValueError, match="unknown split"):
        get_parser("obman")(tmp_path, split="training")


# ---------------------------------------------------------------------------------------------
# Through the conversion pipeline
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["contactpose", "grab", "obman"])
def test_pipeline_converts_every_frame(name, cp, grab, obman, tmp_path):
    from hoe_train.data.convert.pipeline import convert

    (root, gt), kw = {"contactpose": (cp, {}), "grab": (grab, {}),
                      "obman": (obman, {"shapenet": obman[1]["shapenet"]})}[name]
    mano = {s: fixture_grab.mano_model(fixture_grab.default_mano_raw(s), s)
            for s in ("right", "left")}
    summary = convert(get_parser(name)(root, **kw), mano, tmp_path / "out", workers=1,
                      progress=False)
    assert (summary.converted, summary.n_skipped) == (len(gt["ids"]), 0), summary
