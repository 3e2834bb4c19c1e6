"""``python eval.py`` end to end on a tiny run: every row of Tables 1-3, and its errors."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from hoe_train.evaluation.tables import TABLE3_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
TINY_TRAIN = ["data.n=8", "data.val_n=4", "data.batch_size=4", "data.loader_workers=0",
              "model.joint_regressor.steps=30", "trainer.max_epochs=1", "trainer.max_steps=1",
              "trainer.log_every_n_steps=1", "callbacks.progress=none", "data.epoch_size=4"]
TINY_EVAL = ["synthetic.n=2", "limit=2", "refine.iterations=1", "refine.samples=4",
             "refine.steps=10", "segments=16"]


def _run(script: str, root: Path, *args, check=True):
    env = dict(os.environ, HOE_ROOT=str(root), PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, str(ROOT / script), *args], cwd=root, env=env,
                          capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} {args} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A stage-1 run and three stage-2 runs: the baseline and the two training ablations."""
    root = tmp_path_factory.mktemp("evalrun")
    _run("train.py", root, "stage=1", *TINY_TRAIN)
    _run("train.py", root, "stage=2", *TINY_TRAIN)
    _run("train.py", root, "stage=2", "losses.weights.penetration=0", *TINY_TRAIN)
    _run("train.py", root, "stage=2", "stage.init_from=null", *TINY_TRAIN)
    return root


@pytest.mark.slow
def test_eval_py_writes_every_row_of_the_three_tables(runs):
    out = runs / "eval_all"
    proc = _run("eval.py", runs, *TINY_EVAL, f"out={out}")
    defs = yaml.safe_load((ROOT / "conf" / "ablations" / "paper.yaml").read_text())
    for name in ("table1", "table2", "table3"):
        assert (out / f"{name}.md").is_file() and (out / f"{name}.csv").is_file()
    t3 = list(csv.DictReader(open(out / "table3.csv")))
    assert [r["row"] for r in t3][::5] == defs["rows"]  # five columns per row, in order
    md3 = (out / "table3.md").read_text()
    for key in defs["rows"]:
        assert defs["defs"][key]["label"].replace("|", "\\|") in md3
    assert "losses.weights.penetration=0" in md3 and "refine.links=mesh" in md3
    # Rows come from different networks: the training ablations' own runs.
    summary = yaml.safe_load((out / "summary.json").read_text())
    assert "/train/s2/" in summary["checkpoint"]
    t1 = list(csv.DictReader(open(out / "table1.csv")))
    assert {r["column"] for r in t1} == {"synthetic Ours†", "synthetic Ours"}
    assert {r["row"] for r in t1} >= {"mpjpe_rr_mm", "miou_hand", "miou_object",
                                      "mpvpe_object_rr_mm", "intersection_volume_cm3"}
    # A network's camera-frame position is not known (its depth is the fitted weak-perspective
    # scale's): no absolute error in the table, and the footer says why.
    assert not {r["row"] for r in t1} & {"mpjpe_mm", "mpvpe_object_mm"}
    assert "without a known camera" in (out / "table1.md").read_text()
    t2 = {(r["row"], r["column"]): r for r in csv.DictReader(open(out / "table2.csv"))}
    assert int(t2[("stability_cost", "synthetic GT.")]["count"]) == 2
    assert np.isfinite(float(t2[("displacement_mm", "synthetic Ours‡")]["mean"]))
    assert int(t2[("displacement_hasson_mm", "synthetic GT.")]["count"]) == 2
    md2 = (out / "table2.md").read_text()
    assert "| Disp. (T=120) (mm) ↓ |" in md2 and "| Disp. (Hasson) (mm) ↓ |" in md2
    z = np.load(out / "per_sample.npz")
    assert z["table1/synthetic/full/mpjpe_mm"].shape == (2,)
    assert np.isnan(z["table1/synthetic/full/mpjpe_mm"]).all()
    assert (out / "histograms_synthetic.png").stat().st_size > 1000
    assert (out / "refinement_synthetic.png").stat().st_size > 1000
    assert "Table 3: ablations on synthetic" in proc.stdout
    assert not list(out.glob(".*.tmp"))
    assert not (out / ".work").exists()  # the exported bundles are scratch, removed
    # The run's log (Hydra's eval.log) holds what stderr said, left-out samples included.
    log = max(runs.rglob("eval.log"), key=lambda p: p.stat().st_mtime).read_text()
    assert "table 1 synthetic: refining" in log and "network estimates placed" in log


