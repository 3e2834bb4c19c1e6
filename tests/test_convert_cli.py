"""``hoe-convert`` end to end, in process, on the six datasets' fixtures (tests/fixture_*.py,
each in its dataset's real layout) with one fake MANO pickled as MANO_RIGHT.pkl / MANO_LEFT.pkl:
every dataset converts through ``main([...])`` with parser options given as ``-o KEY=VALUE``
and its output validates; plus ``--help-options``, the one-line errors (unknown or bad option,
wrong root), ``--limit``, two workers with a per-frame progress bar, and the left MANO's
shapedirs setting.
"""

from __future__ import annotations

import json
import os
import pickle
import warnings

import fixture_contactpose
import fixture_dexycb
import fixture_freihand
import fixture_grab
import fixture_ho3d
import fixture_obman
import numpy as np
import pytest
from fixture_mano import write_official

from hoe_train.data.convert import available, get_parser
from hoe_train.data.convert.cli import load_mano_models, main, parse_options
from hoe_train.data.convert.dexycb import DexYCB
from hoe_train.data.shards import INDEX, CanonicalDataset, validate_dataset

RAW = {s: fixture_freihand.fake_mano_raw(0, s) for s in ("right", "left")}  # every fixture's


class FixedDexYCB(DexYCB):
    """DexYCB as if annotated with the fixed MANO_LEFT (not registered; ``module:Class``)."""

    fix_left_shapedirs = True


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    for side, raw in RAW.items():
        with open(d / f"MANO_{side.upper()}.pkl", "wb") as f:
            pickle.dump(raw, f, protocol=2)
    return d


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """name -> (root, extra argv with -o options, expected frame count, listing-time skips)."""
    t = tmp_path_factory.mktemp("data")
    fixture_freihand.build(t / "freihand", n_frames=2, n_eval=1, mano_raw=RAW)
    fixture_dexycb.build(t / "dexycb", n_frames=3, mano_raw=RAW)
    ho3d = fixture_ho3d.build(t / "ho3d", n_frames=2, n_eval=1, mano_raw=RAW, models=t / "ycb")
    (t / "contactpose").mkdir()
    fixture_contactpose.build(t / "contactpose", n_frames=2, mano_raw=RAW)
    (t / "grab").mkdir()
    grab = fixture_grab.build(t / "grab", n_frames=130, mano_raw=RAW)
    obman = fixture_obman.build(t / "obman", n_frames=2, mano_raw=RAW)
    n_grab = len(get_parser("grab")(t / "grab", frame_step=100).frame_ids())
    assert 0 < n_grab < len(grab["ids"])
    return {
        "freihand": (t / "freihand", ["-o", "versions=gs"], 2, set()),
        "dexycb": (t / "dexycb", ["-o", "frame_step=3"], 4, set()),  # 2 sequences x 2 cameras
        "ho3d": (t / "ho3d", ["-o", f"models={ho3d['models']}"], 2, set()),
        "contactpose": (t / "contactpose", ["-o", "hands=right", "-o",
                                            "cameras=[kinect2_middle, kinect2_left]"], 6,
                        {"full3_handoff/mouse/kinect2_left"}),
        "grab": (t / "grab", ["-o", "frame_step=100", "-o", "require_contact=true"], n_grab,
                 {"s2/mug_pass_1"}),
        "obman": (t / "obman", ["-o", f"shapenet={obman['shapenet']}"], 2, set()),
    }


def argv(name, root, mano_dir, out, *extra):
    return [name, "--root", str(root), "--mano", str(mano_dir), "--out", str(out),
            "--workers", "1", "--no-progress", *extra]


def error_lines(capsys) -> list[str]:
    err = [line for line in capsys.readouterr().err.splitlines()
           if not line.startswith("hoe-convert: warning:")]
    assert "Traceback" not in "\n".join(err)
    return err


