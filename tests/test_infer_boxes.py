"""hoe-infer says what it crops: a hand box (--bbox, --bboxes) gives the training data's crop
rule with an exact K mapping, no box a warning naming the image, the overlay is the whole input
image; hoe-export-images writes a dataset's images with K and boxes that hoe-infer takes back;
the validation grid carries its legend."""

import json

import numpy as np
import pytest
import torch
from test_export import make_bundle

MAGENTA = (255, 0, 255)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return make_bundle(tmp_path_factory)


def _project(K, p):
    q = np.asarray(K, np.float64) @ p
    return q[:2] / q[2]


def _blob(h, w, uv, sigma):
    v, u = np.mgrid[:h, :w]
    return np.exp(-((u - uv[0]) ** 2 + (v - uv[1]) ** 2) / (2 * sigma**2))


@pytest.mark.parametrize("box", [
    (250.0, 180.0, 390.0, 330.0),   # 1.3 x 150 = 195 px: upsampled (scale 1.31)
    (120.0, 30.0, 540.0, 450.0),    # 546 px: shrunk (scale 0.47), box-filtered, leaves it
    (-0.5, 100.0, 150.0, 260.0),    # the square leaves the image on the left: black there
])
def test_box_crop_follows_the_training_rule_and_maps_K_exactly(box):
    """A point projected with the full-image K lands, through the crop K, where the crop's
    pixels show it; the crop is 1.3 x the box's longer side around its centre."""
    from hoe_train.data.convert.crop import source_coordinates
    from hoe_train.data.synthetic import SynthConfig
    from hoe_train.inference.predict import prepare_images

    h, w = 480, 640
    K = np.array([[600.0, 0.0, 322.3], [0.0, 610.0, 241.7], [0.0, 0.0, 1.0]])
    centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
    # A camera-frame point that projects a little off the box's centre, off the pixel grid.
    uv_full = centre + np.array([11.37, -7.61])
    p = np.linalg.solve(K, np.array([*uv_full, 1.0])) * 0.6
    sigma = 8.0
    image = np.repeat(_blob(h, w, _project(K, p), sigma)[..., None], 3, -1).astype(np.float32)
    x, crops, k_crop = prepare_images([image], K=K, boxes=[box])
    c = crops[0]
    side = SynthConfig.margin * max(box[2] - box[0], box[3] - box[1])
    assert c["box"] == list(box) and c["source_size"] == [w, h]
    # The rule: scale 256 / side, the square's left/top edge at centre - side / 2 (offset is
    # that edge + 0.5, the source position of crop pixel 0 at scale 1). float64 arithmetic
    # of a few terms of size <= 1e3: 1e-9 is thousands of ulps.
    assert c["scale"] == pytest.approx(256 / side, rel=1e-12)
    assert np.allclose(c["offset"], centre - side / 2 + 0.5, atol=1e-9)
    # K: the crop K projects p to the crop record's image of the full-image projection.
    uv_crop = _project(k_crop[0].numpy(), p)
    expected = c["scale"] * (uv_full - np.array(c["offset"]) + 0.5) - 0.5
    assert np.allclose(uv_crop, expected, atol=1e-9)
    # The pixels: the blob's centroid in the crop is where the crop K puts p. Linear
    # interpolation changes a Gaussian of sigma 8 px by at most 1 / (8 sigma^2) (0.2 %) of its
    # peak and the box filter is centred, so the centroid moves by far less than 0.05 crop px;
    # a half-pixel slip in the crop rule would move it by 0.5 x scale >= 0.23 px.
    crop = x[0, 0].double().numpy()
    v, u = np.mgrid[:256, :256]
    centroid = np.array([(u * crop).sum(), (v * crop).sum()]) / crop.sum()
    assert np.allclose(centroid, uv_crop, atol=0.05)
    # Outside the image (more than half a pixel beyond the outer pixel centres): black.
    src = source_coordinates(np.asarray(k_crop[0] @ torch.linalg.inv(torch.as_tensor(K)))[:2],
                             256)
    outside = ((src[..., 0] < -0.5) | (src[..., 0] > w - 0.5) | (src[..., 1] < -0.5)
               | (src[..., 1] > h - 0.5))
    assert (x[0][:, outside] == 0).all()
    leaves = ((centre - side / 2 < -0.5).any()
              or (centre + side / 2 > np.array([w - 0.5, h - 0.5])).any())
    assert outside.any() == leaves


