"""Sim-to-real analysis (paper Sec. 4, Fig. 7) on synthetic measurements with a known relation."""

import csv
import json
import math

import numpy as np
import pytest

from hoe_train.evaluation.sim2real import (
    Measurement,
    MeasurementError,
    analyse,
    fill_costs,
    read_measurements,
)

HEADER = "scene_id,object_id,category,force_n,cost\n"
# force = a_c * cost + b_c per category; object ids of the CBF table (A0 is a cone, ...).
TRUTH = {"A": (2.0, 0.1, "A1"), "B": (0.5, 0.3, "B0"), "C": (4.0, 0.0, "C1"),
         "D": (1.0, 1.0, "D2")}


def _synthetic(path, *, noise=1e-3, n=40, seed=0, relation=None):
    """Write a CSV of n scenes per category of TRUTH; returns the path."""
    rng = np.random.default_rng(seed)
    lines = [HEADER]
    for cat, (a, b, obj) in TRUTH.items():
        cost = rng.uniform(0.1, 2.0, n)
        force = relation(cost) if relation else a * cost + b
        force = force + noise * rng.standard_normal(n)
        lines += [f"{cat}{i:03d},{obj},{cat},{f:.9g},{c:.9g}\n"
                  for i, (f, c) in enumerate(zip(force, cost, strict=True))]
    path.write_text("".join(lines))
    return path


def test_recovers_slopes_and_correlations(tmp_path):
    rows = read_measurements(_synthetic(tmp_path / "m.csv"))
    assert len(rows) == 4 * 40 and rows[0].category == "A" and rows[0].object_id == "A1"
    res = analyse(rows, x="cost")  # force on cost: the slope is a_c
    assert [g.group for g in res.groups] == ["A", "B", "C", "D", "all"]
    for cat, (a, b, _) in TRUTH.items():
        g = res.group(cat)
        assert g.status == "ok" and g.n == 40 and g.shape == {"A": "cone", "B": "prism",
                                                              "C": "cube", "D": "sphere"}[cat]
        assert g.slope == pytest.approx(a, abs=5e-3)
        assert g.intercept == pytest.approx(b, abs=5e-3)
        assert 0 < g.slope_se < 1e-3 and 0 < g.intercept_se < 1e-3
        assert g.pearson_r > 0.9999 and g.pearson_p < 1e-30
        assert g.spearman_rho > 0.999 and g.spearman_p < 1e-20
    # The paper's axes (Fig. 7: force on x): the inverse line cost = (force - b) / a.
    fig7 = analyse(rows)
    assert fig7.x == "force" and fig7.y == "cost"
    for cat, (a, b, _) in TRUTH.items():
        assert fig7.group(cat).slope == pytest.approx(1 / a, rel=1e-3)
        assert fig7.group(cat).intercept == pytest.approx(-b / a, abs=2e-3)
    # Pooled over categories with different slopes: correlated, but far from a line.
    assert 0 < res.group("all").pearson_r < 0.99 and res.group("all").n == 160


def test_noise_lowers_pearson_and_se_grows(tmp_path):
    low = analyse(read_measurements(_synthetic(tmp_path / "a.csv", noise=1e-3)), x="cost")
    high = analyse(read_measurements(_synthetic(tmp_path / "b.csv", noise=0.05)), x="cost")
    for cat in TRUTH:
        assert high.group(cat).pearson_r < low.group(cat).pearson_r
        assert high.group(cat).slope_se > 10 * low.group(cat).slope_se
        # The least-squares slope stays unbiased within a few standard errors.
        assert abs(high.group(cat).slope - TRUTH[cat][0]) < 5 * high.group(cat).slope_se


def test_monotone_nonlinear_relation_spearman_one_pearson_below(tmp_path):
    path = _synthetic(tmp_path / "m.csv", noise=0.0, relation=lambda c: np.exp(3 * c))
    res = analyse(read_measurements(path))
    for cat in TRUTH:
        g = res.group(cat)
        assert g.spearman_rho == pytest.approx(1.0, abs=1e-12)
        assert g.pearson_r < 0.95