@pytest.mark.parametrize("name", ["freihand", "dexycb", "ho3d", "contactpose", "grab", "obman"])
def test_every_dataset_converts_with_its_options(name, datasets, mano_dir, tmp_path, capsys):
    root, extra, n, listing = datasets[name]
    out = tmp_path / "out"
    assert main(argv(name, root, mano_dir, out, *extra)) == 0
    printed = capsys.readouterr().out
    assert f"{n} frames converted, 0 skipped" in printed
    assert validate_dataset(out) == n
    index = json.loads((out / INDEX).read_text())
    conv = index["convert"]
    assert conv["identity"]["dataset"] == name and conv["identity"]["frames"] == n
    assert set(conv["listing_skipped"]) == listing  # what the parser left out, with reasons
    for what in listing:
        assert what in printed and conv["listing_skipped"][what] in printed
    if listing:
        assert f"{len(listing)} left out while listing" in printed
    options = conv["identity"]["parser_options"]  # the -o options are part of the identity
    expect = {"freihand": ("versions", ["gs"]), "dexycb": ("frame_step", 3),
              "ho3d": ("models", str(datasets["ho3d"][0].parent / "ycb" / "models")),
              "contactpose": ("cameras", ["kinect2_middle", "kinect2_left"]),
              "grab": ("frame_step", 100),
              "obman": ("shapenet", str(datasets["obman"][0].parent / "obman_shapenet"))}[name]
    assert options[expect[0]] == expect[1]
    if name == "ho3d":  # the models folder gave the meshes
        assert CanonicalDataset(out)[0]["object_mesh"].endswith("textured_simple.obj")
    _ellipsoids_reproduce_the_hand(CanonicalDataset(out), name)


NON_TIPS = [k for k in range(21) if k not in (4, 8, 12, 16, 20)]


def _ellipsoids_reproduce_the_hand(ds, name):
    """The converted ground truth S(beta*, theta*) (paper Eq. 2), placed at palm_centre, puts
    the hand's joints where the dataset's keypoints are. The fake MANO is built on the ellipsoid
    template, so only the box fit and the inverse separate them; tips (MANO vertices, not
    joints) are left out."""
    import torch

    from hoe_train.data.schema import FLAGS
    from hoe_train.hand.model import HandModel

    flags = [FLAGS.index(f) for f in ("hand_3d", "hand_ellipsoids")]
    rows = [ds[i] for i in range(len(ds)) if ds[i]["has"][flags].all()]
    assert rows, f"{name}: no converted frame has a hand"
    beta = torch.as_tensor(np.stack([r["beta"] for r in rows]), dtype=torch.float64)
    theta = torch.as_tensor(np.stack([r["theta"] for r in rows]), dtype=torch.float64)
    joints = HandModel().to(torch.float64)(beta, theta).joints.numpy()
    joints += np.stack([r["palm_centre"] for r in rows])[:, None]
    truth = np.stack([r["joints_3d"] for r in rows])
    err = np.linalg.norm(joints - truth, axis=-1)[:, NON_TIPS] * 1e3
    # Millimetres are the method itself: LBS blends the parts near the joints, so their boxes
    # are not rigid copies of the template (2 mm median at 0.3 rad joint noise, 4 mm at 0.5;
    # these fixtures' poses give 5-10 mm median, 8-23 mm at the 90th percentile). An axis, unit
    # or frame error is far larger.
    assert np.median(err) < 15.0 and np.percentile(err, 90) < 30.0, (name, np.median(err),
                                                                     err.max())


def test_help_options_lists_defaults(capsys):
    assert main(["grab", "--help-options"]) == 0
    text = capsys.readouterr().out
    table = text.split("\n\n")[0].splitlines()  # the docstring follows a blank line
    rows = {line.split()[0]: line.split()[1] for line in table if line.startswith("  ")}
    assert rows["frame_step"] == "50" and rows["require_contact"] == "True"
    assert rows["side"] == "'right'" and "subjects" in rows
    assert "--split: 'all'" in text and "fix_left_shapedirs=False" in text
    assert "GRAB_rh50" in text  # the parser's docstring follows
    assert main(["obman", "--help-options"]) == 0
    assert "shapenet" in capsys.readouterr().out


