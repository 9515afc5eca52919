"""The run-level sensitivity analysis (analysis/run_level.py): Welch's t on per-run success
rates, against scipy and a hand-checked example; skip reasons; the report's section."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import ttest_ind

from mpreg.analysis import counts as C
from mpreg.analysis import report as R
from mpreg.analysis import run_level as RL

_spec = importlib.util.spec_from_file_location(
    "analysis_conftest_for_run_level", Path(__file__).with_name("conftest.py")
)
_conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_conftest)
build_ledger = _conftest.build_ledger  # the fixture ledger's builder, any size

TREATED = [0.5, 0.6, 0.7]
CONTROL = [0.2, 0.3, 0.4]


def _t4_sf(t: float) -> float:
    """P(T > t) for Student's t with 4 df, closed form (not scipy):
    F(t) = 1/2 + (sqrt(x)/2) (1 + (1 - x)/2), x = t^2 / (t^2 + 4), for t >= 0."""
    x = t * t / (t * t + 4)
    return 0.5 - 0.5 * math.sqrt(x) * (1 + (1 - x) / 2)


def test_worked_example_by_hand():
    """Means 0.6 and 0.3, both sample variances 0.01: difference 0.3, SE sqrt(0.01/3 + 0.01/3)
    = 0.0816497, t = 3.6742346, Welch df = (2 v)^2 / (2 v^2 / 2) = 4 (v = 0.01/3);
    t_{0.975, 4} = 2.7764451 and t_{0.95, 4} = 2.1318468 (tables)."""
    r = RL.welch(TREATED, CONTROL, "two-sided", 0.95)
    se = math.sqrt(0.02 / 3)
    assert r["estimated"] and r["reason"] is None
    assert r["runs_treatment"] == 3 and r["runs_control"] == 3
    assert r["mean_treatment"] == pytest.approx(0.6) and r["mean_control"] == pytest.approx(0.3)
    assert r["difference"] == pytest.approx(0.3, abs=1e-12)
    assert r["t"] == pytest.approx(0.3 / se, rel=1e-12) and r["t"] == pytest.approx(3.6742346)
    assert r["df"] == pytest.approx(4.0, rel=1e-12)
    assert r["p_value"] == pytest.approx(2 * _t4_sf(0.3 / se), rel=1e-10)
    assert r["p_value"] == pytest.approx(0.0213116, abs=1e-7)
    assert r["low"] == pytest.approx(0.3 - 2.7764451 * se, abs=1e-7)  # 0.073304
    assert r["high"] == pytest.approx(0.3 + 2.7764451 * se, abs=1e-7)  # 0.526696
    assert r["bound"] is None and r["bound_side"] is None

    one = RL.welch(TREATED, CONTROL, "larger", 0.95, alpha=0.05)
    assert one["p_value"] == pytest.approx(_t4_sf(0.3 / se), rel=1e-10)  # 0.0106558
    assert one["bound"] == pytest.approx(0.3 - 2.1318468 * se, abs=1e-7)  # 0.125935
    assert one["bound_side"] == "lower"
    assert (one["low"], one["high"]) == (r["low"], r["high"])  # interval stays two-sided


def test_equals_a_direct_scipy_call():
    rng = np.random.default_rng(11)
    treat = rng.uniform(0.5, 0.9, size=4)
    ctrl = rng.uniform(0.3, 0.8, size=5)
    for alternative, alt in (("two-sided", "two-sided"), ("larger", "greater"),
                             ("smaller", "less")):  # fmt: skip
        got = RL.welch(treat, ctrl, alternative, 0.9, alpha=0.1)
        want = ttest_ind(treat, ctrl, equal_var=False, alternative=alt)
        assert got["t"] == pytest.approx(float(want.statistic), rel=0, abs=1e-12)
        assert got["df"] == pytest.approx(float(want.df), rel=0, abs=1e-12)
        assert got["p_value"] == pytest.approx(float(want.pvalue), rel=0, abs=1e-12)
        two = ttest_ind(treat, ctrl, equal_var=False).confidence_interval(0.9)
        assert got["low"] == pytest.approx(float(two.low), rel=0, abs=1e-12)
        assert got["high"] == pytest.approx(float(two.high), rel=0, abs=1e-12)
        assert got["difference"] == pytest.approx(treat.mean() - ctrl.mean(), rel=0, abs=1e-12)
        if alt != "two-sided":
            ci = want.confidence_interval(0.9)
            assert got["bound"] == pytest.approx(
                float(ci.low if alt == "greater" else ci.high), rel=0, abs=1e-12
            )


def test_one_sided_alternative_points_the_right_way():
    larger = RL.welch(TREATED, CONTROL, "larger")
    smaller = RL.welch(TREATED, CONTROL, "smaller")
    two = RL.welch(TREATED, CONTROL, "two-sided")
    # treatment runs are higher: "larger" (treatment > control) is supported, "smaller" not
    assert larger["p_value"] < 0.05 < smaller["p_value"]
    assert larger["p_value"] == pytest.approx(two["p_value"] / 2, rel=1e-12)
    assert smaller["p_value"] == pytest.approx(1 - two["p_value"] / 2, rel=1e-12)
    assert larger["bound_side"] == "lower" and 0 < larger["bound"] < 0.3
    assert smaller["bound_side"] == "upper" and smaller["bound"] > 0.3
    # swapping the arms swaps the direction
    assert RL.welch(CONTROL, TREATED, "smaller")["p_value"] == pytest.approx(larger["p_value"])


def test_skip_reasons_instead_of_errors_or_nan():
    for t, c in (([0.5], [0.2, 0.3]), ([0.5, 0.6], [0.2]), ([], [0.2, 0.3]), ([], [])):
        r = RL.welch(t, c, "larger")
        assert not r["estimated"] and r["reason"].startswith("needs >= 2 training runs per arm")
        assert r["t"] is None and r["p_value"] is None and r["difference"] is None
    assert "treatment 1" in RL.welch([0.5], [0.2, 0.3])["reason"]
    assert "control 0" in RL.welch([0.5, 0.6], [])["reason"]
    flat = RL.welch([0.85, 0.85, 0.85], [0.6, 0.6], "two-sided")
    assert not flat["estimated"] and "zero variance" in flat["reason"]
    assert flat["p_value"] is None and flat["mean_treatment"] == pytest.approx(0.85)
    # one arm without variance is fine: Welch's df are the other arm's n - 1
    one_flat = RL.welch([0.85, 0.85, 0.85], [0.5, 0.6, 0.7], "two-sided")
    assert one_flat["estimated"] and one_flat["df"] == pytest.approx(2.0)
    for r in (flat, one_flat):
        json.dumps(r, allow_nan=False)  # no NaN or infinity anywhere


def test_run_level_block_picks_each_pairs_runs():
    runs = [{"setting": s, "checkpoint_id": i, "checkpoint": f"c{i}", "training_seed": i,
             "successes": k, "trials": 10, "rate": k / 10}
            for i, (s, k) in enumerate([("a", 5), ("a", 6), ("a", 7), ("b", 2), ("b", 3),
                                        ("b", 4), ("c", 9)])]  # fmt: skip
    pairs = [{"name": "H1", "role": "primary", "treatment": "a", "control": "b",
              "alternative": "larger", "alpha": 0.05},
             {"name": "H2", "role": "secondary", "treatment": "c", "control": "b",
              "alternative": "two-sided", "alpha": 0.05}]  # fmt: skip
    block = RL.run_level(runs, pairs, "test pairs")
    h1, h2 = block["comparisons"]
    assert [x["rate"] for x in h1["treatment_runs"]] == [0.5, 0.6, 0.7]
    assert h1["estimated"] and h1["difference"] == pytest.approx(0.3)
    assert h1["p_value"] == pytest.approx(0.0106558, abs=1e-7)
    assert not h2["estimated"] and "treatment 1" in h2["reason"]
    assert block["preregistered"] is False and "not in the preregistered" in block["note"]
    rows = RL.csv_rows(block)
    assert rows[0]["treatment_rates"] == "0.5;0.6;0.7" and rows[1]["p_value"] is None
    assert RL.run_level(runs, [], "none") is None


def test_report_has_the_run_level_section(ledger_path, tmp_path):
    ds = C.from_ledger(f"sqlite:///{ledger_path}")  # 2 checkpoints per setting
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    rl = doc["run_level"]
    assert "paper's hypotheses" in rl["pairs_from"] and rl["method"] == RL.METHOD
    assert "not in the preregistered protocol" in rl["note"]
    # no protocol in scope: the paper's H1-H5, the mechanism block's pairs
    got = [(r["treatment"], r["control"], r["alternative"]) for r in rl["comparisons"]]
    assert got == [
        ("jerk_only", "neither", "larger"), ("full", "neither", "two-sided"),
        ("full", "jerk_only", "two-sided"), ("curvature_only", "neither", "two-sided"),
        ("jerk_only", "generic", "two-sided"),
    ]  # fmt: skip
    mech = [(r["treatment"], r["control"]) for r in doc["mechanism"]["comparisons"]]
    assert [g[:2] for g in got] == mech
    runs = doc["training_runs"]["runs"]
    first = rl["comparisons"][0]
    assert first["runs_treatment"] == 2 and first["runs_control"] == 2 and first["estimated"]
    want = ttest_ind([r["rate"] for r in runs if r["setting"] == "jerk_only"],
                     [r["rate"] for r in runs if r["setting"] == "neither"],
                     equal_var=False, alternative="greater")  # fmt: skip
    assert first["p_value"] == pytest.approx(float(want.pvalue), rel=0, abs=1e-12)
    assert first["bound_side"] == "lower" and first["role"] == "primary"
    md = R.markdown(doc)
    for text in ("## Run-level sensitivity analysis (post hoc, not preregistered)",
                 "## Run-level sensitivity analysis (not preregistered)",
                 "not in the preregistered protocol", "Welch 95% CI (pp)"):  # fmt: skip
        assert text in md, text
    assert "Run-level sensitivity analysis (post hoc, not preregistered)" in R.html_report(doc)
    out = tmp_path / "out"
    R.write(doc, out)
    with (out / "run_level.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5 and list(rows[0]) == RL.CSV_COLUMNS
    assert float(rows[0]["p_value"]) == pytest.approx(first["p_value"], rel=1e-12)
    assert len(rows[0]["treatment_rates"].split(";")) == 2
    assert json.loads((out / "report.json").read_text())["run_level"] == rl


def test_report_with_one_run_per_setting_states_why(tmp_path):
    build_ledger(tmp_path / "one.db", per_cell=5, checkpoints=1).close()
    ds = C.from_ledger(f"sqlite:///{tmp_path / 'one.db'}")
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    rows = doc["run_level"]["comparisons"]
    assert rows and all(not r["estimated"] for r in rows)
    assert all(r["reason"].startswith("needs >= 2 training runs per arm") for r in rows)
    assert "not estimated: needs >= 2 training runs per arm" in R.markdown(doc)
    json.dumps(doc["run_level"], allow_nan=False)


def test_report_uses_the_protocols_hypotheses(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "replicate"))
    from replicate_synth import Study

    study = Study(tmp_path)
    try:
        study.append(study.records())
        ds = C.from_ledger(study.url)
        doc = R.build(ds)
        ds.ledger.close()
    finally:
        study.ledger.close()
    p = study.protocol
    rl = doc["run_level"]
    assert "protocol" in rl["pairs_from"] and "paper" not in rl["pairs_from"]
    want = [("primary", p.primary)] + [("secondary", h) for h in p.secondary]
    got = [(r["role"], r["name"], r["treatment"], r["control"], r["alternative"], r["alpha"])
           for r in rl["comparisons"]]  # fmt: skip
    assert got == [(role, h.name, h.treatment, h.control, h.alternative, h.alpha)
                   for role, h in want]  # fmt: skip
