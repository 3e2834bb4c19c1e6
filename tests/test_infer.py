"""hoe-infer and the Predictor API: JSON, PNG and GLB from a synthetic image; bad files
skipped and named; bad bundles refused; the crop rule; refinement adds contacts."""

import json

import numpy as np
import pytest
from test_export import make_bundle

from hoe_train.refine.config import RefineConfig


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return make_bundle(tmp_path_factory)


def test_hoe_infer_writes_json_png_glb_and_skips_bad_files(setup, tmp_path, capsys):
    import trimesh
    from PIL import Image

    from hoe_train.inference.cli import main

    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray(setup["sample"]["image"]).save(folder / "synth.png")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    (folder / "notes.txt").write_text("not an image")
    out = tmp_path / "out"
    k = setup["sample"]["K"]
    rc = main([str(folder), "--bundle", str(setup["bundle"]), "--out", str(out),
               "--intrinsics", str(k[0, 0]), str(k[1, 1]), str(k[0, 2]), str(k[1, 2])])
    err = capsys.readouterr().err
    assert rc == 0
    assert "broken.jpg" in err and "notes.txt" in err and "1 image(s) processed" in err
    data = json.loads((out / "synth.json").read_text())
    assert data["format"] == "hoe_train.inference/1"
    assert np.array(data["ellipsoids"]["centres"]).shape == (17, 3)
    assert np.array(data["joints_3d"]).shape == (21, 3)
    assert np.array(data["object"]["rotation"]).shape == (3, 3)
    assert data["palm_translation"] is None or len(data["palm_translation"]) == 3
    png = np.asarray(Image.open(out / "synth.png"))
    assert png.shape == (256, 256, 3) and not np.array_equal(png, setup["sample"]["image"])
    scene = trimesh.load(out / "synth.glb")
    assert isinstance(scene, trimesh.Scene)
    names = set(scene.geometry)
    assert {"hand", "object"} <= names
    assert scene.geometry["hand"].is_watertight and len(scene.geometry["object"].faces) > 0
    assert not list(out.glob("broken*")) and not list(out.glob("notes*"))