def test_option_values_are_typed_by_the_parser_defaults():
    grab, cp = get_parser("grab"), get_parser("contactpose")
    assert parse_options(grab, ["frame_step=10", "require_contact=false", "distance=1",
                                "image_size=[320, 240]", "elevation_deg=-1e-3"]) == {
        "frame_step": 10, "require_contact": False, "distance": 1.0, "image_size": (320, 240),
        "elevation_deg": -0.001}
    assert parse_options(cp, ["hands=right", "object_models=./models", "participants=[1, 2]"]) \
        == {"hands": ("right",), "object_models": "./models", "participants": (1, 2)}
    assert parse_options(get_parser("obman"), ["shapenet=~/ShapeNet.v2"]) == {
        "shapenet": "~/ShapeNet.v2"}
    assert parse_options(get_parser("ho3d"), ["models=2020"]) == {"models": "2020"}  # a path
    for items, match in ((["frame_step=ten"], "frame_step='ten': expected an integer"),
                         (["require_contact=1"], "expected true or false"),
                         (["frame_step"], "expected KEY=VALUE"),
                         (["split=val"], "use --split"),
                         (["side=left", "side=right"], "given twice"),
                         (["focal=[1, 2"], "not a YAML value")):
        with pytest.raises(ValueError, match=match):
            parse_options(grab, items)


def test_unknown_option_and_bad_values_are_one_line(datasets, mano_dir, tmp_path, capsys):
    root = datasets["grab"][0]
    out = tmp_path / "out"
    assert main(argv("grab", root, mano_dir, out, "-o", "frame_stpe=5")) == 2
    (line,) = error_lines(capsys)
    assert "unknown option 'frame_stpe'" in line
    assert "accepted options: side, frame_step, require_contact, subjects" in line
    assert main(argv("grab", root, mano_dir, out, "-o", "frame_step=five")) == 2
    (line,) = error_lines(capsys)
    assert "frame_step='five': expected an integer (default 50)" in line
    assert main(argv("grab", root, mano_dir, out, "-o", "side=middle")) == 2  # the parser's
    (line,) = error_lines(capsys)
    assert "side must be 'right' or 'left'" in line
    assert not out.exists()  # nothing was written
    with pytest.raises(SystemExit) as e:  # --root / --mano / --out: needed unless --help-options
        main(["grab", "--root", str(root)])
    assert e.value.code == 2
    assert "required: --mano, --out" in capsys.readouterr().err


@pytest.mark.parametrize("name, expected", [
    ("freihand", "training_K.json"), ("dexycb", "calibration/intrinsics/"),
    ("ho3d", "train/"), ("contactpose", "annotations.json"), ("grab", "grab/s{N}/*.npz"),
    ("obman", "train/meta/")])
def test_wrong_root_is_one_line_naming_the_expected_file(name, expected, mano_dir, tmp_path,
                                                        capsys):
    (tmp_path / "empty").mkdir()
    assert main(argv(name, tmp_path / "empty", mano_dir, tmp_path / "out")) == 2
    (line,) = error_lines(capsys)
    assert line.startswith(f"hoe-convert: {name}: ") and expected in line, line


