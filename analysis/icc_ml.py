"""Between-run ICC by maximum likelihood: a beta-binomial model of the training runs.

Each run r of setting s has success probability p_r ~ Beta with mean mu_s and intraclass
correlation rho = 1 / (a + b + 1) shared by every setting; its successes are binomial given
p_r, so k_r ~ BetaBinomial(n_r, mu_s, rho) (Williams 1975; Ridout, Demétrio & Firth 1999,
Biometrics 55:137-148, who compare it with the ANOVA estimator in analysis/icc.py). rho is
estimated by maximising the likelihood over (mu_s, rho) (the point estimate: plain ML). The
interval is the Cox-Reid adjusted profile likelihood interval (Cox & Reid 1987, JRSS B
49:1-39) {rho : 2 (l_A_max - l_A(rho)) <= chi2_1(confidence)}, where
l_A(rho) = l_p(rho) - 1/2 sum_s log I_s(mu_s(rho), rho), l_p maximises each setting's mu
separately (the likelihood separates given rho) and I_s = R n / (mu (1 - mu) (1 + (n - 1) rho))
is the expected (quasi-likelihood) information of setting s's mean over its R runs of n trials
(sum_r n_r for unequal n). The plain profile interval undercovers badly with 15 runs and five
estimated means (0.76 at study v3's shape, tests/analysis/test_coverage_run_level.py); the
adjusted one covers 0.93-0.97. At rho = 0 the model is binomial; an ML estimate on that
boundary is reported as 0, and the interval's lower end is 0 when l_A(0) is within the cut.
With 15 runs the ML and ANOVA estimates can differ by a factor of 2; both are reported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

METHOD = (
    "beta-binomial maximum likelihood over the runs' counts (a mean per setting, one rho), "
    "Cox-Reid adjusted profile-likelihood interval (Williams 1975; Ridout, Demetrio & Firth "
    "1999; Cox & Reid 1987)"
)
RHO_MIN = 1e-7


def _ll(k: np.ndarray, n: np.ndarray, mu: float, rho: float, const: Any = None) -> float:
    """Beta-binomial log-likelihood of one setting's runs (binomial coefficients included;
    ``const``, their logs, may be passed in precomputed)."""
    from scipy.special import betaln, gammaln

    if const is None:
        const = gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)
    if rho <= RHO_MIN:
        return float(np.sum(const + k * math.log(mu) + (n - k) * math.log1p(-mu)))
    s = (1 - rho) / rho
    a, b = mu * s, (1 - mu) * s
    return float(np.sum(const + betaln(k + a, n - k + b) - betaln(a, b)))


class _Runs:
    """The informative settings' runs, concatenated (a setting with one outcome carries no
    information on rho and is left out), with what every profile evaluation reuses."""

    def __init__(self, groups: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        from scipy.special import gammaln

        keep = [(k, n) for k, n in groups if 0.0 < k.sum() / n.sum() < 1.0]
        self.k = np.concatenate([k for k, _ in keep]) if keep else np.zeros(0)
        self.n = np.concatenate([n for _, n in keep]) if keep else np.zeros(0)
        self.idx = (
            np.concatenate([np.full(len(k), i) for i, (k, _) in enumerate(keep)])
            if keep
            else np.zeros(0, int)
        )
        self.g = len(keep)
        self.pooled = np.array([k.sum() / n.sum() for k, n in keep])
        self.const = float(
            np.sum(gammaln(self.n + 1) - gammaln(self.k + 1) - gammaln(self.n - self.k + 1))
        )

    def sums(self, x: np.ndarray) -> np.ndarray:
        """Per-setting sums of a per-run array."""
        return np.bincount(self.idx, weights=x, minlength=self.g)


def _ll_runs(r: _Runs, mu: np.ndarray, rho: float) -> np.ndarray:
    """Each setting's beta-binomial log-likelihood at its mean mu (binomial coefficients left
    out: they are a constant, r.const)."""
    from scipy.special import betaln

    m = mu[r.idx]
    if rho <= RHO_MIN:
        return r.sums(r.k * np.log(m) + (r.n - r.k) * np.log1p(-m))
    s = (1 - rho) / rho
    a, b = m * s, (1 - m) * s
    return r.sums(betaln(r.k + a, r.n - r.k + b) - betaln(a, b))


def _mu_hat(r: _Runs, rho: float) -> np.ndarray:
    """Each setting's ML mean for this rho: Newton's method on the score in mu from the
    pooled rate (the binomial MLE, exact at rho = 0), every setting at once, with step
    halving wherever a step would lower that setting's likelihood."""
    from scipy.special import digamma, polygamma

    mu = r.pooled.copy()
    if rho <= RHO_MIN:
        return mu
    s = (1 - rho) / rho
    k, nk = r.k, r.n - r.k
    cur = _ll_runs(r, mu, rho)
    for _ in range(50):
        m = mu[r.idx]
        a, b = m * s, (1 - m) * s
        g = s * r.sums(digamma(k + a) - digamma(a) - digamma(nk + b) + digamma(b))
        h = (
            s
            * s
            * r.sums(polygamma(1, k + a) - polygamma(1, a) + polygamma(1, nk + b) - polygamma(1, b))
        )
        step = np.where(h < 0, -g / np.where(h < 0, h, -1.0), g * mu * (1 - mu))
        new = mu + step
        for _ in range(40):
            bad = (new <= 0) | (new >= 1)
            new = np.where(bad, mu + (new - mu) / 2, new)
            if not bad.any():
                break
        val = _ll_runs(r, new, rho)
        for _ in range(40):
            worse = val < cur - 1e-13
            if not worse.any():
                break
            new = np.where(worse, mu + (new - mu) / 2, new)
            val = _ll_runs(r, new, rho)
        done = np.all(np.abs(new - mu) < 1e-12)
        mu, cur = new, val
        if done:
            break
    return mu


