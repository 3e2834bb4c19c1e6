"""Sim-to-real analysis on data in the paper's CBF form (Sec. 4 "Sim-to-Real Correlation", Fig. 7).

Per real scene the CBF dataset records the magnitude of the extra balancing force [N] that a
dynamometer applied to keep the object still (supplementary Sec. 1, the mean of 5 repeats), and
the object's category A..F (cones, prisms, cubes, spheres, disks, columns). The reconstructed
scene is simulated with the measured mass and friction and scored by the stability cost C
(paper Eqs. 5-6, :mod:`hoe_train.refine.cost`). Fig. 7 plots C against the force per category.

Measurement files (CSV with a header row, or JSON):

- ``scene_id`` (unique string), ``object_id`` (e.g. ``C0``; a CBF id fixes the category),
- ``category`` (``A``..``F``; may be empty or absent for CBF object ids, must match them),
- ``force_n``: the measured balancing force magnitude [N], finite and >= 0,
- ``cost`` (optional, finite and >= 0): the stability cost of the reconstructed scene. Leave it
  out or empty and fill it with :func:`fill_costs` from any other column (e.g. a ``state`` path to
  a ``hoe-refine`` JSON): every other column is kept per row in ``Measurement.extra``.

JSON: a list of objects with those keys, or ``{"measurements": [...]}``; numbers are JSON
numbers. Every error names the file, the row (CSV: data row and line; JSON: entry) and column.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..atomic import write_text

__all__ = [
    "CATEGORIES",
    "GroupStats",
    "Measurement",
    "MeasurementError",
    "Sim2RealResult",
    "analyse",
    "fill_costs",
    "read_measurements",
]

CATEGORIES = ("A", "B", "C", "D", "E", "F")  # paper Sec. 4: cones .. columns (CBF_SHAPES order)
_REQUIRED = ("scene_id", "object_id", "force_n")
_KNOWN = ("scene_id", "object_id", "category", "force_n", "cost")
_AXES = {"force": "force_n", "cost": "cost"}


class MeasurementError(ValueError):
    """Bad measurement input; the message names the file, row and column."""


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One real scene: ``force`` [N] (balancing force magnitude), ``cost`` the simulated stability
    cost C of its reconstruction (NaN until known), ``extra`` the file's other columns."""

    scene_id: str
    object_id: str
    category: str
    force: float
    cost: float
    extra: dict = dataclasses.field(default_factory=dict, compare=False)


def _shapes() -> dict[str, str]:
    from ..data.objects import CBF_SHAPES  # lazy: trimesh / manifold3d stay out of start-up

    return dict(zip(CATEGORIES, CBF_SHAPES, strict=True))


def _table(objects) -> dict[str, str]:
    from ..data.objects import cbf_objects

    return {s.id: s.category for s in cbf_objects(objects)}


def _number(raw, at: str, col: str, *, required: bool) -> float:
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        if required:
            raise MeasurementError(f"{at}, column {col!r}: missing value")
        return math.nan
    if isinstance(raw, str):
        try:
            value = float(raw.strip())
        except ValueError:
            raise MeasurementError(f"{at}, column {col!r}: {raw!r} is not a number") from None
    elif isinstance(raw, int | float) and not isinstance(raw, bool):
        value = float(raw)
    else:
        raise MeasurementError(f"{at}, column {col!r}: expected a number, got {raw!r}")
    if not (math.isfinite(value) and value >= 0):
        raise MeasurementError(f"{at}, column {col!r}: must be finite and >= 0, got {raw!r}")
    return value


def _text(raw, at: str, col: str, *, required: bool) -> str:
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        if required:
            raise MeasurementError(f"{at}, column {col!r}: missing value")
        return ""
    if not isinstance(raw, str):
        raise MeasurementError(f"{at}, column {col!r}: expected a string, got {raw!r}")
    return raw.strip()