@pytest.mark.parametrize("damage, expected", [
    ("truncated", "not a MANO pickle: truncated at byte 5000"),
    ("empty", "not a MANO pickle: the file is empty"),
    ("flipped", "not a MANO pickle: corrupt at byte"),  # non-UTF-8 text: UnicodeDecodeError
    ("left", "the file name says 'right' but the template is a left hand"),
    ("millimetres", "probably in millimetres, not metres"),
])
def test_a_bad_mano_file_is_one_line_naming_it(damage, expected, tmp_path, capsys):
    """hoe-convert's one-line error for each kind of unusable MANO file (hoe_train.mano's
    ManoFileError), written from the fake model in the official layout."""
    root = tmp_path / "freihand"
    fixture_freihand.build(root, n_frames=1, n_eval=1, mano_raw=RAW)
    mano = tmp_path / "mano"
    mano.mkdir()
    raw = dict(RAW["left" if damage == "left" else "right"])
    if damage == "millimetres":
        raw = {k: raw[k] * 1e3 if k in ("v_template", "shapedirs", "posedirs", "J") else raw[k]
               for k in raw}
    path = write_official(raw, mano / "MANO_RIGHT.pkl")
    data = path.read_bytes()
    if damage in ("truncated", "empty"):
        path.write_bytes(data[: 5000 if damage == "truncated" else 0])
    elif damage == "flipped":
        at = data.index(b"v_template") + 1
        path.write_bytes(data[:at] + b"\xff" + data[at + 1:])
    out = tmp_path / "out"
    assert main(argv("freihand", root, mano, out, "-o", "versions=gs")) == 2
    (line,) = error_lines(capsys)
    assert line.startswith(f"hoe-convert: {path}: ") and expected in line, line
    assert not out.exists()


def test_limit_and_two_workers_with_per_frame_progress(datasets, mano_dir, tmp_path,
                                                      monkeypatch, capsys):
    from rich.progress import Progress

    advances = []
    real = Progress.advance
    monkeypatch.setattr(Progress, "advance",
                        lambda self, task, advance=1: advances.append(advance) or
                        real(self, task, advance))
    root = datasets["dexycb"][0]
    out = tmp_path / "out"
    assert main(["dexycb", "--root", str(root), "--mano", str(mano_dir), "--out", str(out),
                 "--limit", "5", "--shard-frames", "2", "--workers", "2"]) == 0  # with a bar
    assert "5 frames converted, 0 skipped" in capsys.readouterr().out
    assert validate_dataset(out) == 5
    index = json.loads((out / INDEX).read_text())
    assert sorted(index["convert"]["chunks"]) == ["0", "1", "2"]
    assert sum(advances) == 5 and set(advances) <= {0, 1} and advances.count(1) == 5, advances
    # the same frames in this process give the same dataset
    assert main(argv("dexycb", root, mano_dir, tmp_path / "inline", "--limit", "5",
                     "--shard-frames", "2")) == 0
    a, b = (np.load(p / "shard-00001" / "joints_3d.npy") for p in (out, tmp_path / "inline"))
    np.testing.assert_array_equal(a, b)


