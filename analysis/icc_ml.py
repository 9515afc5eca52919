"""Between-run ICC by maximum likelihood: a beta-binomial model of the training runs.

Each run r of setting s has success probability p_r ~ Beta with mean mu_s and intraclass
correlation rho = 1 / (a + b + 1) shared by every setting; its successes are binomial given
p_r, so k_r ~ BetaBinomial(n_r, mu_s, rho) (Williams 1975; Ridout, Demétrio & Firth 1999,
Biometrics 55:137-148, who compare it with the ANOVA estimator in analysis/icc.py). rho is
estimated by maximising the likelihood over (mu_s, rho); the interval is the profile
likelihood interval {rho : 2 (l_max - l_p(rho)) <= chi2_1(confidence)}, where l_p maximises
each setting's mu separately (the likelihood separates given rho). At rho = 0 the model is
binomial; an estimate on that boundary is reported as 0 with the interval's lower end 0.
With 15 runs the ML and ANOVA estimates can differ by a factor of 2; both are reported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

METHOD = (
    "beta-binomial maximum likelihood over the runs' counts (a mean per setting, one rho), "
    "profile-likelihood interval (Williams 1975; Ridout, Demetrio & Firth 1999)"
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


def _profile(groups: Sequence[tuple[np.ndarray, np.ndarray]], rho: float) -> float:
    """l_p(rho): each setting's mean maximised for this rho."""
    from scipy.optimize import minimize_scalar

    total = 0.0
    for k, n in groups:
        pooled = k.sum() / n.sum()
        if pooled in (0.0, 1.0):
            continue  # a setting with one outcome carries no information on rho
        res = minimize_scalar(
            lambda z, k=k, n=n: -_ll(k, n, 1 / (1 + math.exp(-z)), rho),
            bracket=(math.log(pooled / (1 - pooled)) - 0.5, math.log(pooled / (1 - pooled)) + 0.5),
        )
        total += -float(res.fun)
    return total


def icc_ml(runs: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> dict[str, Any]:
    """rho by beta-binomial ML over the runs (rows with setting, successes, trials)."""
    from scipy.optimize import brentq, minimize_scalar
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

    def neg(z: float) -> float:
        return -_profile(groups, 1 / (1 + math.exp(-z)))

    grid = np.linspace(-12, 3, 16)
    vals = [neg(z) for z in grid]
    i = int(np.argmin(vals))
    lo_z, hi_z = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(neg, bounds=(lo_z, hi_z), method="bounded", options={"xatol": 1e-6})
    z_hat, l_max = float(res.x), -float(res.fun)
    l0 = _profile(groups, 0.0)
    if l0 >= l_max - 1e-9:  # the binomial (rho = 0) fits at least as well: boundary estimate
        z_hat, l_max = -math.inf, l0
    cut = float(chi2.ppf(confidence, 1)) / 2

    def gap(z: float) -> float:
        return l_max - _profile(groups, 1 / (1 + math.exp(-z))) - cut

    rho_hat = 0.0 if z_hat == -math.inf else 1 / (1 + math.exp(-z_hat))
    start = z_hat if z_hat != -math.inf else -12.0
    low = 0.0
    if z_hat != -math.inf and l_max - l0 > cut:
        low = 1 / (1 + math.exp(-brentq(gap, -16.0, start, xtol=1e-8)))
    high_z = start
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
            "runs": int(sum(len(k) for k, _ in groups)),
            "settings": len(groups),
            "confidence": confidence,
        }
    )
    return out
