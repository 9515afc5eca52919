"""Exact permutation (randomisation) test on training-run success rates.

Training runs are the units that received a setting; under the sharp null that the setting
does not change any run's success rate, every split of the pooled runs into arms of the
observed sizes was equally likely, so the exact null distribution of the difference of mean
run rates is the one over all C(m + n, m) relabellings (Fisher 1935; Ernst 2004, Statist.
Sci. 19:676-685). Computed with ``scipy.stats.permutation_test`` (``permutation_type=
"independent"``, ``n_resamples=inf``: every relabelling is enumerated), statistic mean
treatment rate - mean control rate. Two-sided p follows scipy: twice the smaller one-sided p,
capped at 1.

The attainable floor is reported with every p: the smallest p any data could give with these
arm sizes, 1/C(m + n, m) one-sided and 2/C(m + n, m) two-sided (3 vs 3 runs: 0.05 and 0.10).
A p at its floor is the strongest evidence the design can give, not a small p in the usual
sense; with 3 runs per arm no two-sided test at 0.05 can reject.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

SCIPY_ALTERNATIVE = {"larger": "greater", "smaller": "less", "two-sided": "two-sided"}
MAX_ENUMERATED = 200_000  # relabellings; beyond it the test is not computed (say so)
METHOD = (
    "exact permutation test of the difference of mean run success rates over every "
    "relabelling of the runs (scipy.stats.permutation_test, permutation_type='independent', "
    "n_resamples=inf; two-sided p = 2 x the smaller one-sided p, capped at 1)"
)


def p_floor(m: int, n: int, alternative: str) -> float:
    """The smallest p an exact permutation test of m vs n distinct units can give."""
    total = math.comb(m + n, m)
    return min(1.0, (1.0 if alternative != "two-sided" else 2.0) / total)


def permutation_test(
    treatment: Sequence[float], control: Sequence[float], alternative: str = "two-sided"
) -> dict[str, Any]:
    """Exact permutation p of mean(treatment) - mean(control); the floor is always given."""
    if alternative not in SCIPY_ALTERNATIVE:
        raise ValueError(f"alternative must be one of {sorted(SCIPY_ALTERNATIVE)}")
    t = [float(x) for x in treatment]
    c = [float(x) for x in control]
    out: dict[str, Any] = {
        "estimated": False,
        "reason": None,
        "runs_treatment": len(t),
        "runs_control": len(c),
        "difference": None,
        "p_value": None,
        "p_floor": None,
        "relabellings": None,
        "alternative": alternative,
    }
    if len(t) < 2 or len(c) < 2:
        out["reason"] = "needs >= 2 training runs per arm"
        return out
    total = math.comb(len(t) + len(c), len(t))
    out["relabellings"] = total
    out["p_floor"] = p_floor(len(t), len(c), alternative)
    out["difference"] = math.fsum(t) / len(t) - math.fsum(c) / len(c)
    if total > MAX_ENUMERATED:
        out["reason"] = f"{total} relabellings: more than the {MAX_ENUMERATED} enumerated"
        return out
    import numpy as np
    from scipy.stats import permutation_test as sp_permutation_test

    def stat(x: Any, y: Any, axis: int = -1) -> Any:
        return np.mean(x, axis=axis) - np.mean(y, axis=axis)

    res = sp_permutation_test(
        (np.array(t), np.array(c)),
        stat,
        permutation_type="independent",
        n_resamples=np.inf,
        alternative=SCIPY_ALTERNATIVE[alternative],
        vectorized=True,
    )
    out.update({"estimated": True, "p_value": float(min(1.0, res.pvalue))})
    return out
