"""The paper's tables from per-sample metrics, written as Markdown and CSV.

- Table 1 (state estimation, paper Table 1): per dataset the network alone ("Ours†") and the
  full pipeline ("Ours", network + stability-driven refinement); rows mIoU_H, MPJPE_H (absolute
  and root-relative), mIoU_O, MPVPE_O, Max Pene., Inter. (exact and Hasson's voxels).
- Table 2 (contact quality, paper Table 2): per dataset the ground truth ("GT.") and the ground
  truth refined ("Ours‡", optimisation only); rows Max Pene., Inter., Disp. (T=120),
  Disp. (Hasson), SC.
- Table 3 (ablations, paper Table 3): one row per named configuration with the override that
  reproduces it; columns Inter., Disp. (T=120), Disp. (Hasson), SC. (and Max Pene.).

Two displacements with Hasson's name: "Disp. (T=120)" on the sampler's engine as the seed paper
runs it (:func:`~hoe_train.metrics.simulation.simulation_displacement`) and "Disp. (Hasson)",
obman_train's own protocol (:func:`~hoe_train.metrics.hasson.hasson_displacement`).

Every cell is the mean over the samples that have the value, shown with ``(n/N)`` where only n
of the N samples it should cover have one (``- (0/N)``: none); the CSV (long form: one line per
table, column, row) also holds the median, the count n and the missing count N - n, so nothing
is averaged silently over a different set of samples. Rows whose cells all print the same as
another row's (same values to the printed precision, same n) are flagged ``≡`` and named in the
footer (the CSV's ``identical_to``): they usually mean a setting changed nothing, or every
sample failed the same way.
Absolute (camera-frame) errors are reported only for estimates whose camera-frame position is
known (:meth:`~hoe_train.evaluation.estimates.Estimates.known_position`); a row of them with no
value in any column is left out, and the footer says so.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math

import numpy as np

from ..atomic import write_text
from ..metrics.pose import summarise

__all__ = ["METRICS", "Table", "table1", "table2", "table3", "plot_name", "plot_values"]

# key -> (label, unit, scale to the table's unit, better)
METRICS: dict[str, tuple[str, str, float, str]] = {
    "miou_hand": ("mIoU_H", "%", 100.0, "up"),
    "mpjpe_mm": ("MPJPE_H abs.", "mm", 1.0, "down"),
    "mpjpe_rr_mm": ("MPJPE_H root-rel.", "mm", 1.0, "down"),
    "miou_object": ("mIoU_O", "%", 100.0, "up"),
    "mpvpe_object_mm": ("MPVPE_O", "mm", 1.0, "down"),
    "mpvpe_object_rr_mm": ("MPVPE_O root-rel.", "mm", 1.0, "down"),
    "max_penetration_mm": ("Max Pene.", "mm", 1.0, "down"),
    "intersection_volume_cm3": ("Inter.", "cm3", 1.0, "down"),
    "intersection_volume_hasson_cm3": ("Inter. (Hasson voxels)", "cm3", 1.0, "down"),
    "displacement_mm": ("Disp. (T=120)", "mm", 1.0, "down"),
    "displacement_hasson_mm": ("Disp. (Hasson)", "mm", 1.0, "down"),
    "stability_cost": ("SC.", "", 1.0, "down"),
}
TABLE1_ROWS = ("miou_hand", "mpjpe_mm", "mpjpe_rr_mm", "miou_object", "mpvpe_object_mm",
               "mpvpe_object_rr_mm", "max_penetration_mm", "intersection_volume_cm3",
               "intersection_volume_hasson_cm3")
# Errors of camera-frame positions: only for estimates whose position is known.
ABSOLUTE_KEYS = ("mpjpe_mm", "mpvpe_object_mm")
IDENTICAL = "≡"  # the flag of a row that prints the same as another
TABLE2_ROWS = ("max_penetration_mm", "intersection_volume_cm3", "intersection_volume_hasson_cm3",
               "displacement_mm", "displacement_hasson_mm", "stability_cost")
TABLE3_COLUMNS = ("intersection_volume_cm3", "displacement_mm", "displacement_hasson_mm",
                  "stability_cost", "max_penetration_mm")


def plot_name(key: str) -> str:
    """The per-sample plots' name of a metric: its label with the unit in brackets."""
    label, unit, _, _ = METRICS[key]
    return f"{label} [{unit or '-'}]"


