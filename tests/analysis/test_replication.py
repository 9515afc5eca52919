"""Reading the replication against the original: the one rule, TOST, the replication Bayes
factor, heterogeneity; each against an independent computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2, ttest_ind
from statsmodels.stats.proportion import test_proportions_2indep as score_test

from mpreg.analysis.replication import (
    between_trials,
    classify,
    heterogeneity,
    log_odds_ratio,
    replication_bf,
    tost_runs,
    tost_trials,
)


def test_the_one_rule():
    assert classify(True, False) == "consistent"
    assert classify(False, True) == "inconsistent"
    assert classify(True, True) == "inconclusive"
    assert classify(False, False) == "inconclusive"  # e.g. H5: original outside, test silent
    assert classify(None, False) is None


def test_tost_trials_is_the_larger_of_two_one_sided_score_tests():
    out = tost_trials(94, 192, 100, 192, 0.05)
    lower = score_test(94, 192, 100, 192, value=-0.05, method="score",
                                    compare="diff", alternative="larger").pvalue  # fmt: skip
    upper = score_test(94, 192, 100, 192, value=0.05, method="score",
                                    compare="diff", alternative="smaller").pvalue  # fmt: skip
    assert out["p_lower"] == pytest.approx(lower) and out["p_upper"] == pytest.approx(upper)
    assert out["p_value"] == pytest.approx(max(lower, upper))


def test_tost_runs_is_the_larger_of_two_one_sided_welch_tests():
    t, c = np.array([0.36, 0.64, 0.47]), np.array([0.61, 0.45, 0.5])
    out = tost_runs(t, c, 0.05)
    lower = ttest_ind(t + 0.05, c, equal_var=False, alternative="greater").pvalue
    upper = ttest_ind(t - 0.05, c, equal_var=False, alternative="less").pvalue
    assert out["p_lower"] == pytest.approx(lower) and out["p_upper"] == pytest.approx(upper)
    assert out["p_value"] == pytest.approx(max(lower, upper))


def test_replication_bf_against_numerical_integration():
    # BF_r0 = int N(theta_r; d, s_r) N(d; theta_o, s_o) dd / N(theta_r; 0, s_r)
    th_r, s_r, th_o, s_o = -0.13, 0.21, 0.42, 0.52
    d = np.linspace(-6, 6, 200001)

    def npdf(x, m, s):
        return np.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))

    h_r = np.trapezoid(npdf(th_r, d, s_r) * npdf(d, th_o, s_o), d)
    want = h_r / npdf(th_r, 0, s_r)
    out = replication_bf(th_r, s_r, th_o, s_o)
    assert out["bf_r0"] == pytest.approx(want, rel=1e-6)
    assert out["log10_bf_r0"] == pytest.approx(math.log10(want), rel=1e-6)
    # a replication at the original's estimate with a small SE favours H_r
    assert replication_bf(th_o, 0.05, th_o, s_o)["bf_r0"] > 1


def test_heterogeneity_and_log_odds_ratio():
    th, v = log_odds_ratio(70, 80, 66, 80)
    assert th == pytest.approx(math.log(70 * 14 / (10 * 66)))
    assert v == pytest.approx(1 / 70 + 1 / 10 + 1 / 66 + 1 / 14)
    assert log_odds_ratio(0, 4, 0, 4) == pytest.approx((0.0, 2 / 0.5 + 2 / 4.5))  # 0.5 added
    q = heterogeneity(-1.0, 0.04, 0.4, 0.25)
    assert q["q"] == pytest.approx(1.4**2 / 0.29)
    assert q["p_value"] == pytest.approx(chi2.sf(1.4**2 / 0.29, 1))
    assert q["i2"] == pytest.approx((q["q"] - 1) / q["q"])
    assert heterogeneity(0.1, 1.0, 0.0, 1.0)["i2"] == 0.0


def test_between_trials_at_identical_studies_and_at_zero_counts():
    same = between_trials((70, 80, 66, 80), (70, 80, 66, 80), 0.95)
    assert same["difference"] == 0 and same["low"] < 0 < same["high"]
    assert same["p_value"] == pytest.approx(1.0, abs=1e-6)
    zero = between_trials((0, 4, 0, 4), (70, 80, 66, 80), 0.95)
    assert zero["high"] - zero["low"] > 0.9  # Wald gave 0.22: 0/4 has no Wald variance


def test_report_reading_on_study_v3(v3_url):
    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R

    ds = C.from_ledger(v3_url)
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    rep = {h["name"]: h for h in doc["replication"]["hypotheses"]}
    assert [rep[n]["trial"]["reading"] for n in rep] == [
        "consistent", "inconsistent", "inconsistent", "inconsistent", "inconclusive",
    ]  # fmt: skip
    perm = {c["name"]: c["permutation"] for c in doc["run_level"]["comparisons"]}
    for name in ("H2_full_vs_neither", "H3_full_vs_jerk", "H4_curvature_vs_neither"):
        assert perm[name]["p_value"] == pytest.approx(0.1) == perm[name]["p_floor"]
    h1 = rep["H1_jerk_beats_neither"]
    assert h1["trial"]["tost"]["margin"] == pytest.approx(0.05)
    assert h1["trial"]["bf"]["bf_r0"] < 1 and h1["run"]["bf"]["bf_r0"] < 1
    assert doc["run_level"]["glmm"]["fitted"] and doc["run_level"]["icc_ml"]["estimated"]
    assert all(not c["mediation"]["estimated"] for c in doc["mechanism"]["comparisons"])
    md = R.markdown(doc)
    assert "exact permutation p (floor)" in md and "reading (one rule)" in md
