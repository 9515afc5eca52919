"""The aggregate statistics for large ledgers (analysis/large_sample.py) equal scipy's
Mann-Whitney U and statsmodels' clustered OLS on the trials themselves, to 1e-9; the report's
mechanism and motion sections use them above LARGE trials and give the libraries' numbers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import mannwhitneyu
from statsmodels.regression.linear_model import OLS

from mpreg.analysis.large_sample import LARGE, mann_whitney, ols_cluster
from mpreg.analysis.mechanism import _design, metric_difference
from mpreg.analysis.mechanism import mann_whitney as report_mann_whitney


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("sizes", [(3000, 2500), (40, 900), (1, 12)])
def test_mann_whitney_is_scipys(ties, sizes):
    rng = np.random.default_rng(sizes[0] + ties)
    x = rng.gamma(4.0, 0.5, sizes[0])
    y = rng.gamma(4.3, 0.5, sizes[1])
    if ties:
        x, y = np.round(x, 1), np.round(y, 1)
    ref = mannwhitneyu(x, y, alternative="two-sided", method="asymptotic")
    u, p = mann_whitney(x, y)
    assert u == float(ref.statistic)
    assert p == pytest.approx(float(ref.pvalue), rel=1e-9, abs=1e-300)


def test_mann_whitney_all_tied_is_p_one():
    assert mann_whitney(np.ones(5), np.ones(7)) == (17.5, 1.0)


def _statsmodels(y, t, c, g, confidence=0.95):
    x, _, _ = _design(t, c)
    model = OLS(y, x)
    res = model.fit(cov_type="cluster", cov_kwds={"groups": g}, use_t=True)
    iid = model.fit()
    a = 1 - confidence
    low, high = np.asarray(res.conf_int(a))[1]
    ilow, ihigh = np.asarray(iid.conf_int(a))[1]
    return {"estimate": res.params[1], "se": res.bse[1], "low": low, "high": high,
            "p_value": res.pvalues[1], "se_iid": iid.bse[1], "iid_low": ilow,
            "iid_high": ihigh}  # fmt: skip


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ols_cluster_is_statsmodels(seed):
    """Unbalanced cells, checkpoint ids that are not 0..G-1, a condition missing from one
    checkpoint, a run effect: every reported quantity equal to 1e-9."""
    rng = np.random.default_rng(seed)
    n = 4000
    ckpts = np.array([7, 11, 12, 40, 41, 99])
    g = ckpts[rng.integers(0, 6, n)]
    t = np.isin(g, ckpts[:3]).astype(int)
    c = rng.choice([0, 1, 2, 3], n, p=[0.4, 0.3, 0.2, 0.1])
    c[(g == 7) & (c == 3)] = 2
    y = (
        rng.gamma(3.0, 1.0, n)
        + 0.3 * t
        + 0.2 * c
        + rng.normal(0, 0.5, 6)[np.searchsorted(ckpts, g)]
    )
    got = ols_cluster(y, t, c, g, 0.9)
    for key, want in _statsmodels(y, t, c, g, 0.9).items():
        assert got[key] == pytest.approx(float(want), rel=1e-9), key
    assert got["n_checkpoints"] == 6


def test_ols_cluster_refuses_a_rank_deficient_design():
    t = np.array([0, 0, 1, 1] * 10)
    with pytest.raises(ValueError, match="rank-deficient"):
        ols_cluster(np.arange(40.0), t, t, np.arange(40) % 4)  # condition = treated


def test_the_report_sections_above_large_give_the_libraries_numbers():
    """metric_difference and the report's Mann-Whitney above LARGE trials: statsmodels' and
    scipy's numbers on the same trials."""
    rng = np.random.default_rng(26)
    n = LARGE + 5000
    g = rng.integers(0, 6, n)
    t = (g < 3).astype(int)
    c = rng.integers(0, 4, n)
    y = rng.gamma(4.0, 0.5, n) + 0.1 * t
    got = metric_difference(y, t, g, c, 0.95)
    assert got["estimated"] and got["n_checkpoints"] == 6
    for key, want in _statsmodels(y, t, c, g).items():
        assert got[key] == pytest.approx(float(want), rel=1e-9), key
    mw = report_mann_whitney(y[t == 1], y[t == 0])
    ref = mannwhitneyu(y[t == 1], y[t == 0], alternative="two-sided")
    assert mw["u"] == float(ref.statistic)
    assert mw["p_value"] == pytest.approx(float(ref.pvalue), rel=1e-9)
