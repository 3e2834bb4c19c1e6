"""Evaluation pieces: table formatting, run matching, estimates and their metrics."""

from __future__ import annotations

import csv
import io
import os

import numpy as np
import pytest
import yaml

from hoe_train.evaluation.tables import TABLE3_COLUMNS, Table, table1, table3


def test_table_cells_are_means_over_present_values_and_csv_has_counts():
    m = {"mpjpe_mm": np.array([10.0, 20.0, np.nan]), "miou_hand": np.array([0.5, 1.0, 0.75])}
    t = table1({"ds": {"network": m, "full": {"mpjpe_mm": np.array([np.nan] * 3)}}})
    md = t.to_markdown()
    row = next(line for line in md.splitlines() if line.startswith("| MPJPE_H abs."))
    assert row.split("|")[2].strip() == "15.00 (2/3)"  # (10 + 20) / 2 over 2 of 3 samples
    assert row.split("|")[3].strip() == "- (0/3)"  # no value at all
    iou = next(line for line in md.splitlines() if line.startswith("| mIoU_H"))
    assert iou.split("|")[2].strip() == "75.00"  # in percent, every sample: no n/N
    # a metric the column does not have at all is missing for each of its 3 samples
    assert iou.split("|")[3].strip() == "- (0/3)"
    rows = list(csv.DictReader(io.StringIO(t.to_csv())))
    got = next(r for r in rows if r["row"] == "mpjpe_mm" and r["column"] == "ds Ours†")
    assert (got["count"], got["missing"], float(got["median"])) == ("2", "1", 15.0)
    iou_full = next(r for r in rows if r["row"] == "miou_hand" and r["column"] == "ds Ours")
    assert (iou_full["count"], iou_full["missing"]) == ("0", "3")
    assert len(rows) == len(t.row_keys) * len(t.columns)


def test_table1_reports_no_absolute_error_without_a_known_camera():
    # A network's estimates: no camera-frame position known, so its absolute errors are NaN
    # (state_metrics); the rows of absolute errors go, the footer says why.
    nan = np.full(2, np.nan)
    m = {"mpjpe_mm": nan, "mpjpe_rr_mm": np.array([30.0, 50.0]), "mpvpe_object_mm": nan,
         "mpvpe_object_rr_mm": np.array([1.0, 3.0])}
    t = table1({"ds": {"network": m, "full": m}})
    assert "mpjpe_mm" not in t.row_keys and "mpvpe_object_mm" not in t.row_keys
    assert {"mpjpe_rr_mm", "mpvpe_object_rr_mm"} <= set(t.row_keys)
    md = t.to_markdown()
    assert "| MPJPE_H abs." not in md and "| MPVPE_O (mm)" not in md
    assert "No absolute (camera-frame) error is reported without a known camera" in md
    assert "MPJPE_H abs. and MPVPE_O left out" in md
    # one column with a known position keeps the row, the other column shows what it lacks
    known = dict(m, mpjpe_mm=np.array([5.0, np.nan]))
    t = table1({"ds": {"network": m, "full": known}})
    row = next(line for line in t.to_markdown().splitlines()
               if line.startswith("| MPJPE_H abs."))
    assert [c.strip() for c in row.split("|")[2:4]] == ["- (0/2)", "5.00 (1/2)"]


def test_plot_values_leave_out_metrics_without_a_value():
    from hoe_train.evaluation.tables import plot_values

    got = plot_values({"mpjpe_mm": np.full(2, np.nan), "miou_hand": np.array([0.5, np.nan]),
                       "displacement_mm": np.array([]), "not_a_metric": np.ones(2)})
    assert list(got) == ["mIoU_H [%]"]
    np.testing.assert_array_equal(got["mIoU_H [%]"], [50.0, np.nan])


