"""The between-run ICC: a published worked example, closed-form cases, statsmodels' ANOVA and
a beta-binomial simulation."""

from __future__ import annotations

import numpy as np
import pytest

from mpreg.analysis.icc import binary_icc, icc_from_mean_squares, training_run_icc
from mpreg.ledger.errors import MpregError

# Shrout & Fleiss (1979), Table 2: 6 targets rated by 4 judges. Their ICC(1,1) is 0.17; the
# R package psych gives F = 1.79 (5, 18), p = 0.165 and the 95% interval [-0.13, 0.72].
SHROUT_FLEISS = np.array(
    [[9, 2, 5, 8], [6, 1, 3, 2], [8, 4, 6, 8], [7, 1, 2, 6], [10, 5, 6, 9], [6, 2, 4, 7]], float
)


def test_shrout_fleiss_worked_example():
    y = SHROUT_FLEISS
    k = y.shape[1]
    means = y.mean(axis=1)
    msb = k * ((means - y.mean()) ** 2).sum() / (y.shape[0] - 1)
    msw = ((y - means[:, None]) ** 2).sum() / (y.size - y.shape[0])
    r = icc_from_mean_squares(msb, msw, 5, 18, k)
    assert round(r["icc"], 2) == 0.17
    assert round(r["f"], 2) == 1.79
    assert r["p_value"] == pytest.approx(0.1647, abs=5e-4)
    assert (round(r["low"], 2), round(r["high"], 2)) == (-0.13, 0.72)


def test_binary_closed_form():
    # 3/4 and 1/4: p = 0.5, MSB = 4 (0.25^2) 2 / 1 = 0.5, MSW = 2 * 4 * 0.1875 / 6 = 0.25,
    # n0 = 4: rho = (0.5 - 0.25) / (0.5 + 3 * 0.25) = 0.2
    r = binary_icc({"a": [(3, 4), (1, 4)]})
    assert (r["msb"], r["msw"], r["n0"]) == (0.5, 0.25, 4.0)
    assert r["icc"] == pytest.approx(0.2)
    assert r["low"] < 0.2 < r["high"]
    # identical runs: MSB = 0, the estimator's floor -1 / (n0 - 1)
    r = binary_icc({"a": [(2, 4), (2, 4)]})
    assert r["icc"] == pytest.approx(-1 / 3)
    # every run pure but runs differ: all variance between runs
    assert binary_icc({"a": [(4, 4), (0, 4)]})["icc"] == 1.0
    # every trial the same outcome: undefined
    assert binary_icc({"a": [(4, 4), (4, 4)]})["icc"] is None


def _expand(groups):
    rows = []
    for s, runs in groups.items():
        for i, (k, n) in enumerate(runs):
            rows += [(s, f"{s}{i}", 1.0)] * k + [(s, f"{s}{i}", 0.0)] * (n - k)
    return rows


@pytest.mark.parametrize(
    "groups",
    [
        {"neither": [(16, 40), (6, 40)]},
        {"neither": [(16, 40), (6, 40), (9, 35)], "jerk_only": [(30, 40), (22, 38)]},
    ],
)
def test_mean_squares_agree_with_statsmodels_anova(groups):
    """MSB (runs within settings) and MSW are one-way / nested ANOVA mean squares."""
    import pandas as pd
    import statsmodels.formula.api as smf
    from statsmodels.stats.anova import anova_lm

    df = pd.DataFrame(_expand(groups), columns=["setting", "run", "y"])
    r = binary_icc(groups)
    if len(groups) == 1:
        table = anova_lm(smf.ols("y ~ C(run)", df).fit())
        ss_b, df_b = table.loc["C(run)", "sum_sq"], table.loc["C(run)", "df"]
    else:  # runs within settings: the run model against the setting model
        runs_fit = smf.ols("y ~ C(run)", df).fit()
        table = anova_lm(runs_fit)
        cmp = anova_lm(smf.ols("y ~ C(setting)", df).fit(), runs_fit)
        ss_b, df_b = cmp.loc[1, "ss_diff"], cmp.loc[1, "df_diff"]
    assert r["df_between"] == df_b
    assert r["msb"] == pytest.approx(ss_b / df_b)
    assert r["msw"] == pytest.approx(table.loc["Residual", "mean_sq"])
    assert r["df_within"] == table.loc["Residual", "df"]