def plot_values(metrics: dict) -> dict:
    """``{plot_name: values in the table's unit}`` of the known metrics of ``metrics`` that
    have a value (a metric no sample has, e.g. an absolute error without a known camera, has
    nothing to plot; its table cells say so)."""
    out = {k: np.asarray(v, dtype=np.float64) for k, v in metrics.items() if k in METRICS}
    return {plot_name(k): v * METRICS[k][2] for k, v in out.items() if np.isfinite(v).any()}


def _label(key: str) -> str:
    label, unit, _, better = METRICS[key]
    arrow = "↑" if better == "up" else "↓"
    return f"{label} ({unit}) {arrow}" if unit else f"{label} {arrow}"


@dataclasses.dataclass
class Cell:
    """One table entry: the summary of a metric over samples, in the table's unit; count: the
    samples with a value (n), missing: those the cell should cover without one (N - n)."""

    mean: float
    median: float
    count: int
    missing: int

    @classmethod
    def of(cls, key: str, values, expected: int = 0) -> Cell:
        """The summary of ``values`` (per sample, NaN where missing) of metric ``key``, which
        should cover ``expected`` samples (at least as many as ``values`` holds)."""
        s = summarise(np.asarray(values, dtype=np.float64) * METRICS[key][2])
        return cls(s.mean, s.median, s.count, max(s.count + s.missing, expected) - s.count)

    def text(self) -> str:
        """The mean to 2 decimals, with (n/N) where n < N; "-" without a value."""
        n, total = self.count, self.count + self.missing
        mean = f"{self.mean:.2f}" if n and math.isfinite(self.mean) else "-"
        return mean if n == total else f"{mean} ({n}/{total})"


@dataclasses.dataclass
class Table:
    """A titled grid: ``rows`` (labels), ``columns`` (labels), ``cells[row][column]`` and an
    optional per-row note (Table 3's reproducing override)."""

    name: str
    title: str
    row_keys: list[str]
    row_labels: list[str]
    columns: list[str]
    cells: dict[str, dict[str, Cell]]
    notes: dict[str, str] = dataclasses.field(default_factory=dict)
    note_header: str = "reproduce with"
    footer: str = ""

    def identical_rows(self) -> list[list[str]]:
        """Groups (row keys, in order) of two or more rows whose cells all print the same:
        the same means to the printed precision over the same n. Rows without any value are
        not compared."""
        groups: dict[tuple, list[str]] = {}
        for key in self.row_keys:
            cells = [self.cells[key][c] for c in self.columns]
            if any(c.count for c in cells):
                groups.setdefault(tuple(c.text() for c in cells), []).append(key)
        return [g for g in groups.values() if len(g) > 1]

    def to_markdown(self) -> str:
        esc = lambda t: str(t).replace("|", "\\|")  # noqa: E731 - a pipe would split a cell
        same = self.identical_rows()
        flagged = {k for g in same for k in g}
        label_of = dict(zip(self.row_keys, self.row_labels, strict=True))
        head = ["", *map(esc, self.columns)] + ([self.note_header] if self.notes else [])
        lines = [f"**{self.title}**", "", "| " + " | ".join(head) + " |",
                 "|" + "|".join(["---"] + ["---:"] * len(self.columns)
                                + (["---"] if self.notes else [])) + "|"]
        for key, label in zip(self.row_keys, self.row_labels, strict=True):
            flag = f" {IDENTICAL}" if key in flagged else ""
            row = [esc(label) + flag] + [self.cells[key][c].text() for c in self.columns]
            if self.notes:
                row.append(f"`{esc(self.notes[key])}`" if self.notes.get(key) else "")
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", "Means over the samples with a value; (n/N): only n of the cell's N "
                      "samples have one. The CSV has medians and counts per cell."]
        for group in same:
            names = " = ".join(f'"{esc(label_of[k])}"' for k in group)
            lines += ["", f"{IDENTICAL} identical rows: {names} print the same in every "
                          "column (same means over the same n); usually a setting that changed "
                          "nothing, or samples that all failed alike."]
        if self.footer:
            lines += ["", self.footer]
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["table", "row", "row_label", "column", "mean", "median", "count", "missing",
                    "note", "identical_to"])
        same = {k: " ".join(x for x in g if x != k) for g in self.identical_rows() for k in g}
        for key, label in zip(self.row_keys, self.row_labels, strict=True):
            for col in self.columns:
                c = self.cells[key][col]
                w.writerow([self.name, key, label, col, format(c.mean, ".10g"),
                            format(c.median, ".10g"), c.count, c.missing,
                            self.notes.get(key, ""), same.get(key, "")])
        return buf.getvalue()

    def write(self, folder) -> tuple:
        """Write ``<name>.md`` and ``<name>.csv`` into ``folder`` atomically; returns paths."""
        from pathlib import Path

        folder = Path(folder)
        return (write_text(folder / f"{self.name}.md", self.to_markdown()),
                write_text(folder / f"{self.name}.csv", self.to_csv()))


