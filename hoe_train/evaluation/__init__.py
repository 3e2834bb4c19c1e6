"""Evaluation: ``sim2real`` (force against stability cost on data in the paper's CBF form,
Sec. 4 and Fig. 7: reader, Pearson / Spearman per category, fitted slopes, Markdown and CSV) and
``plots`` (the Fig. 7 scatter, per-sample metric histograms, the before/after refinement
scatter; matplotlib imported only when a figure is built)."""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "plots": [
            "histogram_figure", "improved_share", "plot_histograms", "plot_refinement",
            "plot_sim2real", "refinement_figure", "save_png", "sim2real_figure",
        ],
        "sim2real": [
            "CATEGORIES", "GroupStats", "Measurement", "MeasurementError", "Sim2RealResult",
            "analyse", "fill_costs", "read_measurements",
        ],
    },
)