def test_small_category_is_reported_insufficient(tmp_path):
    path = _synthetic(tmp_path / "m.csv", n=10)
    with open(path, "a") as f:
        f.write("e0,E0,E,0.5,0.2\ne1,E1,E,0.7,0.4\n")  # two disk scenes only
    res = analyse(read_measurements(path))
    e = res.group("E")
    assert e.status == "insufficient" and e.n == 2 and "2 < 3" in e.note
    assert e.pearson_r is None and e.slope is None and e.spearman_p is None
    assert res.group("A").status == "ok"
    md = res.to_markdown()
    assert "| E | disk | 2 |" in md and "insufficient: n = 2 < 3 scenes" in md
    out = res.write_csv(tmp_path / "out" / "sim2real.csv")
    table = {r["group"]: r for r in csv.DictReader(open(out))}
    assert set(table) == {"A", "B", "C", "D", "E", "all"}
    assert table["E"]["status"] == "insufficient" and table["E"]["pearson_r"] == ""
    assert float(table["A"]["slope"]) == pytest.approx(res.group("A").slope, rel=1e-9)
    assert res.write_markdown(tmp_path / "out" / "sim2real.md").read_text() == md
    assert not list((tmp_path / "out").glob(".*.tmp"))  # atomic writes leave no temporaries
    with pytest.raises(ValueError, match="min_points"):
        analyse(read_measurements(path), min_points=2)


def test_constant_input_is_degenerate_not_nan():
    rows = [Measurement(f"s{i}", "C0", "C", 1.0, 0.1 * i) for i in range(5)]
    g = analyse(rows).group("C")
    assert g.status == "degenerate" and "constant x" in g.note and g.pearson_r is None


def test_json_reader_category_from_table_and_fill_costs(tmp_path):
    path = tmp_path / "m.json"
    entries = [{"scene_id": f"s{i}", "object_id": "F3", "force_n": 0.2 * i + 0.1,
                "state": f"scenes/s{i}.json"} for i in range(6)]
    path.write_text(json.dumps({"measurements": entries}))
    rows = read_measurements(path)
    assert {r.category for r in rows} == {"F"} and all(math.isnan(r.cost) for r in rows)
    assert rows[2].extra == {"state": "scenes/s2.json"}
    with pytest.raises(MeasurementError, match="no stability cost"):
        analyse(rows)
    filled = fill_costs(rows, lambda r: 3.0 * r.force + 1.0)
    g = analyse(filled).group("F")
    assert g.slope == pytest.approx(3.0) and g.intercept == pytest.approx(1.0)
    with pytest.raises(MeasurementError, match="scene 's0'.*finite cost"):
        fill_costs(rows, lambda r: math.inf)


@pytest.mark.parametrize(
    "text, match",
    [
        ("scene_id,object_id,category,cost\ns0,C0,C,1\n", r"m\.csv: missing column\(s\) 'force_n'"),
        (HEADER + "s0,C0,C,0.5,1\ns1,C0,C,abc,1\n",
         r"m\.csv: row 2 \(line 3\), column 'force_n': 'abc' is not a number"),
        (HEADER + "s0,C0,C,0.5,1\ns1,X9,G,0.5,1\n",
         r"m\.csv: row 2 \(line 3\), column 'category': 'G' is not a CBF category"),
        (HEADER + "s0,C0,A,0.5,1\n", r"row 1 \(line 2\), column 'category': 'A' contradicts"),
        (HEADER + "s0,X9,,0.5,1\n", r"row 1 \(line 2\), column 'category': missing value"),
        (HEADER + "s0,C0,C,-0.5,1\n", r"column 'force_n': must be finite and >= 0"),
        (HEADER + "s0,C0,C,0.5,inf\n", r"column 'cost': must be finite and >= 0"),
        (HEADER + "s0,C0,C,0.5,1\ns0,C1,C,0.5,1\n", r"row 2 \(line 3\), column 'scene_id': dup"),
        (HEADER + "s0,C0,C,0.5,1,7\n", r"row 1 \(line 2\): 1 value\(s\) beyond"),
        (HEADER, r"m\.csv: no measurements"),
    ],
)
def test_bad_csv_names_file_row_column(tmp_path, text, match):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(MeasurementError, match=match):
        read_measurements(path)


def test_bad_json_names_entry_and_key(tmp_path):
    path = tmp_path / "m.json"
    path.write_text(json.dumps([{"scene_id": "s0", "object_id": "C0", "force_n": 0.5},
                                {"scene_id": "s1", "object_id": "C0", "force_n": "x"}]))
    with pytest.raises(MeasurementError, match=r"m\.json: entry 1, column 'force_n': 'x' is not"):
        read_measurements(path)
    path.write_text(json.dumps([{"scene_id": "s0", "force_n": True}]))
    with pytest.raises(MeasurementError, match=r"entry 0: missing key\(s\) 'object_id'"):
        read_measurements(path)
    path.write_text("{not json")
    with pytest.raises(MeasurementError, match=r"m\.json: not valid JSON"):
        read_measurements(path)
    with pytest.raises(MeasurementError, match=r"expected a \.csv or \.json"):
        read_measurements(tmp_path / "m.txt")