def test_antialiased_crop_reads_a_window_as_if_the_whole_image_were_filtered():
    import torch.nn.functional as F

    from hoe_train.data.convert.crop import _sample, crop_planes
    from hoe_train.render import crop_to_box

    rng = np.random.default_rng(0)
    planes = torch.as_tensor(rng.random((3, 300, 500)))
    for box in ((40.0, 20.0, 460.0, 280.0), (-80.0, 150.0, 120.0, 330.0)):
        a = crop_to_box(torch.eye(3, dtype=torch.float64), torch.tensor(box), 64)[0][:2]
        got = crop_planes(planes, a.numpy(), 64, antialias=True)
        r = int(np.floor(0.5 / float(a[0, 0])))
        assert r >= 2
        whole = F.avg_pool2d(planes[None], 2 * r + 1, stride=1, padding=r,
                             count_include_pad=False)[0]
        ref, inside = _sample(whole, a.numpy(), 64, "bilinear")
        ref = torch.where(inside, ref, torch.zeros((), dtype=ref.dtype))
        # The same float64 averages of the same pixels (the sum order of each average is the
        # same): equal to rounding.
        assert torch.allclose(got, ref, atol=1e-12, rtol=0)


def _canvas(setup):
    """A 640 x 480 photo: the synthetic sample pasted at columns 300..555, rows 150..405."""
    canvas = np.full((480, 640, 3), 90, np.uint8)
    canvas[150:406, 300:556] = setup["sample"]["image"]
    return canvas


def test_hoe_infer_without_a_box_warns_and_draws_on_the_whole_image(setup, tmp_path, capsys):
    from PIL import Image

    from hoe_train.inference.cli import main

    folder = tmp_path / "in"
    folder.mkdir()
    canvas = _canvas(setup)
    Image.fromarray(canvas).save(folder / "photo.png")
    Image.fromarray(setup["sample"]["image"]).save(folder / "crop.png")
    out = tmp_path / "out"
    assert main([str(folder), "--bundle", str(setup["bundle"]), "--out", str(out),
                 "--no-glb"]) == 0
    err = capsys.readouterr().err
    for name, side, size in (("photo.png", 480, "640 x 480"), ("crop.png", 256, "256 x 256")):
        line = (f"warning: {folder / name}: no hand box (--bbox, --bboxes): centre-cropped to "
                f"its central {side} x {side} px square of the {size} px image")
        assert err.count(line) == 1, err
    assert err.count("no hand box") == 2
    png = np.asarray(Image.open(out / "photo.png"))
    assert png.shape == canvas.shape  # the whole input, not the 256 x 256 crop
    data = json.loads((out / "photo.json").read_text())
    assert data["crop"]["box"] is None and data["crop"]["offset"] == [80, 0]
    # The centre crop's square (columns 80..559) is outlined; the image outside it is as given.
    assert tuple(png[240, 80]) == MAGENTA and tuple(png[240, 559]) == MAGENTA
    # (joint dots, 2 x 3 px at this scale, may reach 6 px beyond the square)
    assert np.array_equal(png[:, :73], canvas[:, :73])
    assert np.array_equal(png[:, 567:], canvas[:, 567:])
    assert np.asarray(Image.open(out / "crop.png")).shape == (256, 256, 3)


