"""The random-intercept logistic GLMM against lme4's published fit of the cbpp data, and on a
simulated study of study v3's shape."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from mpreg.analysis.glmm import fit, glmm

DATA = Path(__file__).parent / "data" / "cbpp.csv"


def _cbpp():
    with DATA.open() as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    X = np.array([[1.0] + [float(r["period"] == p) for p in "234"] for r in rows])
    k = np.array([float(r["incidence"]) for r in rows])
    n = np.array([float(r["size"]) for r in rows])
    return X, k, n, np.array([int(r["herd"]) - 1 for r in rows])


def test_laplace_matches_lme4_cbpp():
    # lme4 (Bates et al. 2015), ?cbpp / glmer example, Laplace:
    # glmer(cbind(incidence, size - incidence) ~ period + (1 | herd), binomial)
    # fixed -1.3983 -0.9919 -1.1282 -1.5797 (SE 0.2312 0.3032 0.3228 0.4220),
    # herd variance 0.4123, logLik -92.03
    f = fit(*_cbpp(), nodes=1)
    assert f["converged"]
    np.testing.assert_allclose(f["beta"], [-1.3983, -0.9919, -1.1282, -1.5797], atol=2e-3)
    assert f["sigma"] ** 2 == pytest.approx(0.4123, abs=2e-3)
    assert f["loglik"] == pytest.approx(-92.03, abs=0.01)
    np.testing.assert_allclose(
        np.sqrt(np.diag(f["cov"])), [0.2312, 0.3032, 0.3228, 0.4220], rtol=0.02
    )


def test_quadrature_converges_and_beats_laplace():
    args = _cbpp()
    f15, f25 = fit(*args, nodes=15), fit(*args, nodes=25)
    np.testing.assert_allclose(f15["beta"], f25["beta"], atol=1e-5)
    assert f15["loglik"] == pytest.approx(f25["loglik"], abs=1e-6)
    # AGQ is the (near-)exact likelihood; at the Laplace optimum it differs from Laplace's
    assert abs(f15["loglik"] - fit(*args, nodes=1)["loglik"]) > 1e-3


def test_recovers_the_truth_on_a_large_simulated_study():
    rng = np.random.default_rng(5)
    runs, per, sigma = 60, 40, 0.6
    beta = np.array([0.3, -0.8])
    X, k, n, g = [], [], [], []
    for r in range(runs):
        u = rng.normal(0, sigma)
        treated = float(r % 2)
        for cond in (0.0, 1.0):
            eta = beta[0] + beta[1] * treated + 0.2 * cond + u
            X.append([1.0, treated, cond])
            k.append(rng.binomial(per, 1 / (1 + math.exp(-eta))))
            n.append(per)
            g.append(r)
    f = fit(np.array(X), np.array(k, float), np.array(n, float), np.array(g))
    se = np.sqrt(np.diag(f["cov"]))
    assert abs(f["beta"][1] - beta[1]) < 3 * se[1]
    assert abs(f["sigma"] - sigma) < 0.25


def test_report_block_on_cells():
    cells = []
    rng = np.random.default_rng(2)
    for s, p in (("a", 0.6), ("b", 0.4)):
        for _run in range(3):
            for c in ("x", "y"):
                cells.append(
                    {
                        "setting": s,
                        "condition": c,
                        "checkpoint_id": len(cells) // 2 + 1,
                        "successes": int(rng.binomial(30, p)),
                        "trials": 30,
                    }
                )
    out = glmm(
        cells,
        ["a", "b"],
        ["x", "y"],
        [{"name": "H", "treatment": "a", "control": "b", "alternative": "larger"}],
    )
    assert out["fitted"] and out["df"] == 4 and out["runs"] == 6
    row = out["comparisons"][0]
    assert row["low"] < row["log_odds_ratio"] < row["high"]
    assert row["odds_ratio"] == pytest.approx(math.exp(row["log_odds_ratio"]))
    assert glmm(cells[:2], ["a"], ["x", "y"], [])["reason"].startswith("needs more")
