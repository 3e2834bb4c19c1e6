"""``hoe-refine``: JSON and canonical-format input, the results file, and bad input."""

import json

import numpy as np
import pytest
from fixture_scenes import grasp_states

from hoe_train.refine.cli import main
from hoe_train.refine.config import CostConfig
from hoe_train.refine.io import InputError, load_scenes

FAST = ["--iterations", "2", "--samples", "12", "--steps", "40", "--threads", "1"]


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    return grasp_states(tmp_path_factory.mktemp("refine") / "states.json", 2, 3,
                        ellipsoid_at=2, ellipsoid_from=0)


def test_json_in_results_out(states, tmp_path):
    out, npz = tmp_path / "res.json", tmp_path / "contacts.npz"
    assert main([str(states), "--out", str(out), *FAST, "--contact-records", str(npz)]) == 0
    res = json.loads(out.read_text())
    assert res["contact_records"] == str(npz)
    assert res["format"] == "hoe_train.refine/1" and res["backend"] == "mujoco"
    assert [s["name"] for s in res["scenes"]] == ["grasp0", "grasp1", "ellipsoid"]
    for s in res["scenes"]:
        assert len(s["vartheta"]) == 23 and np.shape(s["theta"]) == (16, 3)
        # Never worse than the estimate unless the result holds and the estimate did not.
        assert s["cost"] <= s["initial_cost"] or (s["held"] and not s["initial_held"])
        assert s["held"] or s["failure"].startswith("no sample held the object")
        assert set(s["terms"]) == {"object_translation", "object_rotation", "hand_pose",
                                   "hand_translation", "force", "torque", "contacts",
                                   "penetration"}
        assert len(s["history"]["best"]) == 2
        # The refined state's contacts are its rollout's at the last step (on MuJoCo C, the
        # sampler's own engine here, the very rollout that scored it).
        assert len(s["contacts"]) == s["final_contacts"]
        for c in s["contacts"]:
            assert set(c) == {"link", "part", "position", "normal", "force", "distance"}
            assert np.dot(c["force"], c["normal"]) >= -1e-9  # the hand pushes, never pulls
            assert c["distance"] <= 0.0  # touching: interpenetrating or just so
    grasp = res["scenes"][0]
    assert len(grasp["contacts"]) >= 2
    assert not list(tmp_path.glob(".*.tmp"))
    # Every step's contacts of each refined state; its last step's are the JSON's, exactly
    # (JSON writes float64 in full).
    with np.load(npz) as f:
        rec = {k: f[k] for k in f.files}
    assert list(rec["scene_names"]) == [s["name"] for s in res["scenes"]]
    assert list(rec["link_names"])[:2] == ["palm", "index1"]
    steps = int(FAST[FAST.index("--steps") + 1])
    assert set(np.unique(rec["step"])) <= set(range(steps)) and len(np.unique(rec["step"])) > 1
    for i, s in enumerate(res["scenes"]):
        last = np.flatnonzero((rec["scene"] == i) & (rec["step"] == steps - 1))
        assert len(last) == len(s["contacts"])
        for j, c in zip(last, s["contacts"], strict=True):
            assert rec["link_names"][rec["link"][j]] == c["link"] and rec["part"][j] == c["part"]
            for key in ("position", "normal", "force", "distance"):
                np.testing.assert_array_equal(rec[key][j], c[key], err_msg=key)