def test_left_shapedirs_follow_the_parser_unless_overridden(datasets, mano_dir, tmp_path,
                                                           capsys):
    assert not any(get_parser(n).fix_left_shapedirs for n in available())
    raw_left = np.asarray(RAW["left"]["shapedirs"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fake files' unknown md5
        fixed = load_mano_models([mano_dir], fix_left_shapedirs=True)["left"].shapedirs
    np.testing.assert_allclose(fixed[:, 0], -raw_left[:, 0])
    np.testing.assert_allclose(fixed[:, 1:], raw_left[:, 1:])

    root = datasets["dexycb"][0]

    def left_id(name, *flags):
        out = tmp_path / f"{name.replace(':', '_')}{''.join(flags)}"
        assert main(argv(name, root, mano_dir, out, "--limit", "1", *flags)) == 0
        return json.loads((out / INDEX).read_text())["convert"]["identity"]["mano"]["left"]

    raw_id, fixed_id = left_id("dexycb"), left_id("dexycb", "--fix-left-shapedirs")
    assert raw_id["md5"] == fixed_id["md5"] and raw_id["sha1"] != fixed_id["sha1"]
    assert left_id("test_convert_cli:FixedDexYCB") == fixed_id  # the parser's setting
    assert left_id("test_convert_cli:FixedDexYCB", "--no-fix-left-shapedirs") == raw_id
    # so a resume with the other model is refused, naming it
    capsys.readouterr()
    assert main(argv("dexycb", root, mano_dir, tmp_path / "dexycb", "--limit", "1", "--resume",
                     "--fix-left-shapedirs")) == 2
    (line,) = error_lines(capsys)
    assert "refusing to resume" in line and "mano.left.sha1" in line


@pytest.mark.parametrize("name", ["dexycb", "ho3d", "contactpose", "grab", "obman"])
def test_relative_root_stores_absolute_mesh_paths(name, datasets, mano_dir, tmp_path,
                                                  monkeypatch, capsys):
    """A relative --root (and relative path options, --out) gives samples whose object_mesh is
    an absolute path that exists from another working directory (hoe-refine reads it)."""
    root, extra, n, _ = datasets[name]
    monkeypatch.chdir(root.parent)
    def relative(arg: str) -> str:  # "-o models=/abs/path" -> "-o models=rel/path"
        key, eq, value = arg.partition("=")
        return f"{key}={os.path.relpath(value)}" if eq and os.path.isabs(value) else arg

    rel = [relative(a) for a in extra]
    out = os.path.relpath(tmp_path / "out")
    assert main(argv(name, os.path.relpath(root), mano_dir, out, *rel)) == 0
    assert f"{n} frames converted" in capsys.readouterr().out
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    ds = CanonicalDataset(tmp_path / "out")
    meshes = {ds[i]["object_mesh"] for i in range(len(ds))} - {""}
    assert meshes, f"{name}: no sample names a mesh"
    for mesh in meshes:
        assert os.path.isabs(mesh) and os.path.isfile(mesh), mesh
    identity = json.loads((tmp_path / "out" / INDEX).read_text())["convert"]["identity"]
    options = identity["parser_options"]  # the root and path options are kept resolved
    for key in ("root", "models", "shapenet", "object_models"):
        if options.get(key) is not None:
            assert os.path.isabs(options[key]) and os.path.exists(options[key]), key


@pytest.mark.parametrize("name", available())
def test_every_parser_refuses_a_root_that_is_not_its_dataset(name, datasets, mano_dir,
                                                             tmp_path, capsys):
    """The registry contract: every registered parser declares its layout, and pointed at an
    empty folder or at another dataset's root it stops with one line (exit status 2) saying
    what it did not find and what it expected there, writing nothing."""
    import inspect

    cls = get_parser(name)
    split = inspect.signature(cls.__init__).parameters["split"].default
    (tmp_path / "empty").mkdir()
    roots = [tmp_path / "empty"] + [r for other, (r, *_) in datasets.items() if other != name]
    for root in roots:
        out = tmp_path / "out"
        assert main(argv(name, root, mano_dir, out)) == 2, root
        (line,) = error_lines(capsys)
        layout = cls.layout.replace("{split}", split).replace("ROOT", str(root))
        assert line.startswith(f"hoe-convert: {name}: no ") and str(root) in line, line
        assert line.endswith(f"; expected {layout}"), line
        assert not out.exists()


def test_a_root_with_nothing_to_list_is_refused_naming_what_was_left_out(datasets, mano_dir,
                                                                        tmp_path, capsys):
    """A root that passes the parser's check but yields no frame (here: the only grasp of
    participant 3 has no extracted kinect2_left images) is refused the same way, with what
    the listing left out, instead of a '0 frames converted' run."""
    root = datasets["contactpose"][0]
    out = tmp_path / "out"
    assert main(argv("contactpose", root, mano_dir, out, "-o", "participants=[3]", "-o",
                     "cameras=[kinect2_left]")) == 2
    (line,) = error_lines(capsys)
    assert line.startswith(f"hoe-convert: contactpose: no frames listed under {root}")
    assert "1 left out while listing (full3_handoff/mouse/kinect2_left: no extracted" in line
    assert line.endswith(get_parser("contactpose").layout.replace("ROOT", str(root)))
    assert not out.exists()


def test_register_needs_a_layout():
    from hoe_train.data.convert import DatasetParser, register

    class NoLayout(DatasetParser):
        name = "no-layout"

        def check_root(self): ...

        def frame_ids(self): return []

        def load(self, frame_id): ...

    with pytest.raises(ValueError, match="must set a name and a layout"):
        register(NoLayout)
    assert "no-layout" not in available()