@pytest.mark.slow
def test_eval_py_refuses_a_network_not_trained_for_its_row(runs):
    plain = sorted(runs.glob("outputs/train/s2/*/checkpoints/last.ckpt"))[0]
    cfg = yaml.safe_load((plain.parent.parent / "config.yaml").read_text())
    assert cfg["losses"]["weights"]["penetration"] != 0  # the first run is the baseline
    out = runs / "eval_bad"
    proc = _run("eval.py", runs, *TINY_EVAL, "tables=[3]", "ablations.rows=[no_lin]",
                f"runs.no_lin={plain}", f"out={out}", check=False)
    assert proc.returncode == 2
    assert "runs.no_lin=" in proc.stderr and "losses.weights.penetration=0" in proc.stderr
    assert not (out / "table3.md").exists()


def test_eval_py_names_a_bad_dataset_checkpoint_and_row(tmp_path):
    for args, message in [
            (["datasets.synthetic=/no/such/folder"],
             "datasets.synthetic=/no/such/folder: expected builtin or a dataset folder"),
            ([*TINY_EVAL, "checkpoint=/nope"],
             "checkpoint=/nope: expected latest or a .ckpt file or a bundle folder"),
            (["ablations.rows=[no_such_row]"],
             "ablations.rows=[no_such_row]: unknown ['no_such_row']"),
            (["tables=[4]"], "tables=[4]: expected a list of some of 1, 2, 3"),
            (["refine.dof=7", "limit=0"], "refine.dof=7: expected 20 or 45")]:
        proc = _run("eval.py", tmp_path, *args, check=False)
        assert proc.returncode == 2 and f"eval.py: {message}" in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
    assert "eval.py: limit=0: expected null or an integer >= 1" in _run(
        "eval.py", tmp_path, "limit=0", check=False).stderr
    assert not list((tmp_path / "outputs").rglob("*"))  # nothing started, no run folder left


