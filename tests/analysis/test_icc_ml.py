"""Beta-binomial ML ICC: the likelihood against scipy's betabinom, recovery of a known rho,
the boundary, and study v3's runs (ML 0.017 beside the ANOVA 0.033)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import betabinom

from mpreg.analysis.icc_ml import _ll, icc_ml

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


def test_loglik_is_scipys_betabinom():
    k, n = np.array([3.0, 9.0, 5.0]), np.array([10.0, 12.0, 10.0])
    mu, rho = 0.4, 0.2
    s = (1 - rho) / rho
    assert _ll(k, n, mu, rho) == pytest.approx(betabinom.logpmf(k, n, mu * s, (1 - mu) * s).sum())


def test_recovers_rho_and_covers_it():
    rng = np.random.default_rng(11)
    rho, mu = 0.1, 0.45
    s = (1 - rho) / rho
    runs = []
    for setting in ("a", "b", "c"):
        for p in rng.beta(mu * s, (1 - mu) * s, size=40):
            runs.append({"setting": setting, "successes": int(rng.binomial(64, p)), "trials": 64})
    out = icc_ml(runs)
    assert out["estimated"] and out["low"] < rho < out["high"]
    assert out["icc"] == pytest.approx(rho, abs=0.04)


def test_binomial_runs_give_the_boundary():
    runs = [{"setting": "a", "successes": 20, "trials": 40} for _ in range(4)]
    out = icc_ml(runs)
    assert out["icc"] == 0.0 and out["low"] == 0.0 and out["high"] > 0


def test_study_v3_runs():
    with (RESULTS / "training_runs.csv").open() as f:
        runs = list(csv.DictReader(f))
    out = icc_ml(runs)
    assert out["icc"] == pytest.approx(0.0171, abs=5e-4)  # the 0.017 (ANOVA: 0.033)
    assert out["low"] < out["icc"] < out["high"] < 0.2


def test_profile_means_maximise_scipys_betabinom():
    """The profile's per-setting means (Newton, every setting at once) are the maxima of
    scipy's betabinom likelihood, with unequal runs and a setting of one outcome left out."""
    from scipy.optimize import minimize_scalar

    from mpreg.analysis.icc_ml import _mu_hat, _Runs

    groups = [
        (np.array([3.0, 9.0, 5.0]), np.array([10.0, 12.0, 10.0])),
        (np.array([0.0, 0.0]), np.array([8.0, 9.0])),
        (np.array([30.0, 41.0, 20.0, 35.0]), np.array([64.0, 64.0, 40.0, 70.0])),
    ]
    r = _Runs(groups)
    assert r.g == 2
    for rho in (0.02, 0.3):
        s = (1 - rho) / rho
        mu = _mu_hat(r, rho)
        for got, (k, n) in zip(mu, (groups[0], groups[2]), strict=True):
            res = minimize_scalar(
                lambda m, k=k, n=n, s=s: -betabinom.logpmf(k, n, m * s, (1 - m) * s).sum(),
                bounds=(1e-6, 1 - 1e-6), method="bounded", options={"xatol": 1e-10},
            )  # fmt: skip
            assert got == pytest.approx(res.x, abs=1e-6)