def test_identical_rows_are_flagged_and_named():
    a = {"stability_cost": np.array([0.5, 1.5]), "displacement_mm": np.array([1.0, 3.0])}
    same = {"stability_cost": np.array([0.5, 1.5 + 1e-6]),  # the same to the printed 2 dp
            "displacement_mm": np.array([1.0, 3.0])}
    other = {"stability_cost": np.array([0.5, 1.7]), "displacement_mm": np.array([1.0, 3.0])}
    fewer = {"stability_cost": np.array([1.0, np.nan]),  # same mean, over fewer samples
             "displacement_mm": np.array([2.0, np.nan])}
    t = table3([("full", "Ours", "", a), ("k10", "K = 10", "refine.iterations=10", same),
                ("k5", "K = 5", "refine.iterations=5", other),
                ("dof45", "45 DoF", "refine.dof=45", fewer),
                ("no_lin", "w/o L_in", "not run: train.py ...", {}),
                ("scratch", "no pretraining", "not run: train.py ...", {})], "synthetic")
    assert t.identical_rows() == [["full", "k10"]]  # the not-run rows hold no value
    md = t.to_markdown()
    flagged = [line.split("|")[1].strip() for line in md.splitlines()
               if line.startswith("| ") and "≡" in line.split("|")[1]]
    assert flagged == ["Ours ≡", "K = 10 ≡"]
    assert '≡ identical rows: "Ours" = "K = 10" print the same in every column' in md
    row = next(line for line in md.splitlines() if line.startswith("| 45 DoF"))
    assert "1.00 (1/2)" in row  # n/N: the means agree with Ours' SC but not the count
    nr = next(line for line in md.splitlines() if line.startswith("| w/o L_in"))
    # Every column; N from the rows that ran: the same samples.
    assert nr.count("- (0/2)") == len(TABLE3_COLUMNS)
    rows = list(csv.DictReader(io.StringIO(t.to_csv())))
    got = next(r for r in rows if r["row"] == "no_lin")
    assert (got["count"], got["missing"], got["identical_to"]) == ("0", "2", "")
    assert {r["identical_to"] for r in rows if r["row"] == "full"} == {"k10"}