def test_hoe_infer_crops_around_a_bbox(setup, tmp_path, capsys):
    from PIL import Image

    from hoe_train.inference.cli import main

    img = tmp_path / "photo.png"
    canvas = _canvas(setup)
    Image.fromarray(canvas).save(img)
    out = tmp_path / "out"
    K = [600.0, 600.0, 320.0, 240.0]
    # The pasted sample's crop was 1.3 x its box: this box gives that square back.
    box = (300 - 0.5 + 256 * 0.15 / 1.3, 150 - 0.5 + 256 * 0.15 / 1.3,
           556 - 0.5 - 256 * 0.15 / 1.3, 406 - 0.5 - 256 * 0.15 / 1.3)
    assert main([str(img), "--bundle", str(setup["bundle"]), "--out", str(out), "--no-glb",
                 "--bbox", ",".join(map(str, box)), "--intrinsics", *map(str, K)]) == 0
    err = capsys.readouterr().err
    assert "no hand box" not in err and "warning" not in err
    data = json.loads((out / "photo.json").read_text())
    c = data["crop"]
    assert np.allclose(c["box"], box, atol=1e-12)
    # float64 rule arithmetic on numbers of size <= 1e3 (the box printed with repr: exact).
    assert c["scale"] == pytest.approx(1.0, rel=1e-12)
    assert np.allclose(c["offset"], [300, 150], atol=1e-9)
    # K_crop = A K with A the crop's affine; 1e-9 px: float64 rounding of terms <= 1e5.
    s, (ox, oy) = c["scale"], c["offset"]
    A = np.array([[s, 0, -s * (ox - 0.5) - 0.5], [0, s, -s * (oy - 0.5) - 0.5], [0, 0, 1]])
    Kf = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    assert np.allclose(data["K_crop"], A @ Kf, atol=1e-9)
    png = np.asarray(Image.open(out / "photo.png"))
    assert png.shape == canvas.shape
    assert tuple(png[278, 300]) == MAGENTA and tuple(png[150, 400]) == MAGENTA
    assert np.array_equal(png[:, :296], canvas[:, :296])  # dots reach 3 px beyond the square


def test_hoe_infer_names_bad_boxes_and_box_files(setup, tmp_path, capsys):
    from PIL import Image

    from hoe_train.inference.cli import main

    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray(_canvas(setup)).save(folder / "a.png")
    Image.fromarray(_canvas(setup)).save(folder / "b.png")
    base = [str(folder), "--bundle", str(setup["bundle"]), "--out", str(tmp_path / "o"),
            "--no-glb"]
    for text, why in (("1,2,3", "expected 4 comma-separated numbers x0,y0,x1,y1"),
                      ("1,2,x,4", "expected 4 comma-separated numbers x0,y0,x1,y1"),
                      ("10,0,5,20", "must have x1 > x0 and y1 > y0"),
                      ("0,0,nan,20", "4 finite numbers")):
        with pytest.raises(SystemExit) as exc:
            main([*base, "--bbox", text])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"--bbox {text!r}" in err and why in err, err
    # Outside its image, and a crop under 32 px: the image is named and skipped.
    assert main([*base, "--bbox", "700,100,800,200"]) == 1
    err = capsys.readouterr().err
    assert (f"skipped {folder / 'a.png'}: box [700.0, 100.0, 800.0, 200.0] is outside the "
            "640 x 480 px image") in err
    assert main([*base, "--bbox", "10,10,30,30"]) == 1
    assert f"{folder / 'b.png'}: box [10.0, 10.0, 30.0, 30.0] is too small" in \
        capsys.readouterr().err
    # A box file without an entry for one image: that image is named, the other processed.
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"a.png": [300, 150, 556, 406]}))
    assert main([*base, "--bboxes", str(boxes)]) == 0
    err = capsys.readouterr().err
    assert f"skipped {folder / 'b.png'}: no entry in {boxes}" in err
    assert "1 image(s) processed, 1 skipped" in err
    # Files that cannot be read or are not box files: exit 2 naming the file and the entry.
    for content, why in ((None, "unreadable"), ("{not json", "not valid JSON"),
                         ("[1, 2]", "expected a JSON object"),
                         ('{"a.png": [1, 2, 3]}', "entry 'a.png': a box is 4 numbers"),
                         ('{"a.png": {"K": null}}', "entry 'a.png': an object entry needs"),
                         ('{"a.png": {"bbox": null, "K": [[1, 0], [0, 1]]}}',
                          "entry 'a.png': K must be a 3 x 3 pinhole matrix")):
        bad = tmp_path / "bad.json"
        bad.unlink(missing_ok=True)
        if content is not None:
            bad.write_text(content)
        assert main([*base, "--bboxes", str(bad)]) == 2
        err = capsys.readouterr().err
        assert f"hoe-infer: --bboxes {bad}: {why}" in err, err