def _record(get: Callable, keys, at: str, table: dict[str, str]) -> Measurement:
    scene = _text(get("scene_id"), at, "scene_id", required=True)
    obj = _text(get("object_id"), at, "object_id", required=True)
    cat = _text(get("category"), at, "category", required=obj not in table)
    if cat and cat not in CATEGORIES:
        raise MeasurementError(f"{at}, column 'category': {cat!r} is not a CBF category "
                               f"({', '.join(CATEGORIES)})")
    if obj in table:
        if cat and cat != table[obj]:
            raise MeasurementError(f"{at}, column 'category': {cat!r} contradicts the object "
                                   f"table, where {obj!r} is category {table[obj]!r}")
        cat = table[obj]
    force = _number(get("force_n"), at, "force_n", required=True)
    cost = _number(get("cost"), at, "cost", required=False)
    extra = {k: get(k) for k in keys if k not in _KNOWN}
    return Measurement(scene, obj, cat, force, cost, extra)


def _check_unique(rows: list[Measurement], where: list[str]) -> None:
    seen: dict[str, str] = {}
    for row, at in zip(rows, where, strict=True):
        if row.scene_id in seen:
            raise MeasurementError(f"{at}, column 'scene_id': duplicate {row.scene_id!r} "
                                   f"(first at {seen[row.scene_id]})")
        seen[row.scene_id] = at


def _read_csv(text: str, name: str, table) -> tuple[list[Measurement], list[str]]:
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or ())]
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        raise MeasurementError(
            f"{name}: missing column(s) {', '.join(map(repr, missing))}; expected a header with "
            f"scene_id, object_id, category, force_n and optionally cost, got {header}")
    reader.fieldnames = header
    rows, where = [], []
    for k, row in enumerate(reader, start=1):
        at = f"{name}: row {k} (line {reader.line_num})"
        if None in row:  # DictReader files surplus fields under the key None
            raise MeasurementError(f"{at}: {len(row[None])} value(s) beyond the last column "
                                   f"{header[-1]!r}")
        rows.append(_record(row.get, header, at, table))
        where.append(at)
    return rows, where


def _read_json(text: str, name: str, table) -> tuple[list[Measurement], list[str]]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise MeasurementError(f"{name}: not valid JSON ({e})") from None
    if isinstance(data, dict):
        if "measurements" not in data:
            raise MeasurementError(f"{name}: expected a list or an object with key "
                                   f"'measurements', got keys {sorted(data)}")
        data = data["measurements"]
    if not isinstance(data, list):
        raise MeasurementError(f"{name}: 'measurements' must be a list, got {type(data).__name__}")
    rows, where = [], []
    for k, entry in enumerate(data):
        at = f"{name}: entry {k}"
        if not isinstance(entry, dict):
            raise MeasurementError(f"{at}: expected an object, got {type(entry).__name__}")
        missing = [c for c in _REQUIRED if c not in entry]
        if missing:
            raise MeasurementError(f"{at}: missing key(s) {', '.join(map(repr, missing))}")
        rows.append(_record(entry.get, list(entry), at, table))
        where.append(at)
    return rows, where


def read_measurements(path, *, objects=None) -> list[Measurement]:
    """Read a CSV (``.csv``) or JSON (``.json``) measurement file, in file order.

    objects: the object table (a CSV in ``cbf_objects.csv``'s columns), default the packaged
    CBF table; its ids fix each row's category. Raises :class:`MeasurementError` naming the file,
    row and column for a missing column or value, a non-number, a negative or non-finite force
    or cost, an unknown category, a category contradicting the table, or a duplicate scene id.
    """
    path = Path(path)
    if path.suffix.lower() not in (".csv", ".json"):
        raise MeasurementError(f"{path}: expected a .csv or .json measurement file")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise MeasurementError(f"{path}: cannot read ({e.strerror})") from None
    table = _table(objects)
    parse = _read_csv if path.suffix.lower() == ".csv" else _read_json
    rows, where = parse(text, str(path), table)
    if not rows:
        raise MeasurementError(f"{path}: no measurements")
    _check_unique(rows, where)
    return rows