def test_eval_py_help_lists_every_setting_with_its_default(tmp_path):
    from hoe_train.evaluation.schema import SCHEMA

    code = ("import runpy, sys\n"
            f"sys.argv = [{str(ROOT / 'eval.py')!r}, 'limit=8', '--help']\n"
            "try:\n"
            f"    runpy.run_path({str(ROOT / 'eval.py')!r}, run_name='__main__')\n"
            "except SystemExit as e:\n"
            "    print('RC', e.code, sorted({m.split('.')[0] for m in sys.modules} & "
            "{'torch', 'lightning', 'warp', 'mujoco', 'scipy', 'trimesh'}))\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120, env=dict(os.environ, HOE_ROOT=str(tmp_path)))
    text = run.stdout
    assert text.strip().splitlines()[-1] == "RC 0 []", text + run.stderr
    assert text.startswith("usage: eval.py ") and "\n  limit=8\n" in text
    for key in SCHEMA:
        head = f"{key[:-2]}.NAME..." if key.endswith(".*") else f"{key}="
        assert f"\n  {head}" in text, key
    # train.py's groups share conf/; Hydra's own help listed them all
    assert "\n  stage" not in text and "\n  trainer" not in text and "== Config" not in text
    assert "`" not in text and ":class:" not in text and ".venv/bin/python eval.py" in text


def test_eval_py_sim2real_fills_costs_from_scenes_and_fits_each_category(tmp_path):
    """tables=[] with a measurement file: the known linear relation is recovered per category,
    and a row without a cost gets the stability cost of the scene its `state` names."""
    import json

    from hoe_train.metrics.simulation import state_stability_cost
    from hoe_train.refine.io import load_scenes

    scene = {"name": "A_sim", "beta": np.zeros((16, 3)).tolist(),
             "theta": np.zeros((16, 3)).tolist(), "phi": np.zeros(9).tolist(),
             "object": {"mass": 0.05, "friction": 0.6}}
    (tmp_path / "scene.json").write_text(json.dumps({"scenes": [scene]}))
    rng = np.random.default_rng(0)
    lines = ["scene_id,object_id,category,force_n,cost,state"]
    for cat, obj, slope in (("A", "A1", 2.0), ("C", "C1", 0.5)):
        for i, c in enumerate(rng.uniform(0.1, 2.0, 12)):
            lines.append(f"{cat}{i},{obj},{cat},{slope * c:.9g},{c:.9g},")
    lines.append(f"A_sim,A1,A,1.0,,{tmp_path / 'scene.json'}")
    (tmp_path / "m.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "s2r"
    proc = _run("eval.py", tmp_path, "tables=[]", f"sim2real.measurements={tmp_path / 'm.csv'}",
                f"out={out}")
    assert "Sim-to-real correlation" in proc.stdout
    rows = {r["group"]: r for r in csv.DictReader(open(out / "sim2real.csv"))}
    assert float(rows["C"]["pearson_r"]) == pytest.approx(1.0, abs=1e-9)
    assert float(rows["C"]["slope"]) == pytest.approx(2.0, rel=1e-6)  # cost = force / 0.5
    assert int(rows["A"]["n"]) == 13  # the simulated scene joined its category
    from hoe_train.evaluation.sim2real import analyse, fill_costs, read_measurements

    expected = float(state_stability_cost(load_scenes(tmp_path / "scene.json")[0]).total[0])
    mine = analyse(fill_costs(read_measurements(tmp_path / "m.csv"), lambda r: expected))
    assert float(rows["A"]["pearson_r"]) == pytest.approx(mine.group("A").pearson_r, abs=1e-9)
    assert float(rows["A"]["pearson_r"]) < 0.9999  # the simulated row is off the line
    assert (out / "sim2real.png").stat().st_size > 1000
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,object_id,category,force_n,cost\nX,A1,A,1.0,\n")
    proc = _run("eval.py", tmp_path, "tables=[]", f"sim2real.measurements={bad}",
                f"out={tmp_path / 'bad'}", check=False)
    assert proc.returncode == 2 and "no cost and no 'state' column" in proc.stderr


@pytest.mark.slow
def test_a_training_ablation_without_its_run_is_reported_not_run(runs, tmp_path):
    import shutil

    plain = sorted(runs.glob("outputs/train/s2/*/checkpoints/last.ckpt"))[0].parent.parent
    shutil.copytree(plain, tmp_path / "outputs" / "train" / "s2" / plain.name)
    shutil.copytree(runs / "data", tmp_path / "data")
    out = tmp_path / "eval"
    proc = _run("eval.py", tmp_path, *TINY_EVAL, "tables=[3]", "ablations.rows=[no_lin,full]",
                f"out={out}")
    assert "table 3 no_lin: WARNING runs.no_lin=null: no finished stage-2 run trained with " \
        "losses.weights.penetration=0" in proc.stderr
    md = (out / "table3.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| w/o L_in"))
    assert "not run: train.py stage=2 losses.weights.penetration=0" in row
    assert row.count("| - ") == len(TABLE3_COLUMNS)  # every cell missing, none invented
    proc = _run("eval.py", tmp_path, *TINY_EVAL, "tables=[3]", "ablations.rows=[no_lin]",
                "ablations.require_runs=true", f"out={tmp_path / 'strict'}", check=False)
    assert proc.returncode == 2 and "runs.no_lin=null: no finished stage-2 run" in proc.stderr
