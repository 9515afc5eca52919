"""Single-proportion and two-proportion intervals (thin, documented wrappers over statsmodels).

Public API (used by other rooms, e.g. the replication verdict; keep these signatures stable):

- ``wilson(successes, trials, confidence=0.95) -> (low, high)``: two-sided Wilson score
  interval for one binomial proportion (Wilson 1927; Newcombe 1998a, method 3), via
  ``statsmodels.stats.proportion.proportion_confint(method="wilson")``.
- ``newcombe_difference(k1, n1, k2, n2, confidence=0.95) -> (diff, low, high)``: the
  difference ``k1/n1 - k2/n2`` with Newcombe's hybrid score interval (Newcombe 1998b,
  method 10), via ``confint_proportions_2indep(method="newcomb")``.
- ``score_test_p(k1, n1, k2, n2) -> p``: two-sided p-value of the score test of equal
  proportions (``test_proportions_2indep(method="score")``); 1.0 when the pooled proportion is
  0 or 1 (both arms identical, the statistic is 0/0).

All values are proportions in [0, 1] (differences in [-1, 1]), unrounded floats.
"""

from __future__ import annotations

import math
import warnings

from mpreg.ledger.errors import MpregError

WILSON_METHOD = "Wilson score interval (Wilson 1927), statsmodels proportion_confint"
NEWCOMBE_METHOD = (
    "Newcombe hybrid score interval (Newcombe 1998, method 10), "
    "statsmodels confint_proportions_2indep(method='newcomb')"
)
SCORE_TEST = "two-sided score test of equal proportions, statsmodels test_proportions_2indep"


def check_confidence(confidence: float) -> float:
    """Validate a confidence level strictly between 0 and 1."""
    try:
        c = float(confidence)
    except (TypeError, ValueError):
        raise MpregError(f"confidence must be a number in (0, 1), got {confidence!r}") from None
    if not (0.0 < c < 1.0) or math.isnan(c):
        raise MpregError(f"confidence must be in (0, 1), got {confidence!r}")
    return c


def _check_counts(successes: int, trials: int) -> None:
    if trials <= 0:
        raise MpregError(f"trials must be positive, got {trials}")
    if successes < 0 or successes > trials:
        raise MpregError(f"successes must be in 0..{trials}, got {successes}")


def wilson(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided Wilson score interval (low, high) for successes/trials, as proportions."""
    from statsmodels.stats.proportion import proportion_confint

    _check_counts(successes, trials)
    alpha = 1.0 - check_confidence(confidence)
    low, high = proportion_confint(successes, trials, alpha=alpha, method="wilson")
    # The Wilson bounds at k = 0 and k = n are exactly 0 and 1; floating point can miss by an
    # ulp (0.9999999999999999), which would leave the rate outside its own interval.
    low = 0.0 if successes == 0 else max(0.0, float(low))
    high = 1.0 if successes == trials else min(1.0, float(high))
    return low, high


def newcombe_difference(
    k1: int, n1: int, k2: int, n2: int, confidence: float = 0.95
) -> tuple[float, float, float]:
    """Difference k1/n1 - k2/n2 with Newcombe's hybrid score interval: (diff, low, high)."""
    from statsmodels.stats.proportion import confint_proportions_2indep

    _check_counts(k1, n1)
    _check_counts(k2, n2)
    alpha = 1.0 - check_confidence(confidence)
    low, high = confint_proportions_2indep(
        k1, n1, k2, n2, method="newcomb", compare="diff", alpha=alpha
    )
    diff = (k1 * n2 - k2 * n1) / (n1 * n2)  # exact for the paper's counts (0.05, not 0.05000..4)
    return diff, max(-1.0, min(diff, float(low))), min(1.0, max(diff, float(high)))


def score_test_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p-value of the score test that the two proportions are equal."""
    from statsmodels.stats.proportion import test_proportions_2indep

    _check_counts(k1, n1)
    _check_counts(k2, n2)
    pooled = (k1 + k2) / (n1 + n2)
    if pooled in (0.0, 1.0):
        return 1.0  # both arms all-failure or all-success: no observable difference
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = test_proportions_2indep(k1, n1, k2, n2, method="score", compare="diff")
    p = float(res.pvalue)
    return 1.0 if math.isnan(p) else min(1.0, max(0.0, p))


def t_log_odds(est: float, se: float, df: float, confidence: float, alt: str) -> dict:
    """A log odds ratio read on a t(df) reference: interval, odds ratio, t and the p of ``alt``.

    ``alt`` is "larger", "smaller" or two-sided (anything else); one shape for the run-level
    models (CR2 and the GLMM), so their rows read alike.
    """
    from scipy.stats import t as t_dist

    q = float(t_dist.ppf(0.5 + confidence / 2, df))
    tstat = est / se
    p = {"larger": t_dist.sf(tstat, df), "smaller": t_dist.cdf(tstat, df)}.get(
        alt, 2 * t_dist.sf(abs(tstat), df)
    )
    return {
        "estimated": True,
        "log_odds_ratio": est,
        "se": se,
        "low": est - q * se,
        "high": est + q * se,
        "odds_ratio": math.exp(est),
        "t": tstat,
        "df": df,
        "p_value": float(p),
    }
