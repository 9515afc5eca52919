"""The executed-motion mechanism (analysis/mechanism.py): did the metric fall, does it mediate
success; real statsmodels on small synthetic datasets, and the report's section."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from mpreg.analysis import counts as C
from mpreg.analysis import mechanism as M
from mpreg.analysis import report as R

_spec = importlib.util.spec_from_file_location(
    "analysis_conftest_for_mechanism", Path(__file__).with_name("conftest.py")
)
_conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_conftest)
build_ledger = _conftest.build_ledger  # the fixture ledger's builder, any size


def dataset(
    seed: int,
    lower: float = 1.0,
    drive: float = 1.5,
    checkpoints: int = 4,
    per_checkpoint: int = 40,
    checkpoint_sd: float = 0.0,
):
    """Trials of two arms: treatment lowers the metric by ``lower``; each unit of metric
    lowers the log-odds of success by ``drive``; checkpoints shift the metric by N(0, sd)."""
    rng = np.random.default_rng(seed)
    rows = []
    for arm in (0, 1):
        for k in range(checkpoints):
            shift = rng.normal(0, checkpoint_sd)
            for i in range(per_checkpoint):
                metric = 3.0 - lower * arm + shift + rng.normal(0, 0.7)
                p = 1 / (1 + np.exp(-(1.0 - drive * (metric - 2.5))))
                rows.append((metric, float(rng.random() < p), arm, 100 * arm + k, i % 3))
    a = np.array(rows)
    return a[:, 0], a[:, 1], a[:, 2].astype(int), a[:, 3].astype(int), a[:, 4].astype(int)


def direct_mediation(metric, success, treated, groups, conditions, seed, alpha=0.05):
    """statsmodels' Mediation called directly, designs built here (not by the wrapper)."""
    import statsmodels.api as sm
    from statsmodels.stats.mediation import Mediation

    dummies = [(conditions == c).astype(float) for c in (1, 2)]
    x_out = np.column_stack([np.ones_like(metric), treated.astype(float), metric, *dummies])
    x_med = np.column_stack([np.ones_like(metric), treated.astype(float), *dummies])
    kw = {"cov_type": "cluster", "cov_kwds": {"groups": groups}}
    med = Mediation(
        sm.GLM(success, x_out, family=sm.families.Binomial()),
        sm.OLS(metric, x_med),
        exposure=(1, 1),
        mediator=2,
        outcome_fit_kwargs=kw,
        mediator_fit_kwargs=kw,
    )
    return med.fit(method="parametric", n_rep=1000, rng=np.random.default_rng(seed)).summary(
        alpha=alpha
    )


def test_treatment_lowers_the_metric_and_the_metric_drives_success():
    metric, success, treated, groups, conds = dataset(seed=11)
    out = M.compare(metric, success, treated, groups, conds)
    d = out["difference"]
    assert d["estimated"] and d["estimate"] < 0 and d["high"] < 0, d
    assert d["n_trials"] == 320 and d["n_checkpoints"] == 8
    assert out["treatment_arm"]["median"] < out["control_arm"]["median"]
    assert out["mann_whitney"]["rank_biserial"] < 0 and out["mann_whitney"]["p_value"] < 0.01
    m = out["mediation"]
    assert m["estimated"] and m["reason"] is None
    # Lower metric -> more success, and treatment lowers the metric: a positive ACME.
    assert m["acme"]["estimate"] > 0 and m["acme"]["low"] > 0, m["acme"]
    assert m["total"]["estimate"] > 0
    print("case (a)", d["estimate"], d["low"], d["high"], m["acme"], m["ade"], m["total"])


def test_a_metric_unrelated_to_success_mediates_nothing():
    metric, success, treated, groups, conds = dataset(seed=12, drive=0.0)
    m = M.mediation(success, treated, metric, groups, conds)
    assert m["estimated"]
    assert m["acme"]["low"] <= 0 <= m["acme"]["high"], m["acme"]
    print("case (b)", m["acme"])


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:cov_type not fully supported")
def test_the_wrapper_equals_a_direct_statsmodels_mediation_call():
    metric, success, treated, groups, conds = dataset(seed=13)
    m = M.mediation(success, treated, metric, groups, conds, confidence=0.9)
    direct = direct_mediation(metric, success, treated, groups, conds, M.SEED, alpha=0.1)
    for key, row in [("acme", "ACME (average)"), ("ade", "ADE (average)"),
                     ("total", "Total effect"),
                     ("proportion_mediated", "Prop. mediated (average)")]:  # fmt: skip
        want = [float(v) for v in direct.loc[row]]
        got = [m[key][k] for k in ("estimate", "low", "high", "p_value")]
        assert got == pytest.approx(want, rel=1e-12, abs=1e-15), key
    # A different seed gives different draws, so the comparison above can fail.
    other = direct_mediation(metric, success, treated, groups, conds, M.SEED + 1, alpha=0.1)
    assert float(other.loc["ACME (average)"].iloc[1]) != m["acme"]["low"]


def test_the_clustered_interval_is_wider_when_checkpoints_differ():
    from statsmodels.regression.linear_model import OLS

    metric, _, treated, groups, conds = dataset(seed=14, checkpoints=6, checkpoint_sd=1.0)
    d = M.metric_difference(metric, treated, groups, conds)
    x = np.column_stack([np.ones_like(metric), treated, conds == 1, conds == 2]).astype(float)
    naive = np.asarray(OLS(metric, x).fit().conf_int(0.05))[1]
    assert (d["iid_low"], d["iid_high"]) == pytest.approx(tuple(naive))
    assert d["high"] - d["low"] > 1.5 * (naive[1] - naive[0]), d
    print("case (d)", d["low"], d["high"], "naive", naive)


