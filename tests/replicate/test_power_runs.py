"""Run-level power: the closed form equals statsmodels' t-test power, and agrees with the
beta-binomial simulation where both apply."""

from __future__ import annotations

import math

import pytest
from statsmodels.stats.power import TTestIndPower

from mpreg.analysis.power_runs import (
    power_closed,
    power_simulated,
    run_level_power,
    runs_needed_closed,
)


@pytest.mark.parametrize("sided", ["one-sided", "two-sided"])
def test_closed_form_is_the_two_sample_t_power(sided):
    # p0, p1 symmetric about 0.5: equal run-rate variances, so the pooled-t power is
    # statsmodels' TTestIndPower at d = (p1 - p0) / sd_run, 2k - 2 df
    p0, p1, m, rho, k = 0.4, 0.6, 64, 0.05, 4
    sd = math.sqrt(0.24 * (1 + (m - 1) * rho) / m)
    alt = "larger" if sided == "one-sided" else "two-sided"
    want = TTestIndPower().power(0.2 / sd, nobs1=k, alpha=0.05, ratio=1.0, alternative=alt)
    assert power_closed(p0, p1, 0.05, k, m, rho, sided) == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize(("p0", "p1", "k", "rho"), [(0.52, 0.71, 3, 0.033), (0.5, 0.6, 8, 0.1)])
def test_simulation_agrees_with_the_closed_form(p0, p1, k, rho):
    closed = power_closed(p0, p1, 0.05, k, 64, rho, "two-sided")
    sim, se = power_simulated(p0, p1, 0.05, k, 64, rho, "two-sided", n_sim=20000, seed=3)
    assert abs(sim - closed) < 4 * se + 0.01


def test_runs_needed_and_the_block():
    k = runs_needed_closed(0.53, 0.63, 0.05, 64, 0.06, 0.8)
    assert power_closed(0.53, 0.63, 0.05, k, 64, 0.06) >= 0.8
    assert power_closed(0.53, 0.63, 0.05, k - 1, 64, 0.06) < 0.8
    out = run_level_power(0.52, 0.71, 0.05, 3, 64, 0.033, n_sim=4000, sidedness="two-sided")
    assert out["df"] == 4 and out["runs_needed_simulated"] == out["runs_needed_closed_form"]
    assert abs(out["power_simulated"] - out["power_closed_form"]) < 0.03
    # no between-run variance: more trials per run keep helping
    assert power_closed(0.5, 0.6, 0.05, 3, 400, 0.0) > power_closed(0.5, 0.6, 0.05, 3, 64, 0.0)