def test_export_images_then_infer_with_their_boxes(setup, tmp_path, capsys):
    """hoe-export-images writes the dataset's crops losslessly with K and the hand-and-object
    box; hoe-infer --bboxes on its images.json crops around those boxes with that K."""
    from PIL import Image

    from hoe_train.data.export_images import main as export_main
    from hoe_train.data.shards import CanonicalDataset
    from hoe_train.inference.cli import main as infer_main

    data = setup["root"] / "synth"
    exported = tmp_path / "images"
    assert export_main([str(data), "--out", str(exported), "--no-progress"]) == 0
    assert "wrote 2 images (2 with a hand box)" in capsys.readouterr().out
    index = json.loads((exported / "images.json").read_text())
    assert index["format"] == "hoe_train.export_images/1" and index["count"] == 2
    ds = CanonicalDataset(data)
    for name, entry in index["images"].items():
        sample = ds[entry["index"]]
        assert entry["sample_id"] == sample["sample_id"]
        assert np.array_equal(np.asarray(Image.open(exported / name)), sample["image"])
        assert np.array_equal(np.float32(entry["K"]), sample["K"])
        mask = sample["hand_mask"] | sample["object_mask"]
        cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
        assert entry["bbox"] == [cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5]
        assert entry["bbox_from"] == "hand_mask+object_mask"
    out = tmp_path / "pred"
    assert infer_main([str(exported), "--bboxes", str(exported / "images.json"), "--bundle",
                       str(setup["bundle"]), "--out", str(out), "--no-glb"]) == 0
    err = capsys.readouterr().err
    assert "2 image(s) processed, 0 skipped" in err and "no hand box" not in err
    for name, entry in index["images"].items():
        res = json.loads((out / name).with_suffix(".json").read_text())
        c = res["crop"]
        assert c["box"] == entry["bbox"]
        s, (ox, oy) = c["scale"], c["offset"]
        A = np.array([[s, 0, -s * (ox - 0.5) - 0.5], [0, s, -s * (oy - 0.5) - 0.5], [0, 0, 1]])
        # float64 products of terms <= 1e4 [px]: 1e-9 px is thousands of ulps.
        assert np.allclose(res["K_crop"], A @ np.array(entry["K"]), atol=1e-9)
        # The synthetic crop is 1.3 x the hand-and-object box, and the masks' extent is that
        # box to the pixel: the new crop is the dataset's within a few pixels.
        assert 0.95 < s < 1.05, s
        assert np.asarray(Image.open((out / name).with_suffix(".png"))).shape == (256, 256, 3)