def fill_costs(rows: list[Measurement], cost_fn: Callable[[Measurement], float], *,
               overwrite: bool = False) -> list[Measurement]:
    """Rows with ``cost`` set to ``cost_fn(row)`` where it is NaN (or everywhere, ``overwrite``).

    cost_fn: the stability cost C of the row's reconstructed scene (e.g. from a state path in
    ``row.extra``, simulated with the measured mass and friction as the paper does); it must
    return a finite number >= 0, else MeasurementError names the scene.
    """
    out = []
    for row in rows:
        if overwrite or math.isnan(row.cost):
            value = cost_fn(row)
            try:
                value = float(value)
            except (TypeError, ValueError):
                value = math.nan
            if not (math.isfinite(value) and value >= 0):
                raise MeasurementError(f"cost_fn returned {value!r} for scene {row.scene_id!r}; "
                                       f"expected a finite cost >= 0")
            row = dataclasses.replace(row, cost=value)
        out.append(row)
    return out


@dataclasses.dataclass(frozen=True)
class GroupStats:
    """Correlation and least-squares line of one category (or ``"all"``).

    ``status``: "ok", "insufficient" (fewer than ``min_points`` scenes) or "degenerate"
    (constant force or cost); then every statistic is None and ``note`` says why. ``slope`` and
    ``intercept`` fit y = slope * x + intercept on the result's axes; ``*_se`` their standard
    errors; ``*_p`` the two-sided p-values of zero correlation.
    """

    group: str
    shape: str
    n: int
    status: str
    note: str = ""
    pearson_r: float | None = None
    pearson_p: float | None = None
    spearman_rho: float | None = None
    spearman_p: float | None = None
    slope: float | None = None
    slope_se: float | None = None
    intercept: float | None = None
    intercept_se: float | None = None


_STAT_FIELDS = ("pearson_r", "pearson_p", "spearman_rho", "spearman_p", "slope", "slope_se",
                "intercept", "intercept_se")


