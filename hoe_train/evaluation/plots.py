"""Evaluation figures: the sim-to-real scatter (paper Fig. 7), per-sample metric histograms and
the before/after refinement scatter.

Each ``*_figure`` builds a :class:`matplotlib.figure.Figure` on the Agg canvas (no pyplot, so no
global state or display backend) and returns it, for inspection or notebooks; each ``plot_*``
builds the same figure and writes it with :func:`save_png` (a temporary file in the target folder,
renamed into place: an interrupted run leaves no partial PNG), returning the path. matplotlib is
imported only when a figure is built.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..atomic import atomic_open
from .sim2real import CATEGORIES, Sim2RealResult

__all__ = [
    "COST_LABEL",
    "histogram_figure",
    "improved_share",
    "plot_histograms",
    "plot_refinement",
    "plot_sim2real",
    "refinement_figure",
    "save_png",
    "sim2real_figure",
]

_UNIT = re.compile(r"\[[^\[\]]+\]")  # "MPJPE [mm]", "mIoU [-]"
# C_S sums metres and radians as the paper does, C_R is unitless (hoe_train.refine.cost).
COST_LABEL = "stability cost C, Eqs. 5-6 [m + rad + 1]"
_AXIS_LABEL = {"force": "measured balancing force [N]", "cost": COST_LABEL}


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (temporary file, then rename); the path."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: expected a .png path")
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png")
    return path


def sim2real_figure(result: Sim2RealResult):
    """Fig. 7: per category the scenes (x: balancing force [N], y: stability cost, or swapped
    as in ``result``) in one colour each, and its least-squares line over the category's x range.

    Categories without a fit ("insufficient" or "degenerate") show their points only and say so
    in the legend. Exactly one line per fitted category, labelled ``fit <category>``; the pooled
    fit is not drawn (the paper's point is that the slopes differ by shape).
    """
    if not isinstance(result, Sim2RealResult):
        raise ValueError(f"result must be a Sim2RealResult, got {type(result).__name__}")
    if not result.measurements:
        raise ValueError("result holds no measurements to plot (build it with analyse())")
    fig = _figure(6.4, 4.8)
    ax = fig.add_subplot()
    from matplotlib import colormaps

    colours = colormaps["tab10"].colors
    for g in (g for g in result.groups if g.group != "all"):
        rows = [r for r in result.measurements if r.category == g.group]
        x = np.array([getattr(r, result.x) for r in rows])
        y = np.array([getattr(r, result.y) for r in rows])
        colour = colours[CATEGORIES.index(g.group)]  # one colour per letter, in every figure
        if g.status == "ok":
            label = f"{g.group} ({g.shape}): r = {g.pearson_r:.2f}, n = {g.n}"
        else:
            label = f"{g.group} ({g.shape}): n = {g.n}, no fit ({g.status})"
        ax.scatter(x, y, s=18, color=colour, alpha=0.8, label=label)
        if g.status == "ok":
            xs = np.array([x.min(), x.max()])
            ax.plot(xs, g.slope * xs + g.intercept, color=colour, lw=1.5, label=f"fit {g.group}")
    ax.set_xlabel(_AXIS_LABEL[result.x])
    ax.set_ylabel(_AXIS_LABEL[result.y])
    pooled = result.group("all")
    title = "Sim-to-real correlation per category"
    if pooled.status == "ok":
        title += (f" (all: Pearson {pooled.pearson_r:.2f}, Spearman {pooled.spearman_rho:.2f}, "
                  f"n = {pooled.n})")
    ax.set_title(title, fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    keep = [(h, lab) for h, lab in zip(handles, labels, strict=True)
            if not lab.startswith("fit ")]
    ax.legend(*zip(*keep, strict=True), fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return fig


def plot_sim2real(result: Sim2RealResult, path) -> Path:
    """:func:`sim2real_figure` written to ``path`` (.png); the path."""
    return save_png(sim2real_figure(result), path)


def _values(name, values) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"metric {name!r}: values must be numbers") from None
    return v


def histogram_figure(metrics: Mapping[str, object], *, bins: int = 30, columns: int = 3):
    """Per-sample histograms, one panel per metric, with the mean and median marked.

    metrics: name -> values (any shape, flattened); the name is the axis label and must carry
    its unit in brackets ("MPJPE root-relative [mm]", "hand IoU [-]"). Non-finite values (a
    failed rollout's inf cost) are left out and counted in the panel title.
    """
    if not isinstance(metrics, Mapping) or not metrics:
        raise ValueError("metrics must be a non-empty mapping name -> values")
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ValueError(f"bins must be a positive int, got {bins!r}")
    if isinstance(columns, bool) or not isinstance(columns, int) or columns < 1:
        raise ValueError(f"columns must be a positive int, got {columns!r}")
    data = {}
    for name, values in metrics.items():
        if not isinstance(name, str) or not _UNIT.search(name):
            raise ValueError(f"metric name {name!r} must carry a unit in brackets, e.g. "
                             f"'MPJPE [mm]' or 'IoU [-]'")
        v = _values(name, values)
        finite = v[np.isfinite(v)]
        if finite.size == 0:
            raise ValueError(f"metric {name!r}: no finite values (of {v.size})")
        data[name] = (finite, v.size - finite.size)
    cols = min(columns, len(data))
    rows = math.ceil(len(data) / cols)
    fig = _figure(3.6 * cols, 2.9 * rows)
    axes = fig.subplots(rows, cols, squeeze=False).reshape(-1)
    for ax, (name, (v, dropped)) in zip(axes, data.items(), strict=False):
        ax.hist(v, bins=bins, color="tab:blue", alpha=0.8)
        ax.axvline(float(np.mean(v)), color="tab:red", lw=1.2, label=f"mean {np.mean(v):.3g}")
        ax.axvline(float(np.median(v)), color="tab:green", lw=1.2, ls="--",
                   label=f"median {np.median(v):.3g}")
        ax.set_xlabel(name)
        ax.set_ylabel("samples")
        title = f"n = {v.size}" + (f", {dropped} non-finite left out" if dropped else "")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes[len(data):]:
        ax.set_axis_off()
    return fig


def plot_histograms(metrics: Mapping[str, object], path, *, bins: int = 30,
                    columns: int = 3) -> Path:
    """:func:`histogram_figure` written to ``path`` (.png); the path."""
    return save_png(histogram_figure(metrics, bins=bins, columns=columns), path)


def improved_share(before, after, *, lower_is_better: bool = True) -> tuple[float, int]:
    """Share of samples whose metric strictly improved, and the number of finite pairs."""
    b, a = _pairs(before, after)
    better = a < b if lower_is_better else a > b
    return (float(np.mean(better)) if b.size else math.nan), int(b.size)


def _pairs(before, after) -> tuple[np.ndarray, np.ndarray]:
    b, a = _values("before", before), _values("after", after)
    if b.shape != a.shape:
        raise ValueError(f"before and after must have the same number of samples, got "
                         f"{b.size} and {a.size}")
    ok = np.isfinite(b) & np.isfinite(a)
    return b[ok], a[ok]


def refinement_figure(before, after, *, name: str = COST_LABEL,
                      lower_is_better: bool = True, log: bool = False):
    """Per sample the metric before (x) and after (y) refinement, the y = x line, and the share
    of samples improved (strictly lower, or higher with ``lower_is_better=False``) in the title.

    before, after: (N,) values of one metric per sample; name: its label with its unit in
    brackets. Pairs with a non-finite value are left out and counted in the title. log: both
    axes logarithmic (costs spanning decades); non-positive pairs are then left out too.
    """
    if not isinstance(name, str) or not _UNIT.search(name):
        raise ValueError(f"name {name!r} must carry a unit in brackets, e.g. 'MPJPE [mm]'")
    total = _values("before", before).size
    b, a = _pairs(before, after)
    if log:
        pos = (b > 0) & (a > 0)
        b, a = b[pos], a[pos]
    dropped = total - b.size
    if b.size == 0:
        raise ValueError(f"{name}: no sample with finite{' positive' if log else ''} values "
                         f"before and after")
    share = float(np.mean(a < b if lower_is_better else a > b))  # ties: not improved
    fig = _figure(5.0, 5.0)
    ax = fig.add_subplot()
    ax.scatter(b, a, s=14, alpha=0.7, color="tab:blue")
    lo, hi = float(min(b.min(), a.min())), float(max(b.max(), a.max()))
    if hi == lo:
        lo, hi = (lo / 2, hi * 2) if log else (lo - 1, hi + 1)
    ax.plot([lo, hi], [lo, hi], color="k", lw=1, ls="--", label="y = x (no change)")
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(f"{name}, before refinement")
    ax.set_ylabel(f"{name}, after refinement")
    ax.set_aspect("equal", adjustable="datalim")
    title = f"{100 * share:.1f} % of {b.size} samples improved"
    if dropped:
        title += f" ({dropped} left out: non-finite{' or non-positive' if log else ''})"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def plot_refinement(before, after, path, *, name: str = COST_LABEL,
                    lower_is_better: bool = True, log: bool = False) -> Path:
    """:func:`refinement_figure` written to ``path`` (.png); the path."""
    fig = refinement_figure(before, after, name=name, lower_is_better=lower_is_better, log=log)
    return save_png(fig, path)
