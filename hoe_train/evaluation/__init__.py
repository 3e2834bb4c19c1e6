"""Evaluation: ``sim2real`` (force against stability cost on data in the paper's CBF form,
Sec. 4 and Fig. 7: reader, Pearson / Spearman per category, fitted slopes, Markdown and CSV) and
``plots`` (the Fig. 7 scatter, per-sample metric histograms, the before/after refinement
scatter; matplotlib imported only when a figure is built)."""

from .plots import (
    histogram_figure,
    improved_share,
    plot_histograms,
    plot_refinement,
    plot_sim2real,
    refinement_figure,
    save_png,
    sim2real_figure,
)
from .sim2real import (
    CATEGORIES,
    GroupStats,
    Measurement,
    MeasurementError,
    Sim2RealResult,
    analyse,
    fill_costs,
    read_measurements,
)

__all__ = [
    "CATEGORIES",
    "GroupStats",
    "Measurement",
    "MeasurementError",
    "Sim2RealResult",
    "analyse",
    "fill_costs",
    "histogram_figure",
    "improved_share",
    "plot_histograms",
    "plot_refinement",
    "plot_sim2real",
    "read_measurements",
    "refinement_figure",
    "save_png",
    "sim2real_figure",
]