def test_ablation_and_displacement_objective(states, tmp_path):
    out = tmp_path / "abl.json"
    assert main([str(states), "--out", str(out), *FAST, "--limit", "1",
                 "--without", "force", "torque"]) == 0
    res = json.loads(out.read_text())
    s = res["scenes"][0]
    assert res["cost"]["force"] is False and res["cost"]["torque"] is False
    assert s["initial_cost"] == pytest.approx(sum(v for k, v in s["initial_terms"].items()
                                                  if k not in ("force", "torque")))
    # "Opt. with Disp.": the object's final distance [m]; Eq. 6 as published measures the
    # object term so too, the held form as the largest excursion in units of 2 cm.
    out2 = tmp_path / "disp.json"
    assert main([str(states), "--out", str(out2), *FAST, "--limit", "1",
                 "--objective", "displacement", "--cost", "paper"]) == 0
    s = json.loads(out2.read_text())["scenes"][0]
    assert s["initial_cost"] == pytest.approx(s["initial_terms"]["object_translation"])
    out3 = tmp_path / "disp_held.json"
    assert main([str(states), "--out", str(out3), *FAST, "--limit", "1",
                 "--objective", "displacement"]) == 0
    s3 = json.loads(out3.read_text())["scenes"][0]
    assert s3["initial_cost"] == s["initial_cost"]  # the same rollout, the same final distance
    largest = s3["initial_terms"]["object_translation"] * CostConfig().displacement_scale
    assert s3["initial_cost"] <= largest * (1 + 1e-12)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from hoe_train.data.synth_cli import write_synthetic

    data = tmp_path_factory.mktemp("refine") / "synth"
    write_synthetic(data, 8, seed=2, batch_size=8, progress=False, hand_only=0.25,
                    object_only=0.25)
    return data


def test_canonical_folder_input(synth, tmp_path):
    data = synth
    scenes, skipped = load_scenes(data)
    assert len(scenes) + len(skipped) == 8 and scenes and skipped
    assert all("no hand ellipsoids or no object pose" in s for s in skipped)
    for sc in scenes:
        assert len(sc.obj.parts) == 1  # the catalogue mesh, at the stored mesh pose
    out = tmp_path / "res.json"
    assert main([str(data), "--out", str(out), *FAST, "--limit", "1"]) == 0
    assert len(json.loads(out.read_text())["scenes"]) == 1


def _write(tmp_path, scenes):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(scenes))
    return p


@pytest.mark.parametrize("change, message", [
    (lambda s: s.pop("beta"), r"scene 'ellipsoid' \(index 0\): missing key 'beta'"),
    (lambda s: s.update(theta=[[0.0] * 3] * 15), r"'theta' must have shape \(16, 3\)"),
    (lambda s: s.update(phi=[float("nan")] * 9), "'phi' contains NaN"),
    (lambda s: s.update(object=dict(mesh="catalogue:Z9")), "unknown catalogue object 'Z9'"),
    (lambda s: s.update(object=dict(mesh="/no/such.obj")), "mesh file '/no/such.obj' not found"),
    (lambda s: s.update(object=dict(mass=-2.0)), "mass must be a positive"),
])
def test_bad_json_is_named(states, tmp_path, change, message):
    s = json.loads(states.read_text())["scenes"][2]
    change(s)
    with pytest.raises(InputError, match=message):
        load_scenes(_write(tmp_path, [s]))