def _samples(metrics: dict) -> int:
    """N of a set of per-sample metrics: the length of its arrays (0 without any)."""
    return max((np.size(v) for k, v in metrics.items() if k in METRICS), default=0)


def _metric_table(name: str, title: str, keys, columns: dict[str, dict], footer: str) -> Table:
    cells = {k: {c: Cell.of(k, m.get(k, []), _samples(m)) for c, m in columns.items()}
             for k in keys}
    dropped = [k for k in keys if k in ABSOLUTE_KEYS
               and not any(cell.count for cell in cells[k].values())]
    keys = [k for k in keys if k not in dropped]
    if dropped:
        footer += (" No absolute (camera-frame) error is reported without a known camera: "
                   f"{' and '.join(METRICS[k][0] for k in dropped)} left out, as no "
                   "estimate here has a known camera-frame position (a network's palm depth "
                   "is inferred from its fitted weak-perspective scale); the root-relative "
                   "rows remain.")
    return Table(name, title, list(keys), [_label(k) for k in keys], list(columns),
                 {k: cells[k] for k in keys}, footer=footer)


def table1(per_dataset: dict[str, dict[str, dict]]) -> Table:
    """Table 1 from ``{dataset: {"network": metrics, "full": metrics}}`` (metrics: key ->
    per-sample array, see :data:`METRICS`)."""
    columns = {}
    for ds, runs in per_dataset.items():
        columns[f"{ds} Ours†"] = runs["network"]
        if "full" in runs:
            columns[f"{ds} Ours"] = runs["full"]
    return _metric_table("table1", "Table 1: hand-object state estimation", TABLE1_ROWS,
                         columns, "Ours†: the network alone; Ours: network + stability-driven "
                         "refinement. abs.: camera frame, only where the estimate's position "
                         "is known; root-rel.: relative to the hand's wrist.")


def table2(per_dataset: dict[str, dict[str, dict]]) -> Table:
    """Table 2 from ``{dataset: {"gt": metrics, "refined": metrics}}``."""
    columns = {}
    for ds, runs in per_dataset.items():
        columns[f"{ds} GT."] = runs["gt"]
        columns[f"{ds} Ours‡"] = runs["refined"]
    return _metric_table("table2", "Table 2: hand-object contact quality", TABLE2_ROWS,
                         columns, "GT.: the annotated states; Ours‡: the same refined "
                         "(optimisation only). SC.: the stability cost C (Eqs. 5-6, every "
                         "term) and Disp. (T=120): Hasson's simulation displacement, both on "
                         "the sampler's engine with T = 120 and the object's own mass and "
                         "friction; Disp. (Hasson): obman_train's protocol (PyBullet, 35 "
                         "steps, static hand mesh, 1 kg, friction 3).")


def table3(rows: list[tuple[str, str, str, dict]], dataset: str) -> Table:
    """Table 3 from ``[(key, label, override, metrics), ...]`` on ``dataset``."""
    cols = [_label(k) for k in TABLE3_COLUMNS]
    n = max((_samples(m) for *_, m in rows), default=0)  # every row refines the same samples
    cells = {key: {c: Cell.of(k, m.get(k, []), n) for c, k in zip(cols, TABLE3_COLUMNS,
                                                                    strict=True)}
             for key, _, _, m in rows}
    return Table("table3", f"Table 3: ablations on {dataset}", [r[0] for r in rows],
                 [r[1] for r in rows], cols, cells, notes={r[0]: r[2] for r in rows},
                 footer="Each row refines the network's estimates of the same samples; SC. "
                        "and Disp. (T=120) always use the full cost and T = 120, and Disp. "
                        "(Hasson) obman_train's protocol, whatever the row optimised.")