def test_recovers_a_known_icc_from_beta_binomial_runs():
    from scipy.stats import betabinom

    rng = np.random.default_rng(3)
    p, rho = 0.7, 0.15
    ab = 1 / rho - 1
    groups = {
        s: [(int(k), 30) for k in betabinom(30, p * ab, (1 - p) * ab).rvs(200, random_state=rng)]
        for s in ("a", "b")
    }
    r = binary_icc(groups)
    assert r["icc"] == pytest.approx(rho, abs=0.04)
    assert r["low"] < r["icc"] < r["high"] and r["high"] - r["low"] < 0.1
    assert r["runs"] == 400 and r["df_between"] == 398


def test_interval_coverage_at_the_study_design():
    """The F-based interval covers a known ICC about 95% of the time at 2 settings x 3 runs x
    40 trials (binary data: the interval is an approximation, so this is checked)."""
    from scipy.stats import betabinom

    rng = np.random.default_rng(11)
    p, rho, reps = 0.7, 0.1, 1000
    ab = 1 / rho - 1
    k = betabinom(40, p * ab, (1 - p) * ab).rvs(size=(reps, 2, 3), random_state=rng)
    covered = 0
    for study in k:
        r = binary_icc({s: [(int(x), 40) for x in study[i]] for i, s in enumerate("ab")})
        covered += r["low"] <= rho <= r["high"]
    # binomial SE of the coverage at 1000 replicates: 0.007
    assert 0.925 <= covered / reps <= 0.975


def test_report_block_and_refusals():
    runs = [
        {"setting": "neither", "successes": 16, "trials": 40},
        {"setting": "neither", "successes": 6, "trials": 40},
        {"setting": "full", "successes": 20, "trials": 80},
    ]
    block = training_run_icc(runs)
    assert block["pooled"]["settings"] == ["neither"]  # full has one run: no contrast
    assert [r["setting"] for r in block["per_setting"]] == ["neither"]
    assert block["pooled"]["icc"] == pytest.approx(block["per_setting"][0]["icc"])
    assert block["pooled"]["icc"] > 0 and block["pooled"]["p_value"] < 0.05
    assert training_run_icc(runs[2:]) is None
    with pytest.raises(MpregError, match="at least 2 training runs"):
        binary_icc({"a": [(1, 4)]})
    with pytest.raises(MpregError, match="2 trials in one run"):
        binary_icc({"a": [(1, 1), (0, 1)]})


def test_report_gives_the_between_run_icc(ledger_path, tmp_path):
    """The report on a real ledger (2 checkpoints per setting): the ICC of its trials, in the
    JSON, the Markdown and the HTML."""
    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R
    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{ledger_path}"
    ds = C.from_ledger(url)
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    icc = doc["training_runs"]["icc"]
    groups: dict = {}
    with Ledger.open(url) as lg:
        for t in lg.trials():
            if t["excluded"]:
                continue
            g = groups.setdefault(t["setting"], {}).setdefault(t["checkpoint_id"], [0, 0])
            g[0] += int(t["effective_success"])
            g[1] += 1
    expect = binary_icc({s: [tuple(v) for v in g.values()] for s, g in groups.items()})
    assert icc["pooled"]["icc"] == pytest.approx(expect["icc"])
    assert (icc["pooled"]["low"], icc["pooled"]["high"]) == pytest.approx(
        (expect["low"], expect["high"])
    )
    assert len(icc["per_setting"]) == 5 and icc["pooled"]["runs"] == 10
    R.write(doc, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Between-run intraclass correlation" in md and "pooled (5 settings)" in md
    assert "Between-run intraclass correlation" in (tmp_path / "out" / "report.html").read_text()


def test_report_without_repeated_runs_has_no_icc(tmp_path):
    import hashlib

    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R
    from mpreg.ledger.store import Ledger

    with Ledger.init(f"sqlite:///{tmp_path / 'one.db'}") as lg:
        records = []
        for i, setting in enumerate(("full", "neither")):
            sha = hashlib.sha256(setting.encode()).hexdigest()
            cid = lg.register_checkpoint(sha, setting, training_seed=0)
            records += [
                {"setting": setting, "condition": "seen", "seed": 10 * i + j, "checkpoint": cid,
                 "success": j % 2 == 0, "abort": False, "runner": "sim"}
                for j in range(6)
            ]  # fmt: skip
        lg.append_trials(records)
    ds = C.from_ledger(f"sqlite:///{tmp_path / 'one.db'}")
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    assert doc["training_runs"]["icc"] is None
    assert R.icc_table(doc) is None
