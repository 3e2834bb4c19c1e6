"""Issue 19's benchmark helpers (``bench/refine_mixed.py``, ``bench/refine_profile.py``): the
mixed-object input, the tree argument, the cost comparison and the kernel classification. Their
CPU smoke runs take minutes, so the scripts' ends are not run here (see their docstrings)."""

import argparse
import importlib.util
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


refine_mixed = _load("refine_mixed")
refine_profile = _load("refine_profile")
common = _load("_common")


def test_mixed_input_distinct_objects_deterministic(tmp_path):
    import json

    from hoe_train.refine.io import load_scenes

    # 12 of the 22 CBF objects: 12 random draws would repeat one with probability 0.97
    a = refine_mixed.mixed_input(tmp_path / "a", 12, seed=0, random_objects=0)
    b = refine_mixed.mixed_input(tmp_path / "b", 12, seed=0, random_objects=0)
    assert a.read_bytes() == b.read_bytes()  # same seed, same scenes
    assert refine_mixed.mixed_input(tmp_path / "a", 12, seed=0, random_objects=0) == a  # cached
    meshes = [s["object"]["mesh"] for s in json.loads(a.read_text())["scenes"]]
    assert len(set(meshes)) == 12 and all(m.startswith("catalogue:") for m in meshes)
    scenes, skipped = load_scenes(a, limit=2)  # a valid hoe-refine input
    assert len(scenes) == 2 and not skipped


def test_mixed_input_refuses_more_scenes_than_objects(tmp_path):
    with pytest.raises(SystemExit, match="23 distinct objects wanted"):
        refine_mixed.mixed_input(tmp_path, 23, random_objects=0)


def test_tree_argument(tmp_path):
    with pytest.raises(argparse.ArgumentTypeError, match="holds no hoe_train/refine/cli.py"):
        refine_mixed._tree(f"old={tmp_path}")
    with pytest.raises(argparse.ArgumentTypeError, match="NAME=PATH"):
        refine_mixed._tree(str(tmp_path))
    assert refine_mixed._tree(f"new={ROOT}") == ("new", ROOT)
    assert refine_mixed._entry(ROOT) == "hoe_train.refine.cli"
    old = tmp_path / "old" / "hoe_train" / "physics"  # the layout before the refine/ split
    old.mkdir(parents=True)
    (old / "refine_cli.py").write_text("")
    assert refine_mixed._entry(tmp_path / "old") == "hoe_train.physics.refine_cli"


def test_max_diff_nulls_and_infinities():
    assert common.cost_diff([1.0, 2.5], [1.0, 2.0])[0] == 0.5
    assert common.cost_diff([None, 1.0], [None, 1.0])[0] == 0.0  # both failed: no difference
    assert math.isinf(common.cost_diff([math.inf], [1.0])[0])


@pytest.mark.parametrize("module, key, phase", [
    ("mujoco_warp._src.collision_driver", "_nxn_broadphase__locals__kernel",
     "collision: broadphase"),
    ("mujoco_warp._src.collision_convex", "ccd_kernel", "collision: narrowphase"),
    ("mujoco_warp._src.constraint", "_efc_contact_pyramidal", "constraint assembly"),
    ("mujoco_warp._src.solver", "_linesearch", "constraint solve"),
    ("mujoco_warp._src.smooth", "_kinematics_level", "rest of step"),
    ("hoe_train.physics.backend_warp", "record_and_reset", "record kernel (ours)"),
    ("mujoco_warp._src.io", "reset_data__locals__reset_nworld", None),
])
def test_kernel_phases(module, key, phase):
    assert refine_profile._phase_of({module}, key) == phase
