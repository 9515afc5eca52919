"""`replicate verdict`: the preregistered estimates on a conforming ledger, against statsmodels."""

from __future__ import annotations

import math

import pytest
from replicate_synth import protocol_text
from statsmodels.stats import proportion as smp

from mpreg.analysis.verdict import VerdictRefused, between_studies, read_counts, verdict
from mpreg.data import data_path

confint_proportions_2indep = smp.confint_proportions_2indep
proportion_confint = smp.proportion_confint
score_test = smp.test_proportions_2indep

COUNTS = {"full": 14, "jerk_only": 15, "curvature_only": 12, "neither": 10, "generic": 11}


def test_primary_and_secondary_estimates(study):
    study.append(study.records(COUNTS))
    r = verdict(study.ledger)
    assert r["violations"] == 0 and r["warnings"] == 0 and r["deviations"] == []
    rows = {s["setting"]: s for s in r["settings"]}
    for s, k in COUNTS.items():
        assert (rows[s]["successes"], rows[s]["trials"]) == (k, 16)
        lo, hi = proportion_confint(k, 16, method="wilson")
        assert rows[s]["wilson_low"] == pytest.approx(lo) and rows[s][
            "wilson_high"
        ] == pytest.approx(hi)
    assert (rows["full"]["original_successes"], rows["full"]["original_trials"]) == (70, 80)

    h = r["hypotheses"][0]
    assert (h["role"], h["treatment"], h["control"], h["alternative"]) == (
        "primary",
        "jerk_only",
        "neither",
        "larger",
    )
    assert h["estimate"] == pytest.approx(5 / 16)
    lo, hi = confint_proportions_2indep(15, 16, 10, 16, method="newcomb", compare="diff")
    assert (h["low"], h["high"]) == (pytest.approx(lo), pytest.approx(hi))
    lo90, _ = confint_proportions_2indep(
        15, 16, 10, 16, method="newcomb", compare="diff", alpha=0.10
    )
    assert h["bound"] == pytest.approx(lo90) and h["bound_side"] == "lower"
    p = score_test(15, 16, 10, 16, method="score", compare="diff", alternative="larger").pvalue
    assert h["p_value"] == pytest.approx(p) and h["significant"] == (p < 0.05)

    # the original study: 70/80 vs 66/80
    o = h["original"]
    assert o["estimate"] == pytest.approx(0.05)
    po = score_test(70, 80, 66, 80, method="score", compare="diff", alternative="larger").pvalue
    assert o["p_value"] == pytest.approx(po)
    c = h["consistency"]
    assert c["original_in_interval"] == (lo <= 0.05 <= hi)
    # between studies (changed on purpose, issue 26: Wald variances collapse at 0/n): the
    # MOVER interval of (p_t - p_c)_rep - (p_t - p_c)_orig from the four Wilson intervals
    b = c["between_studies"]

    def mover(conf):
        arms = [(15, 16, 1), (10, 16, -1), (70, 80, -1), (66, 80, 1)]
        d, lo_sq, hi_sq = 0.0, 0.0, 0.0
        for k, n, sign in arms:
            p_, (lo_, hi_) = k / n, proportion_confint(k, n, alpha=1 - conf, method="wilson")
            a_, b_ = sorted((sign * lo_, sign * hi_))
            d += sign * p_
            lo_sq += (sign * p_ - a_) ** 2
            hi_sq += (b_ - sign * p_) ** 2
        return d, d - math.sqrt(lo_sq), d + math.sqrt(hi_sq)

    d, lo_b, hi_b = mover(0.95)
    assert b["difference"] == pytest.approx(5 / 16 - 0.05)
    assert (b["low"], b["high"]) == (pytest.approx(lo_b), pytest.approx(hi_b))
    # its p inverts the interval: at level 1 - p one end touches 0
    assert min(abs(x) for x in mover(1 - b["p_value"])[1:]) == pytest.approx(0, abs=1e-6)
    rejects = not (lo_b <= 0 <= hi_b)
    inside = c["original_in_interval"]
    want = "consistent" if inside and not rejects else "inconclusive"
    want = "inconsistent" if rejects and not inside else want
    assert c["reading"] == want and c["consistent"] == (want == "consistent")

    # secondary: full vs neither, two-sided, Holm over the (one-member) family
    s = r["hypotheses"][1]
    assert s["role"] == "secondary" and s["alternative"] == "two-sided" and s["bound"] is None
    p2 = score_test(14, 16, 10, 16, method="score", compare="diff").pvalue
    assert s["p_value"] == pytest.approx(p2) and s["p_adjusted"] == pytest.approx(p2)


