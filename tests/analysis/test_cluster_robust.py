"""CR2 cluster-robust logistic regression: the cell-level adjustment equals the trial-level
matrices, the linear case reproduces the cluster-level (Welch) SE, and the t(G - 2) interval
covers 0.93-0.97 over 2 000 simulated beta-binomial studies of study v3's shape."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import sqrtm
from scipy.stats import t as t_dist

from mpreg.analysis.cluster_robust import compare, cr2_vcov, irls


def _design(runs=3, conds=4):
    X, g = [], []
    for r in range(2 * runs):
        for c in range(conds):
            X.append([1.0, float(r < runs)] + [float(c == j) for j in range(1, conds)])
            g.append(r)
    return np.array(X), np.array(g)


def _trial_level_cr2(X, k, n, mu, groups):
    """CR2 from the trial-level matrices (Bell & McCaffrey 2002), for checking."""
    rows, y, grp, m = [], [], [], []
    for j in range(len(X)):
        for i in range(int(n[j])):
            rows.append(X[j])
            y.append(1.0 if i < k[j] else 0.0)
            grp.append(groups[j])
            m.append(mu[j])
    Xt, y, grp, m = np.array(rows), np.array(y), np.array(grp), np.array(m)
    w = m * (1 - m)
    bread = np.linalg.inv(Xt.T @ (w[:, None] * Xt))
    meat = np.zeros_like(bread)
    for g in np.unique(grp):
        i = grp == g
        B = np.sqrt(w[i])[:, None] * Xt[i]
        H = B @ bread @ B.T
        A = np.real(np.linalg.inv(sqrtm(np.eye(i.sum()) - H)))
        u = B.T @ A @ ((y[i] - m[i]) / np.sqrt(w[i]))
        meat += np.outer(u, u)
    return bread @ meat @ bread


def test_cell_level_equals_trial_level():
    X, g = _design(runs=2, conds=2)
    rng = np.random.default_rng(3)
    n = np.full((1, len(X)), 6.0)
    k = rng.binomial(6, 0.5, size=(1, len(X))).astype(float)
    beta, mu, ok = irls(X, k, n)
    assert ok[0]
    V = cr2_vcov(X, k, n, mu, g)[0]
    np.testing.assert_allclose(V, _trial_level_cr2(X, k[0], n[0], mu[0], g), rtol=1e-8)


def test_linear_case_is_the_cluster_level_welch_se():
    # identity link, one cell per run, equal runs: CR2 SE of the treated coefficient is the
    # unequal-variance SE of the run means (Bell & McCaffrey 2002, Imbens & Kolesar 2016)
    X = np.array([[1.0, 1.0]] * 3 + [[1.0, 0.0]] * 3)
    g = np.arange(6)
    n = np.full((1, 6), 40.0)
    k = np.array([[30.0, 22.0, 27.0, 12.0, 20.0, 15.0]])
    beta, mu, _ = irls(X, k, n, link="identity")
    V = cr2_vcov(X, k, n, mu, g, link="identity")[0]
    rates = k[0] / 40
    welch = np.sqrt(rates[:3].var(ddof=1) / 3 + rates[3:].var(ddof=1) / 3)
    assert beta[0, 1] == pytest.approx(rates[:3].mean() - rates[3:].mean())
    assert np.sqrt(V[1, 1]) == pytest.approx(welch, rel=1e-10)


@pytest.mark.parametrize("rho", [0.01, 0.033, 0.1])
def test_coverage_over_2000_beta_binomial_studies(rho):
    # study v3's shape: 3 + 3 runs, 4 conditions x 16 trials per run
    S, runs, per = 2000, 3, 16
    X, g = _design(runs)
    rng = np.random.default_rng(int(rho * 1000))
    p0, p1 = 0.52, 0.42
    p = np.where(np.arange(2 * runs) < runs, p1, p0)
    s = (1 - rho) / rho
    pr = rng.beta(p * s, (1 - p) * s, size=(S, 2 * runs))
    k = rng.binomial(per, np.repeat(pr, 4, axis=1)).astype(float)
    n = np.full_like(k, per)
    beta, mu, ok = irls(X, k, n)
    se = np.sqrt(cr2_vcov(X, k, n, mu, g)[:, 1, 1])
    truth = np.log(p1 / (1 - p1)) - np.log(p0 / (1 - p0))  # marginal log OR: beta-binomial
    q = t_dist.ppf(0.975, 2 * runs - 2)
    covered = np.abs(beta[:, 1] - truth) <= q * se
    assert ok.mean() > 0.99
    assert 0.93 <= covered[ok].mean() <= 0.97


def test_compare_on_report_cells():
    cells = []
    for s, rates in (("t", (10, 14, 12)), ("c", (20, 24, 18))):
        for r, kk in enumerate(rates):
            for cond in ("x", "y"):
                cells.append(
                    {
                        "setting": s,
                        "condition": cond,
                        "successes": kk,
                        "trials": 32,
                        "checkpoint_id": (s == "t") * 10 + r,
                    }
                )
    out = compare(
        cells, {"name": "H", "treatment": "t", "control": "c", "alternative": "two-sided"}
    )
    assert out["estimated"] and out["df"] == 4 and out["log_odds_ratio"] < 0
    assert out["low"] < out["log_odds_ratio"] < out["high"]
    flat = [dict(c, successes=0) if c["setting"] == "t" else c for c in cells]
    assert "infinite" in compare(flat, {"name": "H", "treatment": "t", "control": "c"})["reason"]