def _stats(group: str, shape: str, x: np.ndarray, y: np.ndarray, min_points: int) -> GroupStats:
    from scipy import stats

    n = len(x)
    if n < min_points:
        return GroupStats(group, shape, n, "insufficient", f"n = {n} < {min_points} scenes")
    for name, v in (("x", x), ("y", y)):
        if np.ptp(v) == 0:
            return GroupStats(group, shape, n, "degenerate", f"constant {name} = {v[0]:.6g}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # near-constant inputs: kept in the note, not lost
        pr, sr, lr = stats.pearsonr(x, y), stats.spearmanr(x, y), stats.linregress(x, y)
    vals = [float(v) for v in (pr.statistic, pr.pvalue, sr.statistic, sr.pvalue, lr.slope,
                               lr.stderr, lr.intercept, lr.intercept_stderr)]
    if not all(math.isfinite(v) for v in vals):
        return GroupStats(group, shape, n, "degenerate", "non-finite statistics: "
                          + "; ".join(str(w.message) for w in caught))
    note = "; ".join(dict.fromkeys(str(w.message).split("\n")[0] for w in caught))
    return GroupStats(group, shape, n, "ok", note, **dict(zip(_STAT_FIELDS, vals, strict=True)))


@dataclasses.dataclass(frozen=True)
class Sim2RealResult:
    """Per-category and pooled ("all") statistics of y against x (paper Fig. 7).

    x, y: "force" (balancing force [N]) and "cost" (stability cost C), the fit's axes; the
    paper's Fig. 7 has force on x. ``measurements``: the rows analysed (for plotting).
    """

    groups: tuple[GroupStats, ...]
    x: str
    y: str
    min_points: int
    source: str = ""
    measurements: tuple[Measurement, ...] = dataclasses.field(default=(), repr=False)

    def group(self, name: str) -> GroupStats:
        for g in self.groups:
            if g.group == name:
                return g
        raise KeyError(f"no group {name!r}; groups: {[g.group for g in self.groups]}")

    def to_rows(self) -> list[dict]:
        return [dict(dataclasses.asdict(g), x=self.x, y=self.y) for g in self.groups]

    def to_markdown(self) -> str:
        unit = "cost/N" if self.x == "force" else "N/cost"
        lines = [
            f"Sim-to-real correlation (paper Fig. 7): y = {self.y} against x = {self.x} "
            f"(force: balancing force [N]; cost: stability cost C, Eqs. 5-6)"
            + (f", from `{self.source}`" if self.source else "") + ".",
            "",
            f"| category | shape | n | Pearson r | p | Spearman rho | p | slope [{unit}] "
            f"| intercept | note |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
        ]
        for g in self.groups:
            if g.status != "ok":
                stat = ["-"] * 6
                note = f"{g.status}: {g.note}"
            else:
                stat = [f"{g.pearson_r:.3f}", f"{g.pearson_p:.2g}", f"{g.spearman_rho:.3f}",
                        f"{g.spearman_p:.2g}", f"{g.slope:.4g} ± {g.slope_se:.2g}",
                        f"{g.intercept:.4g} ± {g.intercept_se:.2g}"]
                note = g.note.replace("|", "/")
            lines.append("| " + " | ".join([g.group, g.shape, str(g.n), *stat, note]) + " |")
        lines += ["", "slope and intercept: least squares, ± one standard error; p: two-sided, "
                      "zero correlation."]
        return "\n".join(lines) + "\n"

    def write_markdown(self, path) -> Path:
        return write_text(path, self.to_markdown())

    def write_csv(self, path) -> Path:
        buf = io.StringIO()
        rows = self.to_rows()
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else (format(v, ".10g") if isinstance(v, float)
                                                      else v) for k, v in row.items()})
        return write_text(path, buf.getvalue())


def analyse(rows: list[Measurement], *, x: str = "force", min_points: int = 3,
            source: str = "") -> Sim2RealResult:
    """Pearson and Spearman correlation (scipy.stats, with p-values and n) and the least-squares
    line y = slope * x + intercept (with standard errors), per category present (A..F order) and
    pooled over all rows ("all").

    x: "force" (the paper's Fig. 7 axes: slope in cost per N) or "cost" (force per unit cost).
    min_points: groups with fewer scenes are reported as "insufficient" (>= 3: a line through
    two points has no standard error). Every row needs a finite cost (see :func:`fill_costs`).
    """
    if x not in _AXES:
        raise ValueError(f"x must be 'force' or 'cost', got {x!r}")
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 3:
        raise ValueError(f"min_points must be an int >= 3, got {min_points!r}")
    rows = list(rows)
    if not rows:
        raise ValueError("no measurements to analyse")
    no_cost = [r.scene_id for r in rows if not math.isfinite(r.cost)]
    if no_cost:
        raise MeasurementError(f"{len(no_cost)} scene(s) have no stability cost (first: "
                               f"{no_cost[:5]}); give a 'cost' column or use fill_costs")
    bad = sorted({r.category for r in rows} - set(CATEGORIES))
    if bad:
        raise MeasurementError(f"unknown categories {bad}; expected {', '.join(CATEGORIES)}")
    force = np.array([r.force for r in rows])
    cost = np.array([r.cost for r in rows])
    xs, ys = (force, cost) if x == "force" else (cost, force)
    cats = np.array([r.category for r in rows])
    shapes = _shapes()
    groups = [_stats(c, shapes[c], xs[cats == c], ys[cats == c], min_points)
              for c in CATEGORIES if np.any(cats == c)]
    groups.append(_stats("all", "all", xs, ys, min_points))
    y = "cost" if x == "force" else "force"
    return Sim2RealResult(tuple(groups), x, y, min_points, source, tuple(rows))