def test_export_images_refuses_bad_input_and_leaves_nothing_when_interrupted(setup, tmp_path,
                                                                            capsys,
                                                                            monkeypatch):
    from PIL import Image

    from hoe_train.data.export_images import main

    data = str(setup["root"] / "synth")
    full = tmp_path / "full"
    full.mkdir()
    (full / "x.txt").write_text("keep me")
    assert main([data, "--out", str(full), "--no-progress"]) == 2
    assert f"{full}: exists and is not an empty folder" in capsys.readouterr().err
    assert main([data, "--out", str(tmp_path / "o"), "--limit", "0"]) == 2
    assert "--limit must be >= 1, got 0" in capsys.readouterr().err
    assert main([str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "no dataset index here" in capsys.readouterr().err
    calls = []

    def failing_save(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return save(self, *args, **kwargs)

    save = Image.Image.save
    monkeypatch.setattr(Image.Image, "save", failing_save)
    with pytest.raises(KeyboardInterrupt):
        main([data, "--out", str(tmp_path / "cut"), "--no-progress"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]
    monkeypatch.undo()
    assert main([data, "--out", str(tmp_path / "one"), "--limit", "1", "--no-progress"]) == 0
    assert len(list((tmp_path / "one").glob("*.png"))) == 1


def test_sample_box_falls_back_to_the_joints_and_to_none():
    from hoe_train.data.export_images import sample_box
    from hoe_train.data.schema import FLAGS, empty_sample

    s = empty_sample()
    assert sample_box(s) == (None, None)  # no hand
    s["has"][FLAGS.index("hand_2d")] = True
    s["joints_2d"][:] = [[40.25, 60.5]] * 21
    s["joints_2d"][3] = [300.0, 100.0]  # off the crop: clipped to its edge
    assert sample_box(s) == ([40.25, 60.5, 255.5, 100.0], "joints_2d")
    s["has"][FLAGS.index("hand_mask")] = True
    s["hand_mask"][10:20, 30:35] = True
    assert sample_box(s) == ([29.5, 9.5, 34.5, 19.5], "hand_mask")


def test_help_shows_defaults_and_the_crop_margin_without_markup():
    from hoe_train.data.export_images import build_parser as export_parser
    from hoe_train.data.synthetic import SynthConfig
    from hoe_train.inference.cli import build_parser as infer_parser

    infer = " ".join(infer_parser().format_help().split())  # unwrapped
    assert "images per network batch (default: 16)" in infer
    assert "--bbox X0,Y0,X1,Y1" in infer and "--bboxes BOXES.json" in infer
    # The help states the crop rule's margin: it must be the synthetic data's.
    assert f"the square of {SynthConfig.margin:g} x the box's longer side" in infer
    export = " ".join(export_parser().format_help().split())
    assert "--limit LIMIT" in export and "(default: None)" not in export  # None says nothing
    for text in (infer, export):
        assert "``" not in text and ":func:" not in text and ":data:" not in text


def test_prediction_grid_draws_its_legend(setup):
    """The grid's colours were explained nowhere on it; now a strip below the tiles shows each
    colour of LEGEND with its label, and the tiles use those colours."""
    from hoe_train.models.network import normalise
    from hoe_train.training.grid import LEGEND, legend, prediction_grid

    sample = setup["sample"]
    keys = ("image", "joints_3d", "joints_2d", "palm_centre")
    batch = {k: torch.as_tensor(sample[k])[None] for k in keys}
    batch["image"] = batch["image"].permute(0, 3, 1, 2)
    with torch.no_grad():
        out = setup["module"].net(normalise(batch["image"]))
    grid = prediction_grid(batch, out, columns=2)
    strip, boxes = legend(512)
    assert grid.shape == (256 + strip.shape[0], 512, 3)
    assert np.array_equal(grid[256:], strip)
    assert len(boxes) == len(LEGEND) == 5
    text = np.array([235, 235, 235])
    for (colour, label), (x0, y0, x1, y1) in zip(LEGEND, boxes, strict=True):
        assert label and (strip[y0:y1, x0:x1] == colour).all()
        # The label: text-coloured pixels right of the swatch, on its line.
        right = strip[y0 - 4:y1 + 4, x1:x1 + 60]
        assert (np.abs(right.astype(int) - text).sum(-1) < 30).sum() > 20
    tile = grid[:256, :256]
    for colour in (LEGEND[2][0], LEGEND[3][0], LEGEND[4][0]):  # outline, GT and predicted dots
        assert (tile == colour).all(-1).any(), colour