def test_hoe_infer_refuses_bad_bundle_and_empty_input(setup, tmp_path, capsys):
    from hoe_train.inference.cli import main

    img = tmp_path / "x.txt"
    img.write_text("nope")
    assert main([str(img), "--bundle", str(tmp_path / "missing"), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "missing" in err and "no such folder" in err and "hoe-export" in err
    assert main([str(img), str(tmp_path / "ghost.png"), "--bundle", str(setup["bundle"]),
                 "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "ghost.png: no such file" in err and "x.txt" in err and "0 image(s)" in err


def test_predict_crops_other_sizes_and_maps_K(setup):
    from hoe_train.export import load_bundle
    from hoe_train.inference.predict import prepare_images

    img = setup["sample"]["image"]
    wide = np.zeros((256, 356, 3), np.uint8)
    wide[:, 50:306] = img  # centre crop of side 256 at x0 = 50 gives back the sample
    x, crops, k = prepare_images([wide], K=setup["sample"]["K"] + np.array(
        [[0, 0, 50], [0, 0, 0], [0, 0, 0]], np.float32))
    assert crops[0]["offset"] == [50, 0] and crops[0]["scale"] == 1.0
    assert np.allclose(k[0].numpy(), setup["sample"]["K"], atol=1e-4)
    p = load_bundle(setup["bundle"])
    a = p.predict([wide])[0]
    b = p.predict(img[None])[0]
    assert np.allclose(a["theta"], b["theta"], atol=1e-6)
    half = p.predict([np.asarray(img[::2, ::2])], K=setup["sample"]["K"])[0]
    assert half["crop"]["scale"] == 2.0 and half["K_crop"][0, 0] == pytest.approx(
        2 * setup["sample"]["K"][0, 0], rel=1e-6)
    with pytest.raises(ValueError, match="image 0.*channel"):
        p.predict([np.zeros((10, 10, 4), np.uint8)])


@pytest.mark.slow
def test_refine_adds_contacts_and_cost(setup, tmp_path):
    import trimesh

    from hoe_train.export import load_bundle
    from hoe_train.inference.outputs import write_glb, write_json

    p = load_bundle(setup["bundle"])
    r = p.predict(setup["sample"]["image"][None], refine=True,
                  refine_config=RefineConfig(iterations=1, samples=4, steps=20, threads=1,
                                              backend="mujoco"))[0]
    ref = r["refined"]
    assert np.isfinite(ref["cost"]) and isinstance(ref["held"], bool)
    assert ref["cost"] <= ref["initial_cost"] + 1e-9 or ref["held"]
    assert set(ref["terms"]) and ref["centres"].shape == (16, 3)
    write_json(r, tmp_path / "r.json")
    data = json.loads((tmp_path / "r.json").read_text())
    assert "contacts" in data["refined"] and "terms" in data["refined"]
    write_glb(r, tmp_path / "r.glb")
    scene = trimesh.load(tmp_path / "r.glb")
    assert sum(n.startswith("contact_") for n in scene.geometry) == len(ref["contacts"])


def test_hoe_infer_refuses_tiny_images_and_warns_about_upsampled_ones(setup, tmp_path, capsys,
                                                                      monkeypatch):
    """A 1 x 1 image was processed without a word (upsampled 256 times); a decompression bomb
    was PIL's traceback."""
    from PIL import Image

    from hoe_train.inference.cli import main

    folder = tmp_path / "in"
    folder.mkdir()
    Image.new("RGB", (1, 1), (200, 100, 50)).save(folder / "dot.png")
    Image.new("RGB", (400, 31)).save(folder / "strip.png")  # 31 px short side: refused
    Image.fromarray(setup["sample"]["image"][::4, ::4]).save(folder / "small.png")  # 64 px
    Image.new("RGB", (200, 200)).save(folder / "bomb.png")
    (folder / "empty.png").write_bytes(b"")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 200 * 200 // 3)  # bomb.png is over twice it
    out = tmp_path / "out"
    assert main([str(folder), "--bundle", str(setup["bundle"]), "--out", str(out),
                 "--no-glb"]) == 0
    err = capsys.readouterr().err
    need = "the network needs at least 32 px on the short side (its square crop is resized to " \
           "256 x 256)"
    assert f"{folder / 'dot.png'}: 1 x 1 px is too small: {need}" in err
    assert f"{folder / 'strip.png'}: 400 x 31 px is too small: {need}" in err
    assert (f"warning: {folder / 'small.png'}: 64 x 64 px: its 64 px crop is upsampled 4x to "
            "the network's 256 x 256 input") in err
    assert f"{folder / 'bomb.png'}: not a readable image (DecompressionBombError" in err
    assert f"{folder / 'empty.png'}: not a readable image" in err
    assert "1 image(s) processed, 4 skipped" in err
    assert sorted(p.name for p in out.iterdir()) == ["small.json", "small.png"]


def test_predict_refuses_a_tiny_image(setup):
    from hoe_train.export import load_bundle

    p = load_bundle(setup["bundle"])
    with pytest.raises(ValueError, match=r"image 1: 8 x 20 px is too small: the network needs "
                                         r"at least 32 px"):
        p.predict([setup["sample"]["image"], np.zeros((20, 8, 3), np.uint8)])


def test_refine_leaves_an_out_of_bounds_state_unrefined_with_its_reason(tmp_path):
    """A network state with beta = 40 (a 3e15 m finger) was simulated (cost inf); now it is
    left unrefined, its reason in the JSON, and the other states are refined."""
    from hoe_train.inference.outputs import result_json
    from hoe_train.inference.predict import refine_results

    zeros = dict(beta=np.zeros((16, 3), np.float32), theta=np.zeros((16, 3), np.float32),
                 phi=np.zeros(9, np.float32))
    bad = {k: v.copy() for k, v in zeros.items()}
    bad["beta"][5, 0] = 40.0
    results = [bad, dict(zeros)]
    refine_results(results, RefineConfig(iterations=1, samples=4, steps=10, threads=1,
                                         backend="mujoco"))
    assert results[0]["refined"] is None
    assert results[0]["refine_error"].startswith("scene 'image0': hand link 5 (middle2) radius")
    assert "refine_error" not in results[1] and np.isfinite(results[1]["refined"]["cost"])
    fake = {**results[0], "crop": {}, "K_crop": None, "centres": np.zeros((17, 3)),
            "radii": np.zeros((17, 3)), "rotations": np.zeros((17, 3, 3)),
            "joints_3d": None, "joints_2d": None, "object_centre_2d": None,
            "palm_translation": None, "weak_perspective": None,
            "hand_mask": np.zeros(1), "object_mask": np.zeros(1)}
    data = result_json(fake)
    assert data["refined"] is None and "hand link 5 (middle2)" in data["refine_error"]