def test_insufficient_data_gives_reasons_not_exceptions():
    metric, success, treated, groups, conds = dataset(seed=15, per_checkpoint=2)
    out = M.compare(metric, success, treated, groups, conds)
    assert not out["difference"]["estimated"] and not out["mediation"]["estimated"]
    assert "8 trial(s) with the metric (< 10)" in out["mediation"]["reason"]
    assert "(< 10)" in out["difference"]["reason"]
    assert out["mann_whitney"] is not None  # the rank test needs no minimum

    metric, success, treated, groups, conds = dataset(seed=16)
    every = M.mediation(np.ones_like(success), treated, metric, groups, conds)
    assert not every["estimated"] and "not both present (every trial succeeded)" in every["reason"]

    one_ckpt = np.where(treated == 1, 1, groups)  # one checkpoint in the treatment arm
    m = M.mediation(success, treated, metric, one_ckpt, conds)
    assert not m["estimated"] and "treatment arm has 1 checkpoint(s) (< 2)" in m["reason"]

    separated = (metric < 2.5).astype(float)  # the metric predicts success perfectly
    m = M.mediation(separated, treated, metric, groups, conds)
    assert not m["estimated"] and "fit failed" in m["reason"] and "eparation" in m["reason"]

    flat = M.compare(np.ones_like(metric), success, treated, groups, conds)
    assert flat["difference"]["reason"] == flat["mediation"]["reason"]
    assert flat["mediation"]["reason"] == "the metric takes one value only"

    # A condition with one outcome only is left out of the fit and named.
    s2 = success.copy()
    s2[conds == 2] = 1.0
    m = M.mediation(s2, treated, metric, groups, conds)
    assert m["estimated"] and m["dropped_conditions"] == [
        {"condition": 2, "trials": int((conds == 2).sum()), "successes": int((conds == 2).sum())}
    ]
    assert m["n_trials"] == int((conds != 2).sum())


@pytest.mark.slow
def test_report_has_the_mechanism_section(ledger_path, tmp_path):
    ds = C.from_ledger(f"sqlite:///{ledger_path}")
    try:
        doc = R.build(ds, mediation=True)
    finally:
        ds.ledger.close()
    mech = doc["mechanism"]
    assert mech["metrics"] == ["executed_jerk_rms"] and "paper's hypotheses" in mech["pairs_from"]
    # no protocol in scope: the paper's H1-H5 (data/protocols/paper-replication.toml)
    assert [(r["treatment"], r["control"]) for r in mech["comparisons"]] == [
        ("jerk_only", "neither"), ("full", "neither"), ("full", "jerk_only"),
        ("curvature_only", "neither"), ("jerk_only", "generic"),
    ]  # fmt: skip
    first = mech["comparisons"][0]
    assert first["treatment_arm"]["n"] == 80 and first["treatment_arm"]["checkpoints"] == 2
    assert first["difference"]["estimated"] and first["mediation"]["estimated"]
    assert first["mediation"]["n_trials"] == 160 and first["mediation"]["n_checkpoints"] == 4
    assert mech["caveat"] == M.CAVEAT and "independent" in mech["independence_note"]
    md = R.markdown(doc)
    for text in ("## Executed motion: did the metric fall under treatment?",
                 "## Executed motion: does the metric mediate success? (descriptive)",
                 "## Executed-motion mechanism", "post-treatment outcomes",
                 "MW p (trials independent)"):  # fmt: skip
        assert text in md, text
    assert "post-treatment outcomes" in R.html_report(doc)
    out = tmp_path / "out"
    R.write(doc, out)
    with (out / "mechanism.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5 and list(rows[0]) == M.CSV_COLUMNS
    assert float(rows[0]["acme"]) == pytest.approx(first["mediation"]["acme"]["estimate"])


def test_report_on_too_few_trials_states_why(tmp_path):
    build_ledger(tmp_path / "small.db", per_cell=1).close()  # 8 trials per setting
    ds = C.from_ledger(f"sqlite:///{tmp_path / 'small.db'}")
    try:
        doc = R.build(ds, mediation=True)
    finally:
        ds.ledger.close()
    rows = doc["mechanism"]["comparisons"]
    assert rows and all(not r["mediation"]["estimated"] for r in rows)
    assert all("(< 10)" in r["mediation"]["reason"] for r in rows)
    assert "not estimated: the treatment arm has 8 trial(s)" in R.markdown(doc)


def test_report_uses_the_protocols_hypotheses(tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "replicate"))
    from replicate_synth import Study

    study = Study(tmp_path)
    try:
        recs = study.records()
        rng = np.random.default_rng(5)
        for r in recs:
            r["executed_jerk_rms"] = float(rng.gamma(4, 0.5))
            r["log_dimensionless_jerk"] = float(rng.normal(-8, 1))
        study.append(recs)
        ds = C.from_ledger(study.url)
        doc = R.build(ds, mediation=True)
        ds.ledger.close()
    finally:
        study.ledger.close()
    p = study.protocol
    mech = doc["mechanism"]
    assert mech["metrics"] == ["executed_jerk_rms", "log_dimensionless_jerk"]
    assert "protocol" in mech["pairs_from"]
    want = [(h.name, h.treatment, h.control) for h in (p.primary, *p.secondary)]
    got = [(r["name"], r["treatment"], r["control"]) for r in mech["comparisons"]]
    assert got == [w for w in want for _ in range(2)]
    assert sum(r["treatment_arm"]["n"] for r in mech["comparisons"]) > 0
