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
