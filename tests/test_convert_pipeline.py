"""The conversion pipeline and ``hoe-convert`` on a tiny in-test dataset posed with the fake MANO.

``TinyParser`` reads ROOT/tiny.json (one spec per frame: MANO parameters in the camera frame,
the object's pose, which parts exist) and an object mesh ROOT/wedge.obj, and builds each Frame
(noise image, rectangle masks) in the contract's convention. The specs are made here with the
same fake MANO the pipeline gets, so every expected value is computed independently of it.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from hoe_train.data.convert import (
    DatasetParser,
    DatasetRootError,
    Frame,
    ManoParams,
    ObjectPose,
    register,
)
from hoe_train.data.convert.cli import load_mano_models, main
from hoe_train.data.convert.crop import crop_image, crop_mask
from hoe_train.data.convert.pipeline import ConvertError, convert
from hoe_train.data.schema import FLAGS
from hoe_train.data.shards import INDEX, CanonicalDataset, validate_dataset
from hoe_train.mano import ManoLayer, load_mano
from hoe_train.mano.to_ellipsoids import mano_to_state
from hoe_train.render import crop_to_box

try:
    from hoe_train.mano.fake import fake_mano_raw
except ImportError:  # the cruder stand-in
    from test_mano import fake_raw as fake_mano_raw

K_FULL = np.array([[520.0, 0.0, 318.5], [0.0, 515.0, 241.0], [0.0, 0.0, 1.0]])
H, W = 480, 640
M = np.array([-1.0, 1.0, 1.0])


@register
class TinyParser(DatasetParser):
    """The in-test dataset (module docstring). ``_interrupt_at``: a frame id whose load raises
    KeyboardInterrupt (a simulated Ctrl-C; private, so not part of the run's identity);
    ``_die_at``: one whose load ends the process (a worker killed; never with workers=1)."""

    name = "tiny-test"
    layout = "ROOT/tiny.json (a list of frame specs) and the meshes it names"

    def check_root(self) -> None:
        if not (self.root / "tiny.json").is_file():
            raise self.root_error(f"{self.root / 'tiny.json'} not found")
        self._interrupt_at = None

    def _specs(self) -> dict:
        return {f["id"]: f for f in json.loads((self.root / "tiny.json").read_text())}

    def frame_ids(self) -> list[str]:
        return list(self._specs())

    def load(self, frame_id: str) -> Frame:
        if frame_id == self._interrupt_at:
            raise KeyboardInterrupt
        if frame_id == getattr(self, "_die_at", None):
            os._exit(3)
        s = self._specs()[frame_id]
        hand = obj = None
        if s.get("hand"):
            h = s["hand"]
            hand = ManoParams(h["side"], np.array(h["pose"][:3]), np.array(h["pose"][3:]),
                              np.array(h["betas"]), None if h["transl"] is None else
                              np.array(h["transl"]), use_pca=h.get("pca", False),
                              align_joint=h.get("align"), hand_to_camera=None if
                              h.get("h2c") is None else np.array(h["h2c"]))
        if s.get("object"):
            o = s["object"]
            mesh = str(self.root / o["mesh"]) if o["mesh"] else ""
            obj = ObjectPose("wedge", mesh, np.array(o["R"]), np.array(o["t"]),
                             np.array(o["rest"]), mass=o.get("mass", float("nan")))
        image = hm = om = None
        if s["image"]:
            image = np.random.default_rng(s["seed"]).integers(0, 256, (H, W, 3), dtype=np.uint8)
            hm, om = np.zeros((H, W), bool), np.zeros((H, W), bool)
            hm[200:300, 250:400] = True
            om[150:230, 300:380] = True
            if s.get("flip"):
                image, hm, om = (np.ascontiguousarray(a[:, ::-1]) for a in (image, hm, om))
            hm, om = hm if hand else None, om if obj else None
        return Frame(frame_id, image, np.array(s["K"]), hand=hand, object=obj, hand_mask=hm,
                     object_mask=om, joints_3d=None if s.get("joints") is None else
                     np.array(s["joints"]))


# ---------------------------------------------------------------------------------------------
# Building the tiny dataset


def _quiet_load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_mano(path, **kw)


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    for side in ("right", "left"):
        with open(d / f"MANO_{side.upper()}.pkl", "wb") as f:
            pickle.dump(fake_mano_raw(0, side), f, protocol=2)
    return d


@pytest.fixture(scope="module")
def mano(mano_dir):
    # The left shape directions mirrored (the usual fix), so a left hand is exactly the mirror
    # of its right twin.
    return {"right": _quiet_load(mano_dir / "MANO_RIGHT.pkl"),
            "left": _quiet_load(mano_dir / "MANO_LEFT.pkl", fix_left_shapedirs=True)}


def _wedge() -> trimesh.Trimesh:
    """An asymmetric watertight object (a box with one corner cut), origin off its centre."""
    box = trimesh.creation.box((0.05, 0.04, 0.06))
    cut = trimesh.creation.box((0.04, 0.04, 0.04), transform=trimesh.transformations.
                               translation_matrix((0.025, 0.02, 0.03)))
    mesh = box.difference(cut)
    mesh.apply_translation((0.01, -0.004, 0.002))
    return mesh


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def posed(mano, side, pose, betas, transl):
    d = torch.float64
    out = ManoLayer(mano[side])(torch.tensor([pose], dtype=d), torch.tensor([betas], dtype=d),
                                torch.tensor([transl], dtype=d))
    return out.vertices[0].numpy(), out.joints[0].numpy()


def hand_spec(mano, seed: int, side: str = "right"):
    rng = np.random.default_rng(seed)
    pose = np.concatenate((rng.normal(0, 0.3, 3), rng.normal(0, 0.15, 45)))
    betas, transl = rng.normal(0, 0.5, 10), np.array([-0.03, 0.0, 0.42]) + rng.normal(0, 0.02, 3)
    return {"side": side, "pose": pose.tolist(), "betas": betas.tolist(),
            "transl": transl.tolist()}


def object_near(mesh, verts, gap: float, angle: float) -> dict:
    """The object turned by ``angle`` about y with its lowest face ``gap`` [m] below (+y) the
    hand's lowest vertex: every vertex is >= gap from it and that one exactly gap."""
    R = _rot_y(angle)
    v = verts[verts[:, 1].argmax()]
    pts = mesh.vertices @ R.T
    t = np.array([v[0] - pts[:, 0].mean(), v[1] + gap - pts[:, 1].min(), v[2] - pts[:, 2].mean()])
    under = trimesh.proximity.closest_point(mesh, ((v - t) @ R)[None])[1][0]
    assert abs(under - gap) < 1e-9, under  # the vertex is over the face, not an edge
    return {"R": R.tolist(), "t": t.tolist(), "rest": mesh.vertices.tolist(), "mesh": "wedge.obj"}


def write_root(root: Path, specs: list[dict], mesh=None, extra: dict | None = None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (mesh or _wedge()).export(root / "wedge.obj")
    for name, m in (extra or {}).items():
        m.export(root / name)
    for s in specs:
        s.setdefault("K", K_FULL.tolist())
        s.setdefault("image", True)
        s.setdefault("seed", zlib.crc32(s["id"].encode()))
    (root / "tiny.json").write_text(json.dumps(specs))
    return root


def frame_spec(mano, mesh, fid, k, *, side="right", hand=True, obj=True, gap=0.002, **kw):
    """Frame ``fid``: hand ``k`` (hand_spec), the object ``gap`` [m] from it; kw: spec keys."""
    h = hand_spec(mano, k, side)
    v, _ = posed(mano, side, h["pose"], h["betas"], h["transl"])
    spec = {"id": fid, "hand": h if hand else None,
            "object": object_near(mesh, v, gap, 0.3 + k) if obj else None}
    spec.update(kw)
    return spec


@pytest.fixture(scope="module")
def wedge():
    return _wedge()


@pytest.fixture(scope="module")
def basic(mano, wedge, tmp_path_factory):
    """Both, both without image (rendered), hand only, object only, a bad frame: converted."""
    specs = [frame_spec(mano, wedge, "both", 1), frame_spec(mano, wedge, "render", 2,
                                                               image=False),
             frame_spec(mano, wedge, "hand", 3, obj=False),
             frame_spec(mano, wedge, "object", 4, hand=False),
             frame_spec(mano, wedge, "bad", 5)]
    specs[-1]["hand"]["pose"][7] = float("nan")
    root = write_root(tmp_path_factory.mktemp("tiny"), specs, wedge)
    out = root.parent / "out"
    summary = convert(TinyParser(root), mano, out, workers=1, shard_frames=3, progress=False)
    return specs, root, out, summary




def project(p, K):
    uvw = np.asarray(p, np.float64) @ np.asarray(K, np.float64).T
    return uvw[..., :2] / uvw[..., 2:]


def samples(out) -> dict[str, dict]:
    ds = CanonicalDataset(out)
    return {ds[i]["sample_id"]: ds[i] for i in range(len(ds))}


def flags(sample) -> set[str]:
    return {f for f, on in zip(FLAGS, sample["has"], strict=True) if on}


# ---------------------------------------------------------------------------------------------
# Output, flags, geometry


def test_output_validates_and_reports_the_bad_frame(basic):
    _, _, out, summary = basic
    assert validate_dataset(out) == 4
    assert list(samples(out)) == ["both", "render", "hand", "object"]  # frame order kept
    assert summary.converted == 4 and summary.skipped == {"FrameError (hand_pose)": 1}
    (fid, msg), = summary.examples["FrameError (hand_pose)"]
    assert fid == "bad" and "hand_pose" in msg and "NaN" in msg
    assert "bad" in str(summary) and "4 frames converted" in str(summary)
    assert {s["source"] for s in samples(out).values()} == {"tiny-test"}
    # frames converted without a mask are counted, not dropped silently
    assert summary.without == {"hand_mask": 1, "object_mask": 1}
    assert summary.without_examples == {"hand_mask": ["object"], "object_mask": ["hand"]}
    text = str(summary)
    assert "1 of the 4 converted frames have no hand_mask" in text and ": object" in text
    chunks = json.loads((out / INDEX).read_text())["convert"]["chunks"]
    assert chunks["0"]["without"] == {"object_mask": [1, ["hand"]]}  # chunks of 3 frames
    assert chunks["1"]["without"] == {"hand_mask": [1, ["object"]]}


def test_has_flags_follow_the_frame(basic):
    s = samples(basic[2])
    hand = {"hand_3d", "hand_2d", "hand_mask", "hand_ellipsoids"}
    obj = {"object_mask", "object_physics", "object_pose"}
    # every flag but the simulation verdict, which only the synthetic generator simulates
    assert flags(s["both"]) == flags(s["render"]) == set(FLAGS) - {"simulation"}
    assert flags(s["hand"]) == hand
    assert flags(s["object"]) == obj
    assert np.isnan(s["hand"]["object_centre_3d"]).all() and np.isnan(s["hand"]["phi"]).all()
    assert not s["hand"]["object_mask"].any() and s["hand"]["object_mesh"] == ""
    assert np.isnan(s["hand"]["centres"][0]).all() and np.isfinite(s["hand"]["centres"][1:]).all()
    assert np.isnan(s["object"]["joints_3d"]).all() and np.isnan(s["object"]["beta"]).all()
    assert np.isnan(s["object"]["centres"][1:]).all()
    assert np.isfinite(s["object"]["centres"][0]).all()
    assert np.isnan(s["object"]["phi"]).all()  # relative to the palm: none without a hand
    assert np.isfinite(s["both"]["phi"]).all()


def test_ellipsoids_and_joints_reproduce_the_hand(basic, mano):
    specs, _, out, _ = basic
    s = samples(out)
    labels = mano["right"].weights.argmax(1)
    for spec in specs[:3]:
        x, h = s[spec["id"]], spec["hand"]
        verts, joints = posed(mano, "right", h["pose"], h["betas"], h["transl"])
        np.testing.assert_allclose(x["joints_3d"], joints, atol=2e-6)
        np.testing.assert_allclose(x["joints_2d"], project(x["joints_3d"], x["K"]), atol=1e-3)
        assert (x["joints_2d"] > 0).all() and (x["joints_2d"] < 256).all()
        # the crop: the longer side of the hand-object box is 256 / 1.3 px
        pts = [verts] + ([np.array(spec["object"]["rest"]) @ np.array(spec["object"]["R"]).T
                          + spec["object"]["t"]] if spec["object"] else [])
        uv = project(np.concatenate(pts), x["K"])
        assert np.ptp(uv, 0).max() == pytest.approx(256 / 1.3, abs=0.01)
        # The ellipsoid fields are mano_to_state's for these vertices, object first ...
        obj = None if spec["object"] is None else (
            np.array(spec["object"]["rest"]), np.array([spec["object"]["R"]]),
            np.array([spec["object"]["t"]]))
        want = mano_to_state(np.round(verts, 9)[None], labels, obj,  # rounded as the pipeline
                             reference=mano["right"].v_template)
        for k in ("beta", "theta", "phi", "palm_centre", "centres", "radii", "rotations"):
            np.testing.assert_allclose(x[k], want[k][0], atol=1e-5, err_msg=k)
        # ... and they sit on the hand: every link on its segment within the label target of
        # 5 mm (issue 20.7; the model's links are connected, the fitted boxes are not quite,
        # so the least-squares fit shares the difference out, the palm's centre included).
        centroids = np.stack([verts[labels == k].mean(0) for k in range(16)])
        err = np.linalg.norm(x["centres"][1:] - centroids, axis=1)
        assert err.max() < 5e-3, err  # [m]
        np.testing.assert_allclose(x["palm_centre"], x["centres"][1], atol=1e-6)
        assert np.isfinite(x["theta"]).all()


def test_label_residual_is_stored_per_hand_and_summarised(basic, mano):
    """Each hand's label residual (the ellipsoids of its fitted beta*, theta* against the boxes
    of its mesh segments) is in convert/residual-<chunk>.json, per link, in the shard's order;
    the chunk's record and the summary give its distribution."""
    specs, _, out, summary = basic
    s = samples(out)
    labels = mano["right"].weights.argmax(1)
    table = json.loads((out / "convert" / "residual-00000.json").read_text())
    assert table["unit"] == "mm" and table["links"][0] == "palm" and len(table["links"]) == 16
    assert table["sample_ids"] == ["both", "render", "hand"]  # chunk 0's hands, shard order
    assert not (out / "convert" / "residual-00001.json").exists()  # object only, and "bad"
    for row, fid in enumerate(table["sample_ids"]):
        spec = next(x for x in specs if x["id"] == fid)
        h = spec["hand"]
        verts, _ = posed(mano, "right", h["pose"], h["betas"], h["transl"])
        obj = None if spec["object"] is None else (
            np.array(spec["object"]["rest"]), np.array([spec["object"]["R"]]),
            np.array([spec["object"]["t"]]))
        _, fit = mano_to_state(np.round(verts, 9)[None], labels, obj,
                               reference=mano["right"].v_template, return_fit=True)
        # the stored centres (float32: 3e-8 m at 0.5 m) against the boxes, and the table's
        # 1e-4 mm steps
        dist = np.linalg.norm(s[fid]["centres"][1:] - fit["centres"][0, 1:].numpy(), axis=-1)
        np.testing.assert_allclose(table["centre_error"][row], 1e3 * dist, atol=2e-4)
        np.testing.assert_allclose(table["axis_error"][row], 1e3 * fit["axis_error"][0].numpy(),
                                   atol=1e-4)
    centre = np.array(table["centre_error"])
    chunks = json.loads((out / INDEX).read_text())["convert"]["chunks"]
    assert chunks["0"]["residual"] == {"hands": 3, "centre_error_mean_mm": pytest.approx(
        centre.mean(), abs=1e-4), "centre_error_max_mm": pytest.approx(centre.max(), abs=1e-4)}
    assert chunks["1"]["residual"] is None
    r = summary.residual
    assert r["hands"] == 3 and r["missing"] == []
    assert r["centre_max"]["max"] == pytest.approx(centre.max())
    assert r["centre_mean"]["median"] == pytest.approx(np.median(centre.mean(1)))
    assert r["axis_max"]["p95"] == pytest.approx(np.percentile(np.max(table["axis_error"], 1),
                                                               95))
    worst = np.unravel_index(centre.argmax(), centre.shape)
    assert r["worst"] == (table["sample_ids"][worst[0]], table["links"][worst[1]],
                          pytest.approx(centre.max()))
    text = str(summary)
    assert "label residual of 3 hands [mm]" in text and "centre error, worst link" in text
    assert f"{centre.max():.2f}" in text and "residual-*.json" in text


def test_object_fields(basic, wedge):
    specs, root, out, _ = basic
    s = samples(out)
    for spec in (specs[0], specs[3]):
        x, o = s[spec["id"]], spec["object"]
        R, t = np.array(o["R"]), np.array(o["t"])
        assert x["object_id"] == "wedge" and x["object_mesh"] == str(root / "wedge.obj")
        assert x["object_mass"] == pytest.approx(500 * wedge.volume, rel=1e-5)
        assert x["object_friction"] == pytest.approx(0.8)
        assert "object_pose" in flags(x)  # also object-only (phi NaN there)
        np.testing.assert_allclose(x["object_rotation"], R, atol=1e-6)
        np.testing.assert_allclose(x["object_centre_3d"], t, atol=1e-6)
        np.testing.assert_allclose(x["object_centre_2d"], project(t, x["K"]), atol=1e-3)
        lo, hi = wedge.vertices.min(0), wedge.vertices.max(0)
        np.testing.assert_allclose(x["centres"][0], R @ (lo + hi) / 2 + t, atol=1e-5)
        np.testing.assert_allclose(np.sort(x["radii"][0]), np.sort((hi - lo) / 2), atol=1e-5)


def test_mesh_file_at_another_scale_is_scaled_to_the_rest_points(mano, wedge, tmp_path):
    """ObMan-like: the mesh file is the unscaled model, the rest points are in metres."""
    spec = frame_spec(mano, wedge, "scaled", 8, gap=0.004)
    spec["object"]["mesh"] = "unscaled.obj"
    big = wedge.copy()
    big.apply_scale(1 / 0.12)
    root = write_root(tmp_path / "root", [spec], wedge, {"unscaled.obj": big})
    summary = convert(TinyParser(root), mano, tmp_path / "out", workers=1, progress=False,
                      max_distance_mm=5.0)  # 4 mm from the scaled mesh, ~cm from the file's
    assert summary.converted == 1, summary
    x = samples(tmp_path / "out")["scaled"]
    assert x["object_mass"] == pytest.approx(500 * wedge.volume, rel=1e-5)
    mesh = trimesh.load(x["object_mesh"], force="mesh")
    assert Path(x["object_mesh"]).parent == (tmp_path / "out" / "meshes").resolve()
    np.testing.assert_allclose(mesh.bounds, wedge.bounds, atol=1e-7)


def test_frame_without_image_is_rendered(basic):
    x = samples(basic[2])["render"]
    hm, om = x["hand_mask"], x["object_mask"]
    assert hm.sum() > 500 and om.sum() > 500 and not (hm & om).any()
    assert x["image"].std() > 10
    # the drawn hand is the state's: its link centres are on the hand mask or hidden behind
    # the object, and the object's centre on the object mask
    c = np.round(project(x["centres"], x["K"])).astype(int)
    assert (hm | om)[c[1:, 1], c[1:, 0]].all() and hm[c[1:, 1], c[1:, 0]].mean() > 0.5


def test_hand_placement_align_joint_and_hand_to_camera(mano, wedge, tmp_path):
    """FreiHAND-like (no transl: keypoint 9 put on the annotated one) and HO3D-like (parameters
    in another frame, hand_to_camera) hands land where the dataset says."""
    a = frame_spec(mano, wedge, "aligned", 21, obj=False)
    v_a, j_a = posed(mano, "right", a["hand"]["pose"], a["hand"]["betas"], a["hand"]["transl"])
    a["joints"] = (j_a + 1e-4).tolist()  # the dataset's keypoints win over MANO's
    a["hand"].update(transl=None, align=9)
    b = frame_spec(mano, wedge, "opengl", 22)
    C = np.eye(4)  # OpenGL axes, diag(1, -1, -1), turned a little so that R and R^T differ
    C[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Rotation.from_rotvec([0.1, -0.2, 0.4]).as_matrix()
    C[:3, 3] = (0.01, -0.02, 0.03)
    h = b["hand"]
    _, j_b = posed(mano, "right", h["pose"], h["betas"], h["transl"])  # the camera-frame hand
    # the same hand's parameters in the frame x_F = C^-1 x: rotate the global orientation and
    # move transl so that the rest wrist turns about itself (formats.md, HO3D)
    Ci = np.linalg.inv(C)
    m = mano["right"]
    j0 = m.J_regressor[0] @ (m.v_template + m.shapedirs @ np.array(h["betas"]))  # shaped wrist
    rot = Rotation.from_matrix(Ci[:3, :3] @ Rotation.from_rotvec(h["pose"][:3]).as_matrix())
    h.update(pose=[*rot.as_rotvec(), *h["pose"][3:]], h2c=C.tolist(),
             transl=(Ci[:3, :3] @ (np.array(h["transl"]) + j0) + Ci[:3, 3] - j0).tolist())
    root = write_root(tmp_path / "root", [a, b], wedge)
    convert(TinyParser(root), mano, tmp_path / "out", workers=1, progress=False)
    s = samples(tmp_path / "out")
    np.testing.assert_allclose(s["opengl"]["joints_3d"], j_b, atol=1e-6)  # MANO's, moved
    np.testing.assert_allclose(s["aligned"]["joints_3d"], j_a + 1e-4, atol=1e-6)
    # The aligned hand is MANO's moved by 0.1 mm in each axis. (Compared at 1 mm: the batched
    # box fit answers round-off-sized input changes with sub-millimetre ones in the state.)
    want = mano_to_state((v_a + 1e-4)[None], mano["right"].weights.argmax(1),
                         reference=mano["right"].v_template)
    np.testing.assert_allclose(s["aligned"]["centres"], want["centres"][0], atol=1e-3)


# ---------------------------------------------------------------------------------------------
# Left hands


def test_left_hand_equals_its_mirrored_right_twin(mano, wedge, tmp_path):
    left = frame_spec(mano, wedge, "left", 7, side="left", seed=99)
    signs = np.tile([1.0, -1.0, -1.0], 16)
    h = left["hand"]
    twin_hand = {"side": "right", "pose": (np.array(h["pose"]) * signs).tolist(),
                 "betas": h["betas"], "transl": (np.array(h["transl"]) * M).tolist()}
    o = left["object"]
    mirrored = trimesh.Trimesh(wedge.vertices * M, wedge.faces[:, ::-1])
    twin_obj = {"R": (np.array(o["R"]) * np.outer(M, M)).tolist(),
                "t": (np.array(o["t"]) * M).tolist(),
                "rest": (np.array(o["rest"]) * M).tolist(), "mesh": "wedge_m.obj"}
    K = K_FULL.copy()
    K[0, 2] = W - 1 - K[0, 2]
    twin = {"id": "twin", "hand": twin_hand, "object": twin_obj, "seed": 99, "flip": True,
            "K": K.tolist()}
    root = write_root(tmp_path / "root", [left, twin], wedge, {"wedge_m.obj": mirrored})
    convert(TinyParser(root), mano, tmp_path / "out", workers=1, progress=False)
    s = samples(tmp_path / "out")
    a, b = s["left"], s["twin"]
    diff = np.abs(a["image"].astype(int) - b["image"].astype(int))
    assert diff.max() <= 1 and diff.mean() < 0.01
    for k in ("hand_mask", "object_mask", "has"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for k, tol in (("K", 1e-4), ("joints_3d", 1e-6), ("joints_2d", 1e-3), ("beta", 1e-4),
                   ("theta", 1e-4), ("phi", 1e-4), ("palm_centre", 1e-6), ("centres", 1e-6),
                   ("radii", 1e-6), ("rotations", 1e-4), ("object_centre_3d", 1e-6),
                   ("object_rotation", 1e-6), ("object_mass", 1e-6)):
        np.testing.assert_allclose(a[k], b[k], atol=tol, err_msg=k)
    mesh = trimesh.load(a["object_mesh"], force="mesh")  # the mirrored mesh, written once
    assert Path(a["object_mesh"]).parent == (tmp_path / "out" / "meshes").resolve()
    assert mesh.volume == pytest.approx(wedge.volume, rel=1e-6)  # outward faces
    np.testing.assert_allclose(np.sort(mesh.vertices, 0), np.sort(mirrored.vertices, 0),
                               atol=1e-6)


# ---------------------------------------------------------------------------------------------
# The crop


def test_crop_maps_k_projections_onto_k_crop_projections():
    rng = np.random.default_rng(3)
    K = np.array([[600.0, 0.4, 330.2], [0.0, 590.0, 235.7], [0.0, 0.0, 1.0]])
    box = np.array([180.3, 120.9, 341.6, 260.2])
    K_crop, A = (x.numpy() for x in crop_to_box(torch.tensor(K), torch.tensor(box), 256))
    p = rng.uniform((-0.1, -0.1, 0.4), (0.1, 0.1, 0.8), (50, 3))
    np.testing.assert_allclose(project(p, K) @ A[:, :2].T + A[:, 2], project(p, K_crop),
                               atol=1e-9)
    # A smooth blob at a sub-pixel point of the full image lands at that point's crop pixel.
    centre = project(p[:1], K)[0]
    v, u = np.mgrid[:H, :W]
    blob = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * 6.0 ** 2))
    image = np.repeat((250 * blob).round().astype(np.uint8)[..., None], 3, -1)
    crop = crop_image(image, A).astype(np.float64)[..., 0]
    y, x = np.mgrid[:256, :256]
    got = np.array([(crop * x).sum(), (crop * y).sum()]) / crop.sum()
    np.testing.assert_allclose(got, project(p[:1], K_crop)[0], atol=0.05)


def test_crop_at_unit_scale_is_an_exact_window_black_outside():
    rng = np.random.default_rng(4)
    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mask = rng.random((H, W)) > 0.5
    A = np.array([[1.0, 0.0, -500.0], [0.0, 1.0, -100.0]])  # crop pixel (j, i) = (u - 500, ...)
    crop, m = crop_image(image, A), crop_mask(mask, A)
    np.testing.assert_array_equal(crop[:, :140], image[100:356, 500:640])
    np.testing.assert_array_equal(m[:, :140], mask[100:356, 500:640])
    assert not crop[:, 141:].any() and not m[:, 141:].any()  # beyond the image's last column
    with pytest.raises(ValueError, match="uint8"):
        crop_image(image.astype(np.float32), A)
    with pytest.raises(ValueError, match="singular"):
        crop_mask(mask, np.zeros((2, 3)))


# ---------------------------------------------------------------------------------------------
# The 5 mm filter, errors


def test_distance_filter(mano, wedge, tmp_path):
    corners = trimesh.bounds.corners(wedge.bounds)  # a dataset giving only the box's corners
    specs = [frame_spec(mano, wedge, "near", 1, gap=0.002), frame_spec(mano, wedge, "far", 2,
                                                                         gap=0.020),
             frame_spec(mano, wedge, "near_corners", 3, gap=0.003),
             frame_spec(mano, wedge, "far_corners", 4, gap=0.008),
             frame_spec(mano, wedge, "hand_only", 5, obj=False)]
    for s in specs[2:4]:  # the hull of the corners has the wedge's lowest face
        s["object"].update(mesh="", rest=corners.tolist())
    root = write_root(tmp_path / "root", specs, wedge)
    summary = convert(TinyParser(root), mano, tmp_path / "out", workers=1, progress=False,
                      max_distance_mm=5.0)
    assert list(samples(tmp_path / "out")) == ["near", "near_corners", "hand_only"]
    reason = "hand-object distance > 5 mm"
    assert summary.skipped == {reason: 2}
    assert [(i, m.split(": ", 1)[1]) for i, m in summary.examples[reason]] == [
        ("far", "hand-object distance 20.0 mm > 5 mm"),
        ("far_corners", "hand-object distance 8.0 mm > 5 mm")]
    x = samples(tmp_path / "out")["near_corners"]
    assert x["object_mesh"] == "" and "object_physics" not in flags(x)  # no mesh: no volume


def test_bad_frames_are_skipped_by_id_or_stop_the_run(basic, mano, tmp_path):
    specs, root, _, _ = basic
    with pytest.raises(ConvertError, match=r"frame 'bad'.*hand_pose.*NaN"):
        convert(TinyParser(root), mano, tmp_path / "stop", workers=1, progress=False,
                shard_frames=3, on_error="stop")
    index = json.loads((tmp_path / "stop" / INDEX).read_text())
    assert list(index["convert"]["chunks"]) == ["0"]  # the chunk before it is kept
    # a left hand without MANO_LEFT: skipped, naming the file to pass
    root2 = write_root(tmp_path / "left", [frame_spec(mano, _wedge(), "l", 1, side="left")])
    summary = convert(TinyParser(root2), {"right": mano["right"]}, tmp_path / "out2",
                      workers=1, progress=False)
    assert summary.converted == 0 and summary.skipped == {"FrameError (side)": 1}
    assert "MANO_LEFT.pkl" in summary.examples["FrameError (side)"][0][1]
    with pytest.raises(DatasetRootError, match="tiny.json"):
        TinyParser(tmp_path)  # a wrong root fails at once


# ---------------------------------------------------------------------------------------------
# Resume


@pytest.fixture(scope="module")
def five(mano, wedge, tmp_path_factory):
    """Five frames (three chunks of two) and their uninterrupted conversion."""
    specs = [frame_spec(mano, wedge, f"seq/{i:03d}", 10 + i, obj=i != 3) for i in range(5)]
    root = write_root(tmp_path_factory.mktemp("five"), specs, wedge)
    out = root.parent / "full"
    convert(TinyParser(root), mano, out, workers=1, shard_frames=2, progress=False)
    return root, out


def assert_same_dataset(a, b):
    sa, sb = samples(a), samples(b)
    assert list(sa) == list(sb)
    for fid in sa:
        for k, v in sa[fid].items():
            np.testing.assert_array_equal(v, sb[fid][k], err_msg=f"{fid} {k}")


def test_resume_after_interruption_gives_the_same_dataset(five, mano, tmp_path):
    root, full = five
    out = tmp_path / "out"
    parser = TinyParser(root)
    parser._interrupt_at = "seq/003"  # Ctrl-C in the second chunk
    with pytest.raises(KeyboardInterrupt):
        convert(parser, mano, out, workers=1, shard_frames=2, progress=False)
    index = json.loads((out / INDEX).read_text())
    assert list(index["convert"]["chunks"]) == ["0"]
    assert [s["name"] for s in index["shards"]] == ["shard-00000"]
    assert sorted(p.name for p in out.iterdir()) == ["convert", "index.json", "shard-00000"]
    assert [p.name for p in (out / "convert").iterdir()] == ["residual-00000.json"]
    assert validate_dataset(out) == 2  # what is listed is complete
    kept = (out / "shard-00000" / "image.npy").stat()
    (out / "shard-00001").mkdir()  # debris of a commit cut between rename and index
    (out / ".shard-00002.abc.tmp").mkdir()
    summary = convert(TinyParser(root), mano, out, workers=1, shard_frames=2, progress=False,
                      resume=True)
    assert summary.resumed_chunks == 1 and summary.chunks == 3 and summary.converted == 5
    after = (out / "shard-00000" / "image.npy").stat()
    assert (after.st_ino, after.st_mtime_ns) == (kept.st_ino, kept.st_mtime_ns)
    assert not (out / ".shard-00002.abc.tmp").exists()
    assert validate_dataset(out) == 5
    assert_same_dataset(full, out)
    for k in range(3):  # the label residuals too
        name = f"convert/residual-{k:05d}.json"
        assert (out / name).read_text() == (full / name).read_text()
    assert summary.residual["hands"] == 5
    again = convert(TinyParser(root), mano, out, workers=1, shard_frames=2, progress=False,
                    resume=True)  # nothing left to do
    assert again.resumed_chunks == 3 and again.converted == 5


def test_a_dead_worker_ends_the_run_with_an_error(five, mano, tmp_path):
    root, full = five
    out = tmp_path / "out"
    parser = TinyParser(root)
    parser._die_at = "seq/003"  # in the second of three chunks
    with pytest.raises(ConvertError, match="worker process died"):
        convert(parser, mano, out, workers=2, shard_frames=2, progress=False)
    index = json.loads((out / INDEX).read_text())
    assert "1" not in index["convert"]["chunks"]
    assert validate_dataset(out) == sum(c["count"] for c in index["convert"]["chunks"].values())
    summary = convert(TinyParser(root), mano, out, workers=1, shard_frames=2, progress=False,
                      resume=True)
    assert summary.converted == 5
    assert_same_dataset(full, out)


def test_resume_into_another_conversion_is_refused(five, mano, tmp_path):
    root, full = five
    with pytest.raises(ConvertError, match="already holds a dataset"):
        convert(TinyParser(root), mano, full, workers=1, shard_frames=2, progress=False)
    for kw, what in (({"max_distance_mm": 5.0}, "max_distance_mm"),
                     ({"shard_frames": 3}, "shard_frames"), ({"limit": 4}, "frames")):
        args = {"shard_frames": 2, **kw}
        with pytest.raises(ConvertError, match=f"refusing to resume.*{what}"):
            convert(TinyParser(root), mano, full, workers=1, progress=False, resume=True, **args)
    older = tmp_path / "older"  # labels fitted another way (before the least squares)
    shutil.copytree(full, older)
    index = json.loads((older / INDEX).read_text())
    del index["convert"]["identity"]["label_fit"]
    (older / INDEX).write_text(json.dumps(index))
    with pytest.raises(ConvertError, match="refusing to resume.*label_fit: None there"):
        convert(TinyParser(root), mano, older, workers=1, shard_frames=2, resume=True)
    other = tmp_path / "copy"
    other.mkdir()
    for p in root.iterdir():
        (other / p.name).write_bytes(p.read_bytes())
    with pytest.raises(ConvertError, match="parser_options.root"):
        convert(TinyParser(other), mano, full, workers=1, shard_frames=2, resume=True)
    with pytest.raises(ConvertError, match="mano.left"):
        convert(TinyParser(root), {"right": mano["right"]}, full, workers=1, shard_frames=2,
                resume=True)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    with pytest.raises(ConvertError, match="not empty"):
        convert(TinyParser(root), mano, tmp_path / "busy", workers=1)


# ---------------------------------------------------------------------------------------------
# hoe-convert


def test_cli_in_process_with_workers_matches_the_inline_run(five, mano_dir, tmp_path, capsys):
    root, _ = five
    argv = ["tiny-test", "--root", str(root), "--mano", str(mano_dir), "--shard-frames", "2",
            "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "cli"), "--workers", "2"]) == 0
    captured = capsys.readouterr()
    assert "5 frames converted, 0 skipped" in captured.out
    assert "label residual of 5 hands [mm]" in captured.out  # its distribution, printed
    assert "warning" in captured.err and "md5" in captured.err  # unknown MANO files: one line
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        models = load_mano_models([mano_dir])
    convert(TinyParser(root), models, tmp_path / "inline", workers=1, shard_frames=2,
            progress=False)
    assert_same_dataset(tmp_path / "inline", tmp_path / "cli")
    # user mistakes: one line on stderr, exit status 2; nothing converted: 1
    for args, message in (
            ([*argv, "--out", str(tmp_path / "cli")], "already holds a dataset"),
            (["tiny-test", "--root", str(tmp_path), "--mano", str(mano_dir), "--out",
              str(tmp_path / "x")], "tiny.json"),
            (["nosuch", "--root", str(root), "--mano", str(mano_dir), "--out",
              str(tmp_path / "x")], "unknown dataset 'nosuch'"),
            ([*argv, "--mano", str(tmp_path / "none"), "--out", str(tmp_path / "x")],
             "no such file")):
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert message in err[-1] and "Traceback" not in "".join(err)
    bad = write_root(tmp_path / "bad", [{"id": "b", "hand": None, "object": None}])
    assert main(["tiny-test", "--root", str(bad), "--mano", str(mano_dir), "--out",
                 str(tmp_path / "empty"), "--workers", "1", "--no-progress"]) == 1
    assert "0 frames converted, 1 skipped" in capsys.readouterr().out


def test_cli_runs_as_a_module_without_importing_warp(five, mano_dir, tmp_path):
    root, full = five
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    cmd = [sys.executable, "-m", "hoe_train.data.convert.cli",
           "test_convert_pipeline:TinyParser", "--root", str(root), "--mano",
           str(mano_dir / "MANO_RIGHT.pkl"), str(mano_dir / "MANO_LEFT.pkl"), "--out",
           str(tmp_path / "out"), "--limit", "3", "--workers", "1", "--no-progress",
           "--max-distance-mm"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "3 frames converted" in run.stdout and validate_dataset(tmp_path / "out") == 3
    code = ("import sys, hoe_train.data.convert.cli as c; c.build_parser(); "
            "import hoe_train.data.convert.pipeline; print(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('warp', 'mujoco', 'newton')))")
    probe = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=60)
    assert probe.stdout.strip() == "[]", probe.stdout + probe.stderr