def _profile(r: _Runs, rho: float, adjusted: bool = False) -> float:
    """l_p(rho): each setting's mean maximised for this rho; ``adjusted``: the Cox-Reid
    l_A(rho), less half the log expected information of each setting's mean at its maximum."""
    if r.g == 0:
        return 0.0
    mu = _mu_hat(r, rho)
    total = r.const + float(np.sum(_ll_runs(r, mu, rho)))
    if adjusted:
        info = r.sums(r.n / (1 + (r.n - 1) * max(rho, 0.0))) / (mu * (1 - mu))
        total -= 0.5 * float(np.sum(np.log(info)))
    return total


def _max_over_rho(groups: _Runs, adjusted: bool) -> float:
    """logit(rho) maximising l_p (or l_A): a grid on [-12, 3], then a bounded search."""
    from scipy.optimize import minimize_scalar

    def neg(z: float) -> float:
        return -_profile(groups, 1 / (1 + math.exp(-z)), adjusted)

    grid = np.linspace(-12, 3, 16)
    vals = [neg(z) for z in grid]
    i = int(np.argmin(vals))
    lo_z, hi_z = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(neg, bounds=(lo_z, hi_z), method="bounded", options={"xatol": 1e-6})
    return float(res.x)


def icc_ml(runs: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> dict[str, Any]:
    """rho by beta-binomial ML over the runs (rows with setting, successes, trials)."""
    from scipy.optimize import brentq
    from scipy.stats import chi2

    by: dict[str, list[tuple[int, int]]] = {}
    for r in runs:
        by.setdefault(str(r["setting"]), []).append((int(r["successes"]), int(r["trials"])))
    groups = [
        (np.array([k for k, _ in v], float), np.array([n for _, n in v], float))
        for v in by.values()
        if len(v) >= 2
    ]
    out: dict[str, Any] = {
        "estimated": False,
        "reason": None,
        "method": METHOD,
        "icc": None,
        "low": None,
        "high": None,
    }
    if not groups:
        out["reason"] = "needs a setting with >= 2 training runs"
        return out
    if all(k.sum() in (0.0, n.sum()) for k, n in groups):
        out["reason"] = "every trial had the same outcome"
        return out

    runs_n, settings_n = int(sum(len(k) for k, _ in groups)), len(groups)
    groups = _Runs(groups)
    z_hat = _max_over_rho(groups, adjusted=False)
    l_max = _profile(groups, 1 / (1 + math.exp(-z_hat)))
    l0 = _profile(groups, 0.0)
    if l0 >= l_max - 1e-9:  # the binomial (rho = 0) fits at least as well: boundary estimate
        z_hat, l_max = -math.inf, l0
    rho_hat = 0.0 if z_hat == -math.inf else 1 / (1 + math.exp(-z_hat))
    # the interval: Cox-Reid adjusted profile (continuous at rho = 0, so l_A(0) is its value
    # on the boundary)
    za = _max_over_rho(groups, adjusted=True)
    la_max = _profile(groups, 1 / (1 + math.exp(-za)), adjusted=True)
    la0 = _profile(groups, 0.0, adjusted=True)
    if la0 >= la_max - 1e-9:
        za, la_max = -12.0, la0
    cut = float(chi2.ppf(confidence, 1)) / 2

    def gap(z: float) -> float:
        return la_max - _profile(groups, 1 / (1 + math.exp(-z)), adjusted=True) - cut

    low = 0.0
    if la_max - la0 > cut:
        low = 1 / (1 + math.exp(-brentq(gap, -16.0, za, xtol=1e-8)))
    high_z = za
    while gap(high_z + 1.0) < 0 and high_z < 12:
        high_z += 1.0
    high = 1.0 if high_z >= 12 else 1 / (1 + math.exp(-brentq(gap, high_z, high_z + 1.0)))
    out.update(
        {
            "estimated": True,
            "icc": rho_hat,
            "low": low,
            "high": high,
            "loglik": l_max,
            "loglik_adjusted": la_max,
            "runs": runs_n,
            "settings": settings_n,
            "confidence": confidence,
        }
    )
    return out