def test_cli_refuses_bad_input_without_output(tmp_path, capsys):
    out = tmp_path / "never.json"
    assert main([str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "folder").mkdir()
    assert main([str(tmp_path / "folder"), "--out", str(out)]) == 2
    assert "no index.json" in capsys.readouterr().err
    (tmp_path / "x.json").write_text("{not json")
    assert main([str(tmp_path / "x.json"), "--out", str(out)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert not out.exists()


def _edit(states, tmp_path, **edits):
    """The fixture's scenes with ``edits`` (index -> function of the scene dict) applied."""
    scenes = json.loads(states.read_text())["scenes"]
    for i, f in edits.items():
        f(scenes[int(i[1:])])
    return _write(tmp_path, scenes)


def _set_beta(link, axis, value):
    def edit(scene):
        scene["beta"][link][axis] = value
    return edit


@pytest.fixture
def no_simulation(monkeypatch):
    import hoe_train.refine.workers as workers

    monkeypatch.setattr(workers, "refine_job", lambda *a, **k: pytest.fail("simulated"))
    monkeypatch.setattr(workers, "run_workers", lambda *a, **k: pytest.fail("simulated"))


def test_cli_refuses_an_out_of_bounds_scene_in_one_line(states, tmp_path, capsys,
                                                        no_simulation):
    """beta = 40 (a 3e15 m finger) was simulated, written with cost inf, exit code 0."""
    bad = _edit(states, tmp_path, s0=_set_beta(5, 0, 40.0))
    out = tmp_path / "never.json"
    assert main([str(bad), "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"hoe-refine: {bad}: scene 'grasp0' (index 0): hand link 5 (middle2) radius "
                   "3.3e+15 m along axis 0 is outside [1 mm, 0.2 m]; beta[5, 0] = 40 (r = 14 mm "
                   "x exp(beta)), where the bounds admit beta in [-2.64, 2.66]")
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def test_cli_lists_every_bad_scene_before_simulating(states, tmp_path, capsys, no_simulation):
    """A zero radius was MuJoCo's compile traceback (exit 1), a tiny palm "the ellipsoid has no
    volume" of the object; each bad scene is named up front, none simulated."""
    def friction(scene):
        scene["object"]["friction"] = 0.0

    bad = _edit(states, tmp_path, s0=_set_beta(5, 0, -1000.0), s1=friction,
                s2=_set_beta(0, 1, -20.0))
    out = tmp_path / "never.json"
    assert main([str(bad), "--out", str(out), *FAST]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0] == f"hoe-refine: {bad}: 3 of 3 scenes are invalid; nothing was simulated:"
    assert lines[1].startswith("  scene 'grasp0' (index 0): hand link 5 (middle2) radius 0 m")
    assert lines[2] == ("  scene 'grasp1' (index 1): object 'grasp1': friction must be a "
                        "positive finite number, got 0.0")
    assert lines[3].startswith("  scene 'ellipsoid' (index 2): hand link 0 (palm) radius ")
    assert "e-11 m along axis 1 is outside [1 mm, 0.2 m]; beta[0, 1] = -20" in lines[3]
    assert len(lines) == 4 and not out.exists()
    scenes, _ = load_scenes(_edit(states, tmp_path, s1=friction), limit=1)  # beyond --limit
    assert [s.name for s in scenes] == ["grasp0"]


def test_canonical_input_refuses_bad_samples(synth, monkeypatch):
    """A sample out of the physical bounds was skipped (and the rest refined); now the input
    is refused, naming each (here every object is heavier than a tightened mass bound)."""
    import hoe_train.physics.scene as scene_module
    from hoe_train.physics.config import PhysicalBounds

    monkeypatch.setattr(scene_module, "BOUNDS", PhysicalBounds(object_mass=(1e-5, 1e-4)))
    with pytest.raises(InputError) as err:
        load_scenes(synth)
    lines = str(err.value).splitlines()
    assert lines[0].endswith("scenes are invalid; nothing was simulated:")
    assert all("mass" in ln and "is outside [1e-05, 0.0001] kg" in ln for ln in lines[1:])
    assert all(ln.startswith("  scene '") and "(index " in ln for ln in lines[1:])


def test_a_scene_whose_every_rollout_failed_is_named(states, tmp_path, capsys, monkeypatch):
    """Such a scene (cost inf: its result is the estimate) was listed with cost inf, unnamed."""
    import hoe_train.refine.workers as workers

    real = workers.refine_job

    def all_failed(job, progress=None):  # the sampler's result as if no rollout had succeeded
        return [r._replace(result=r.result._replace(cost=float("inf")))
                for r in real(job, progress)]

    monkeypatch.setattr(workers, "refine_job", all_failed)
    out = tmp_path / "res.json"
    assert main([str(states), "--out", str(out), *FAST, "--limit", "1"]) == 0
    assert ("warning: scene 'grasp0': every rollout failed (cost inf), its result is the "
            "unrefined estimate") in capsys.readouterr().err
    assert json.loads(out.read_text())["scenes"][0]["cost"] is None