def test_corrections_are_applied(study):
    ids = study.append(study.records(COUNTS))
    jerk = [i["id"] for i, s in zip(ids, study.slots, strict=True) if s["setting"] == "jerk_only"]
    study.ledger.correct(jerk[0], "exclude", "hardware_fault: camera cable", "op")
    r = verdict(study.ledger)
    row = next(s for s in r["settings"] if s["setting"] == "jerk_only")
    assert (row["successes"], row["trials"], row["excluded"]) == (14, 15, 1)
    assert r["hypotheses"][0]["estimate"] == pytest.approx(14 / 15 - 10 / 16)


def test_refuses_on_violations_unless_allowed(study):
    recs = study.records(COUNTS)
    study.append(recs[:-1])
    with pytest.raises(VerdictRefused) as exc:
        verdict(study.ledger)
    assert exc.value.deviations and "violation" in str(exc.value)
    r = verdict(study.ledger, allow_deviations=True)
    assert r["allowed_deviations"] and r["violations"] == 1
    assert r["deviations"][0]["kind"] == "missing_trials"


def test_holm_over_secondary_family_and_fisher(make_study):
    text = protocol_text(**{"hypotheses.secondary": [
        {"name": "a", "treatment": "full", "control": "neither", "alternative": "two-sided"},
        {"name": "b", "treatment": "jerk_only", "control": "generic", "alternative": "two-sided",
         "test": "fisher", "interval": "wald"},
    ]})  # fmt: skip
    st = make_study(text)
    st.append(st.records(COUNTS))
    r = verdict(st.ledger)
    a, b = r["hypotheses"][1], r["hypotheses"][2]
    from scipy.stats import fisher_exact
    from statsmodels.stats.multitest import multipletests

    pb = fisher_exact([[15, 1], [11, 5]])[1]
    assert b["p_value"] == pytest.approx(pb)
    adj = multipletests([a["p_value"], b["p_value"]], method="holm")[1]
    assert [a["p_adjusted"], b["p_adjusted"]] == [pytest.approx(x) for x in adj]
    lo, hi = confint_proportions_2indep(15, 16, 11, 16, method="wald", compare="diff")
    assert (b["low"], b["high"]) == (pytest.approx(lo), pytest.approx(hi))


def test_paper_counts_file_and_between_studies_identity():
    counts = read_counts(data_path("paper", "fig2_counts.csv"))
    assert counts["jerk_only"] == (70, 80) and counts["neither"] == (66, 80)
    same = between_studies((70, 80, 66, 80), (70, 80, 66, 80), 0.05)
    assert same["difference"] == 0 and same["p_value"] == pytest.approx(1.0)


def test_between_studies_does_not_collapse_at_zero_successes():
    # the quickstart's 0/4 vs 0/4 against the paper's 70/80 vs 66/80: Wald variances were 0 on
    # the replication side (interval -16.04 to +6.04, narrower than the replication's own);
    # the MOVER interval is at least as wide as the replication's Newcombe interval
    from mpreg.analysis.intervals import newcombe_difference

    b = between_studies((0, 4, 0, 4), (70, 80, 66, 80), 0.05)
    _, lo, hi = newcombe_difference(0, 4, 0, 4)
    assert b["high"] - b["low"] >= hi - lo > 0.9
    assert b["low"] < 0 < b["high"] and b["p_value"] > 0.5
