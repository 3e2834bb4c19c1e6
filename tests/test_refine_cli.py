"""``hoe-refine``: JSON and canonical-format input, the results file, and bad input."""

import json

import numpy as np
import pytest
from fixture_scenes import grasp_states

from hoe_train.physics.refine_cli import main
from hoe_train.physics.refine_io import InputError, load_scenes

FAST = ["--iterations", "2", "--samples", "12", "--steps", "40", "--threads", "1"]


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    return grasp_states(tmp_path_factory.mktemp("refine") / "states.json", 2, 3,
                        ellipsoid_at=2, ellipsoid_from=0)


def test_json_in_results_out(states, tmp_path):
    out = tmp_path / "res.json"
    assert main([str(states), "--out", str(out), *FAST]) == 0
    res = json.loads(out.read_text())
    assert res["format"] == "hoe_train.refine/1" and res["backend"] == "mujoco"
    assert [s["name"] for s in res["scenes"]] == ["grasp0", "grasp1", "ellipsoid"]
    for s in res["scenes"]:
        assert len(s["vartheta"]) == 23 and np.shape(s["theta"]) == (16, 3)
        assert s["cost"] <= s["initial_cost"]
        assert set(s["terms"]) == {"object_translation", "object_rotation", "hand_pose",
                                   "hand_translation", "force", "torque", "contacts"}
        assert len(s["history"]["best"]) == 2
        for c in s["contacts"]:
            assert np.dot(c["force"], c["normal"]) >= -1e-9  # the hand pushes, never pulls
    grasp = res["scenes"][0]
    assert len(grasp["contacts"]) >= 2
    assert not list(tmp_path.glob(".*.tmp"))


def test_ablation_and_displacement_objective(states, tmp_path):
    out = tmp_path / "abl.json"
    assert main([str(states), "--out", str(out), *FAST, "--limit", "1",
                 "--without", "force", "torque"]) == 0
    res = json.loads(out.read_text())
    s = res["scenes"][0]
    assert res["cost"]["force"] is False and res["cost"]["torque"] is False
    assert s["initial_cost"] == pytest.approx(sum(v for k, v in s["initial_terms"].items()
                                                  if k not in ("force", "torque")))
    out2 = tmp_path / "disp.json"
    assert main([str(states), "--out", str(out2), *FAST, "--limit", "1",
                 "--objective", "displacement"]) == 0
    s = json.loads(out2.read_text())["scenes"][0]
    assert s["initial_cost"] == pytest.approx(s["initial_terms"]["object_translation"])


def test_canonical_folder_input(tmp_path):
    from hoe_train.data.synth_cli import write_synthetic

    data = tmp_path / "synth"
    write_synthetic(data, 8, seed=2, batch_size=8, progress=False, hand_only=0.25,
                    object_only=0.25)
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
    (lambda s: s.pop("beta"), "scene 0: missing key 'beta'"),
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