def test_table3_escapes_pipes_and_writes_atomically(tmp_path):
    m = {"stability_cost": np.array([0.5, 1.5]), "displacement_mm": np.array([1.0, 3.0])}
    t = table3([("dof45", "with |vartheta| = 48", "refine.dof=45", m),
                ("x", "a|b", "refine.without=[force]", m)], "synthetic")
    md = t.to_markdown()
    for line in md.splitlines():
        if line.startswith("| with"):  # every row has the header's number of cells
            assert line.replace("\\|", "").count("|") == md.splitlines()[2].count("|")
    paths = t.write(tmp_path)
    assert sorted(p.name for p in paths) == ["table3.csv", "table3.md"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert isinstance(t, Table) and "1.00" in md  # mean SC


def _fake_run(root, name, cfg, mtime):
    run = root / "train" / "s2" / name
    (run / "checkpoints").mkdir(parents=True)
    ckpt = run / "checkpoints" / "last.ckpt"
    ckpt.write_bytes(b"x")
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    os.utime(ckpt, (mtime, mtime))
    return ckpt


def test_find_run_matches_saved_overrides(tmp_path):
    from hoe_train.evaluation.run import EvalError, _checkpoint_of, find_run, override_matches

    plain = {"losses": {"weights": {"penetration": 0.1}}, "stage": {"init_from": "latest"}}
    no_lin = {"losses": {"weights": {"penetration": 0}}, "stage": {"init_from": "latest"}}
    scratch = {"losses": {"weights": {"penetration": 0.1}}, "stage": {"init_from": None}}
    a = _fake_run(tmp_path, "a", plain, 100)
    b = _fake_run(tmp_path, "b", no_lin, 200)
    c = _fake_run(tmp_path, "c", scratch, 300)
    assert override_matches(no_lin, ["losses.weights.penetration=0"])
    assert not override_matches(plain, ["losses.weights.penetration=0"])
    assert not override_matches(plain, ["no.such.key=1"])
    sets = [["losses.weights.penetration=0"], ["stage.init_from=null"]]
    assert find_run(tmp_path, [], sets)[0].checkpoint == a  # the newest run that is no ablation
    assert find_run(tmp_path, sets[0])[0].checkpoint == b
    assert find_run(tmp_path, sets[1])[0].checkpoint == c
    with pytest.raises(EvalError, match=r"runs.no_lin=.*not trained with"):
        _checkpoint_of(str(a), "runs.no_lin", tmp_path, sets[0], [])
    with pytest.raises(EvalError, match=r"runs.no_pretrain=null: no finished stage-2 run trained "
                                        r"with stage.init_from=null with a checkpoints/last.ckpt "
                                        r"under .*; train one with `python train.py stage=2 "
                                        r"stage.init_from=null` or give runs.no_pretrain=PATH"):
        _checkpoint_of(None, "runs.no_pretrain", tmp_path / "empty", sets[1], [])
    with pytest.raises(EvalError, match="expected KEY=VALUE"):
        override_matches(plain, ["nonsense"])


def test_checkpoint_latest_takes_the_last_finished_run_and_names_the_others(tmp_path, capsys):
    """eval.py checkpoint=latest: the run status.yaml says finished, not a later interrupted
    or failed one (named on stderr); none finished: an error naming what it looked for."""
    from hoe_train.evaluation.run import EvalError, _checkpoint_of
    from hoe_train.training.folders import write_status

    cfg = {"losses": {"weights": {"penetration": 0.1}}}
    done = _fake_run(tmp_path, "a", cfg, 100)
    write_status(done.parent.parent, "finished", global_step=9)
    cut = _fake_run(tmp_path, "b", cfg, 200)
    write_status(cut.parent.parent, "interrupted", global_step=4)
    broken = _fake_run(tmp_path, "c", cfg, 300)
    write_status(broken.parent.parent, "failed", global_step=2)
    assert _checkpoint_of("latest", "checkpoint", tmp_path, [], []) == done
    err = capsys.readouterr().err
    assert "WARNING checkpoint=latest: " in err and f"{cut.parent.parent} (interrupted at step " \
        "4)" in err and f"{broken.parent.parent} (failed at step 2)" in err
    write_status(done.parent.parent, "running", global_step=9)
    with pytest.raises(EvalError, match=r"checkpoint=latest: no finished stage-2 run with a "
                                        r"checkpoints/last.ckpt under .*; not finished: .*"
                                        r"\(running at step 9\).*; finish it with `python "
                                        r"train.py stage=2 resume=.*/c/checkpoints/last.ckpt`"):
        _checkpoint_of("latest", "checkpoint", tmp_path, [], [])


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    from hoe_train.data.default import ensure_synthetic
    from hoe_train.data.shards import CanonicalDataset
    from hoe_train.evaluation.estimates import load_samples

    root = ensure_synthetic(tmp_path_factory.mktemp("evalset"), 3, 77, hand_only=0.0,
                            object_only=0.0, progress=False)
    return load_samples(CanonicalDataset(root))


def test_ground_truth_estimates_reproduce_the_stored_ellipsoids(samples):
    from hoe_train.evaluation.estimates import gt_estimates, state_of

    gt = gt_estimates(samples)
    assert gt.ok.all()
    st = state_of(gt)
    for i, s in enumerate(samples):
        np.testing.assert_allclose(st.centres[i].numpy(), s["centres"], atol=2e-6)
        np.testing.assert_allclose(st.radii[i].numpy(), s["radii"], rtol=1e-5)
        np.testing.assert_allclose(st.rotations[i].numpy(), s["rotations"], atol=2e-5)


def test_state_of_poses_the_hand_with_the_estimates_template(samples):
    # A bundle's template travels with its estimates: a hand template twice the default size
    # gives twice the radii (beta scales the template's radii) and the same object.
    import dataclasses

    from hoe_train.evaluation.estimates import gt_estimates, state_of
    from hoe_train.hand.template import default_template

    est = gt_estimates(samples)
    t = default_template()
    big = dataclasses.replace(est, template=dataclasses.replace(t, radii=2 * t.radii))
    a, b = state_of(est), state_of(big)
    ok = est.ok
    assert ok.any()
    assert np.allclose(b.radii[ok, 1:].numpy(), 2 * a.radii[ok, 1:].numpy())
    assert np.allclose(b.radii[ok, 0].numpy(), a.radii[ok, 0].numpy())


def test_state_metrics_of_the_ground_truth(samples):
    from hoe_train.evaluation.estimates import gt_estimates, state_metrics

    gt = gt_estimates(samples)
    m = state_metrics(gt, samples, gt)
    np.testing.assert_allclose(m["mpjpe_mm"], 0, atol=1e-9)
    np.testing.assert_allclose(m["mpvpe_object_mm"], 0, atol=1e-3)
    # The images' hands are the 16 ellipsoids; the metric projects the smoothed hull mesh,
    # which covers a little more (see hoe_train.metrics.pose), so the IoU is high, not 1.
    assert (m["miou_hand"] > 0.85).all()
    # The object's IoU falls where that larger hand hides more of it (a grasp may hide most
    # of the object): every object pixel the metric loses lies under its hand, or on the
    # object's one-pixel rim (the two rasterisations' edges differ by a pixel at most).
    from scipy.ndimage import binary_erosion

    from hoe_train.evaluation.estimates import state_of
    from hoe_train.evaluation.simulate import posed_object_mesh
    from hoe_train.metrics.pose import state_masks

    K = np.stack([s["K"] for s in samples]).astype(np.float32)
    meshes = [posed_object_mesh(s, gt, i, gt, True) for i, s in enumerate(samples)]
    hand, obj = state_masks(state_of(gt), K, segments=32, object_meshes=meshes)
    for i, s in enumerate(samples):
        truth = s["object_mask"]
        rim = truth & ~binary_erosion(truth)
        assert not (truth & ~obj[i] & ~hand[i] & ~rim).any(), i
        assert m["miou_object"][i] > 0 and (obj[i] & ~truth & ~rim).sum() <= rim.sum()


def test_absolute_errors_need_a_known_camera_frame_position(samples):
    """A network-like estimate: the ground truth moved 7 m along the camera axis with its
    object (a collapsed 2D estimate's weak-perspective depth). Its position is not known, so
    the absolute errors are NaN; the root-relative ones see a perfect estimate."""
    import dataclasses

    from hoe_train.evaluation.estimates import gt_estimates, state_metrics

    gt = gt_estimates(samples)
    shift = np.array([0.0, 0.0, 7.0])
    far = dataclasses.replace(gt, palm=gt.palm + shift, object_centre=gt.object_centre + shift,
                              joints=gt.joints + shift, absolute=None)
    assert gt.known_position().all() and not far.known_position().any()
    m = state_metrics(far, samples, gt)
    assert np.isnan(m["mpjpe_mm"]).all() and np.isnan(m["mpvpe_object_mm"]).all()
    # float64 of positions ~7 m: rounding ~1e-15 m, far below the 1e-9 mm asked. The ground
    # truth's own MPVPE_O is not exactly 0 (the mesh rides on the float32 ellipsoid, ~1e-6 mm),
    # and the shifted estimate's root-relative one is that same number.
    own = state_metrics(gt, samples, gt)
    np.testing.assert_allclose(m["mpjpe_rr_mm"], 0, atol=1e-9)
    np.testing.assert_allclose(m["mpvpe_object_rr_mm"], own["mpvpe_object_mm"], atol=1e-9)
    np.testing.assert_allclose(own["mpvpe_object_rr_mm"], own["mpvpe_object_mm"], atol=1e-9)
    assert (own["mpvpe_object_mm"] < 1e-3).all()


def test_object_meshes_make_the_masks_of_the_renderer(samples):
    """With the hand as its ellipsoids and the object as its posed reference mesh, the masks
    are those the dataset was rendered with: the depth merge of two casts is exact."""
    from hoe_train.evaluation.estimates import gt_estimates, state_of
    from hoe_train.evaluation.simulate import posed_object_mesh
    from hoe_train.metrics.pose import mask_iou, state_masks

    gt = gt_estimates(samples)
    meshes = [posed_object_mesh(s, gt, i, gt, True) for i, s in enumerate(samples)]
    assert all(m is not None for m in meshes)
    K = np.stack([s["K"] for s in samples])
    hand, obj = state_masks(state_of(gt), K, hand="ellipsoids", object_meshes=meshes)
    assert (mask_iou(hand, np.stack([s["hand_mask"] for s in samples])) > 0.98).all()
    assert (mask_iou(obj, np.stack([s["object_mask"] for s in samples])) > 0.98).all()
    with pytest.raises(ValueError, match="object_meshes must hold B = 3"):
        state_masks(state_of(gt), K, object_meshes=meshes[:2])


def test_refined_estimate_is_placed_where_the_sampler_scored_it(samples):
    """The refined pose rebuilt as an estimate (camera frame, object left where it was) and
    simulated again scores what the sampler reported: the two placements agree."""
    import dataclasses

    from hoe_train.evaluation.estimates import gt_estimates, refine_estimates
    from hoe_train.evaluation.simulate import contact_metrics, scenes_of
    from hoe_train.refine.config import RefineConfig

    gt = gt_estimates(samples)
    # Pull the hand 2 cm back along the camera axis: the object drops, the sampler has work.
    away = dataclasses.replace(gt, palm=gt.palm + np.array([0.0, 0.0, 0.02]))
    # The metric SC is Eq. 6 as published, so the sampler scores in that form here.
    settings = RefineConfig(iterations=3, samples=24, steps=120, seed=3, backend="mujoco",
                            cost="paper")
    scenes, skipped = scenes_of(away, samples, settings, gt=gt)
    assert not skipped
    ref = refine_estimates(away, scenes, settings)
    moved = np.abs(ref.palm - away.palm).max(1) > 1e-6
    assert moved.any(), "the sampler kept every estimate: the test would check nothing"
    again, _ = scenes_of(ref, samples, settings, gt=gt)
    m = contact_metrics(ref, samples, again, gt=gt)
    # The sampler's hand-pose and hand-translation terms are distances from the estimate it
    # started from; the refined state scored on its own has none. Every other term must agree.
    own = ref.cost_after - ref.terms_after["hand_pose"] - ref.terms_after["hand_translation"]
    np.testing.assert_allclose(m["stability_cost"], own, rtol=1e-6, atol=1e-6)
    # Never worse than the estimate, unless the estimate let the object go and the result holds
    # it (a held sample wins over any that did not hold, whatever it costs).
    switched = ref.held_after & ~ref.held_before
    assert ((ref.cost_after <= ref.cost_before + 1e-9) | switched).all()
    assert (ref.held_after | ~ref.held_before).all()  # a held estimate stays held


def test_table2_shows_both_displacements_and_hasson_without_pybullet_as_not_computed(
        samples, monkeypatch, capsys):
    """Disp. (T=120) and Disp. (Hasson) side by side on the ground truth; without pybullet the
    Hasson row stays, every cell counted missing, and the log says why once."""
    import dataclasses
    import sys

    from hoe_train.evaluation.estimates import gt_estimates
    from hoe_train.evaluation.run import hasson_ready
    from hoe_train.evaluation.simulate import contact_metrics, scenes_of
    from hoe_train.evaluation.tables import table2
    from hoe_train.refine.config import RefineConfig

    gt = gt_estimates(samples)
    metric = dataclasses.replace(RefineConfig(), links="ellipsoid", dof=gt.dof)
    scenes, skipped = scenes_of(gt, samples, metric, gt=gt, is_gt=True)
    assert not skipped
    kw = {"gt": gt, "is_gt": True, "segments": 16}

    def cells(m):
        t = table2({"ds": {"gt": m, "refined": m}})
        rows = {r["row"]: r for r in csv.DictReader(io.StringIO(t.to_csv()))
                if r["column"] == "ds GT."}
        return t.to_markdown(), rows

    assert hasson_ready()
    m = contact_metrics(gt, samples, scenes, **kw)
    assert np.isfinite(m["displacement_mm"]).all()
    assert np.isfinite(m["displacement_hasson_mm"]).all()
    assert not np.array_equal(m["displacement_mm"], m["displacement_hasson_mm"])
    md, rows = cells(m)
    assert "| Disp. (T=120) (mm) ↓ |" in md and "| Disp. (Hasson) (mm) ↓ |" in md
    assert rows["displacement_mm"]["count"] == rows["displacement_hasson_mm"]["count"] == "3"

    monkeypatch.setitem(sys.modules, "pybullet", None)  # import pybullet -> ImportError
    capsys.readouterr()
    assert not hasson_ready()
    said = capsys.readouterr().err
    assert said.count("Disp. (Hasson) needs pybullet: pip install -e .[hasson]") == 1
    with pytest.raises(ImportError, match=r"pip install -e \.\[hasson\]"):
        contact_metrics(gt, samples, scenes, **kw)
    off = contact_metrics(gt, samples, scenes, hasson=False, **kw)
    np.testing.assert_array_equal(off["displacement_mm"], m["displacement_mm"])
    md, rows = cells(off)
    assert rows["displacement_hasson_mm"]["count"] == "0"
    assert rows["displacement_hasson_mm"]["missing"] == "3"
    row = next(line for line in md.splitlines() if line.startswith("| Disp. (Hasson)"))
    assert row.split("|")[2].strip() == "- (0/3)"  # not computed: n = 0 of N = 3


def test_refine_config_names_the_bad_key():
    from hoe_train.refine.config import RefineConfig

    with pytest.raises(ValueError, match=r"refine.dof=7: expected 20 or 45"):
        RefineConfig(dof=7)
    with pytest.raises(ValueError, match=r"unknown terms \['grip'\]"):
        RefineConfig(without=("grip",))
    with pytest.raises(ValueError, match=r"unknown keys \['speed'\]"):
        RefineConfig.from_mapping({"speed": 1})
