"""Power of a run-level primary test: training runs, not trials, are the observations.

Each arm has k training runs of m trials; a run's success probability varies between runs with
intraclass correlation rho (beta-binomial), so a run's success rate has variance
``p (1 - p) (1 + (m - 1) rho) / m`` (Donner & Klar 2000). The run-level test compares the two
arms' run rates with a two-sample t-test (pooled variance) on 2k - 2 degrees of freedom:

* **closed form**: power from the noncentral t distribution (scipy ``nct``), noncentrality
  ``(p1 - p0) / sqrt((v0 + v1) / k)``; runs needed = the smallest k reaching the target;
* **simulation**: ``n_sim`` studies drawn from the beta-binomial at rho (run probabilities
  ``Beta(p (1 - rho)/rho, (1 - p)(1 - rho)/rho)``, binomial trials), each tested with scipy's
  ``ttest_ind`` on the run rates (vectorised over studies; a study whose runs all share one
  rate does not reject); power with its Monte Carlo standard error, and runs needed by
  searching k from the closed form's answer. The two agree where the closed form's normal
  approximation holds (tests/replicate/test_power_runs.py).

The exact permutation test on run rates cannot reject below its floor: with 3 runs per arm its
two-sided p is at least 0.10, so its power at alpha 0.05 is 0 whatever the effect.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

METHOD = (
    "two-sample t-test on run success rates, 2k - 2 df: closed form by the noncentral t "
    "(run-rate variance p(1-p)(1 + (m-1) rho)/m), simulation by beta-binomial studies at rho"
)
MAX_RUNS = 1000


def _var(p: float, m: float, rho: float) -> float:
    return p * (1 - p) * (1 + (m - 1) * rho) / m


def power_closed(
    p0: float,
    p1: float,
    alpha: float,
    runs: int,
    m: float,
    rho: float,
    sidedness: str = "one-sided",
) -> float:
    """Noncentral-t power of the run-level t-test (one-sided: in the direction of p1 - p0)."""
    from scipy.stats import nct
    from scipy.stats import t as t_dist

    if runs < 2:
        return float("nan")
    df = 2 * runs - 2
    ncp = abs(p1 - p0) / math.sqrt((_var(p0, m, rho) + _var(p1, m, rho)) / runs)
    if sidedness == "one-sided":
        return float(nct.sf(t_dist.ppf(1 - alpha, df), df, ncp))
    q = t_dist.ppf(1 - alpha / 2, df)
    return float(nct.sf(q, df, ncp) + nct.cdf(-q, df, ncp))


def runs_needed_closed(
    p0: float,
    p1: float,
    alpha: float,
    m: float,
    rho: float,
    target: float,
    sidedness: str = "one-sided",
) -> int | None:
    """Smallest runs per arm with closed-form power >= target (None beyond MAX_RUNS)."""
    for k in range(2, MAX_RUNS + 1):
        if power_closed(p0, p1, alpha, k, m, rho, sidedness) >= target:
            return k
    return None


def power_simulated(
    p0: float,
    p1: float,
    alpha: float,
    runs: int,
    m: int,
    rho: float,
    sidedness: str = "one-sided",
    n_sim: int = 4000,
    seed: int = 20261217,
) -> tuple[float, float]:
    """(power, Monte Carlo SE) of the run-level t-test over beta-binomial studies."""
    from scipy.stats import ttest_ind

    rng = np.random.default_rng(seed)

    def rates(p: float) -> np.ndarray:
        if rho <= 0:
            probs = np.full((n_sim, runs), p)
        else:
            s = (1 - rho) / rho
            probs = rng.beta(p * s, (1 - p) * s, size=(n_sim, runs))
        return rng.binomial(int(m), probs) / m

    r0, r1 = rates(p0), rates(p1)
    if sidedness == "one-sided":
        alt = "greater" if p1 > p0 else "less"
    else:
        alt = "two-sided"
    import warnings

    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # studies whose runs share one rate
        p = ttest_ind(r1, r0, axis=1, alternative=alt).pvalue
    power = float(np.mean(np.nan_to_num(p, nan=1.0) < alpha))
    return power, math.sqrt(power * (1 - power) / n_sim)


def run_level_power(
    p0: float,
    p1: float,
    alpha: float,
    runs: int,
    trials_per_run: float,
    icc: float,
    target: float = 0.8,
    sidedness: str = "one-sided",
    n_sim: int = 0,
    seed: int = 20261217,
) -> dict[str, Any]:
    """The ``replicate power`` run-level block: closed form, and simulation when n_sim > 0."""
    rho = max(0.0, float(icc))
    m = float(trials_per_run)
    out: dict[str, Any] = {
        "runs_per_arm": runs,
        "trials_per_run": m,
        "icc_used": rho,
        "df": 2 * runs - 2,
        "sidedness": sidedness,
        "target_power": target,
        "method": METHOD,
        "power_closed_form": power_closed(p0, p1, alpha, runs, m, rho, sidedness)
        if runs >= 2
        else None,
        "runs_needed_closed_form": runs_needed_closed(p0, p1, alpha, m, rho, target, sidedness),
        "simulations": n_sim,
        "seed": seed if n_sim else None,
        "power_simulated": None,
        "power_simulated_se": None,
        "runs_needed_simulated": None,
        "note": "the exact permutation test cannot reject below its floor (3 vs 3 runs: "
        "two-sided p >= 0.10): its power at alpha 0.05 is 0 with 3 runs per arm",
    }
    if n_sim > 0 and runs >= 2:
        mi = max(1, round(m))
        pw, se = power_simulated(p0, p1, alpha, runs, mi, rho, sidedness, n_sim, seed)
        out["power_simulated"], out["power_simulated_se"] = pw, se
        k = out["runs_needed_closed_form"] or 2
        k = max(2, k)
        # walk down while the simulated power still reaches the target, then up until it does
        while (
            k > 2
            and power_simulated(p0, p1, alpha, k - 1, mi, rho, sidedness, n_sim, seed)[0] >= target
        ):
            k -= 1
        while (
            k <= MAX_RUNS
            and power_simulated(p0, p1, alpha, k, mi, rho, sidedness, n_sim, seed)[0] < target
        ):
            k += 1
        out["runs_needed_simulated"] = k if k <= MAX_RUNS else None
    return out
