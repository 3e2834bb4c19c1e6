"""Evaluation figures: Fig. 7 scatter, metric histograms, before/after refinement scatter."""

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from hoe_train.evaluation.plots import (
    histogram_figure,
    improved_share,
    plot_histograms,
    plot_refinement,
    plot_sim2real,
    refinement_figure,
    sim2real_figure,
)
from hoe_train.evaluation.sim2real import Measurement, analyse

SLOPES = {"A": 2.0, "C": 0.5, "E": 1.5, "F": 4.0}  # cost = slope * force + 0.1


def _result(extra_small=True):
    rng = np.random.default_rng(3)
    obj = {"A": "A0", "C": "C0", "E": "E0", "F": "F1"}
    rows = []
    for cat, a in SLOPES.items():
        force = rng.uniform(0.0, 3.0, 12)
        rows += [Measurement(f"{cat}{i}", obj[cat], cat, f, a * f + 0.1 + 0.01 * rng.random())
                 for i, f in enumerate(force)]
    if extra_small:  # two sphere scenes: plotted, not fitted
        rows += [Measurement("D0", "D0", "D", 1.0, 1.0), Measurement("D1", "D1", "D", 2.0, 3.0)]
    return analyse(rows)


def _png(path):
    assert path.is_file() and path.stat().st_size > 1000
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100
        # Not a blank canvas: more than a couple of distinct colours.
        assert len(np.unique(np.asarray(im.convert("RGB")).reshape(-1, 3), axis=0)) > 10
    assert not list(path.parent.glob(".*.tmp"))  # the temporary file was renamed away


def test_sim2real_scatter_one_line_per_fitted_category(tmp_path):
    res = _result()
    assert res.group("D").status == "insufficient"
    fig = sim2real_figure(res)
    ax = fig.axes[0]
    fits = [ln for ln in ax.get_lines() if ln.get_label().startswith("fit ")]
    assert sorted(ln.get_label() for ln in fits) == [f"fit {c}" for c in sorted(SLOPES)]
    assert len(ax.get_lines()) == len(SLOPES)  # no pooled line, no line for D
    for ln in fits:  # each line is the category's fit over its force range
        g = res.group(ln.get_label()[-1])
        x, y = ln.get_xdata(), ln.get_ydata()
        assert np.allclose(y, g.slope * x + g.intercept)
        assert g.slope == pytest.approx(SLOPES[g.group], abs=0.02)
    assert len(ax.collections) == len(SLOPES) + 1  # one scatter per category, D included
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("D (sphere)") and "no fit" in t for t in legend)
    assert ax.get_xlabel() == "measured balancing force [N]"
    out = plot_sim2real(res, tmp_path / "figs" / "fig7.png")
    assert out == tmp_path / "figs" / "fig7.png"
    _png(out)


def test_histograms(tmp_path):
    rng = np.random.default_rng(0)
    metrics = {"MPJPE root-relative [mm]": rng.gamma(4, 5, 200),
               "hand IoU [-]": rng.uniform(0.3, 0.9, (20, 10)),
               "stability cost C [-]": np.r_[rng.gamma(2, 1, 50), np.inf, np.nan]}
    fig = histogram_figure(metrics, columns=2)
    used = [ax for ax in fig.axes if ax.axison]
    assert [ax.get_xlabel() for ax in used] == list(metrics)
    assert used[1].get_title() == "n = 200"
    assert used[2].get_title() == "n = 50, 2 non-finite left out"
    counts = sum(p.get_height() for p in used[0].patches)
    assert counts == 200
    _png(plot_histograms(metrics, tmp_path / "hist.png"))
    with pytest.raises(ValueError, match=r"unit in brackets"):
        histogram_figure({"MPJPE": [1.0, 2.0]})
    with pytest.raises(ValueError, match=r"'a \[mm\]': no finite values"):
        histogram_figure({"a [mm]": [np.nan]})
    with pytest.raises(ValueError, match="non-empty"):
        histogram_figure({})


def test_refinement_scatter(tmp_path):
    before = np.array([1.0, 2.0, 3.0, 4.0, 5.0, np.inf])
    after = np.array([0.5, 2.5, 1.0, 4.0, 2.0, 1.0])  # 3 of 5 finite pairs lower, one tie
    assert improved_share(before, after) == (pytest.approx(0.6), 5)
    assert improved_share(before, after, lower_is_better=False)[0] == pytest.approx(0.2)
    fig = refinement_figure(before, after, name="max penetration [mm]")
    ax = fig.axes[0]
    assert ax.get_title().startswith("60.0 % of 5 samples improved")
    assert "1 left out" in ax.get_title()
    (diag,) = ax.get_lines()
    x, y = diag.get_xdata(), diag.get_ydata()
    assert np.array_equal(x, y) and x[0] == 0.5 and x[-1] == 5.0
    assert ax.collections[0].get_offsets().shape == (5, 2)
    log = refinement_figure(before, after, log=True)
    assert log.axes[0].get_xscale() == "log"
    _png(plot_refinement(before, after, tmp_path / "refine.png", name="cost C [-]"))
    with pytest.raises(ValueError, match="same number of samples"):
        refinement_figure([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="unit in brackets"):
        refinement_figure([1.0], [1.0], name="cost")
    with pytest.raises(ValueError, match=r"expected a \.png"):
        plot_refinement(before, after, tmp_path / "refine.jpg")


def test_import_is_light():
    # matplotlib, scipy and the mesh libraries load only when a figure or an analysis is made.
    code = ("import sys, hoe_train.evaluation; "
            "print(sorted(m for m in ('matplotlib', 'scipy.stats', 'trimesh', 'warp', 'mujoco') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
