"""Trial-level logistic model of success on the two priors, their interaction and condition.

    logit P(success) = b0 + b_J * jerk + b_C * curvature + b_JC * jerk * curvature
                       + sum_c g_c * [condition = c]

fitted on the four component settings only (generic smoothness has no place in the 2 x 2).
Because every covariate is categorical, the likelihood of the trial-level model equals that of
a binomial GLM on the setting x condition x checkpoint cells (successes, failures), which the
ledger aggregates in SQL; the fit therefore never loads trials one by one. Cluster-robust
(sandwich) standard errors by checkpoint are used when some setting has more than one
checkpoint (independent training run): every cell lies inside one checkpoint, so the cluster
score sums equal the trial-level ones. The small-sample factor is G/(G-1) * (N-1)/(N-K) with N
the number of trials (as a trial-level fit would use), not the number of cells.

A condition with all successes or all failures (separation) is left out of the fit and named in
``dropped_conditions`` and the notes: the other coefficients' MLE is the fit without it. When a
setting is separated, the model is not fitted and the reason is given.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.analysis.intervals import check_confidence
from mpreg.ledger.vocabulary import CONDITIONS, FACTORIAL

TERMS = ("intercept", "jerk", "curvature", "jerk:curvature")
MIN_CLUSTERS_NOTE = 10


def _not_fitted(reason: str, **extra: Any) -> dict[str, Any]:
    return {"fitted": False, "coefficients": None, "reason": reason, **extra}


def _degenerate(cells: Sequence[Mapping[str, Any]], key: str) -> dict[str, tuple[int, int]]:
    """Levels of ``key`` whose trials all failed or all succeeded: name -> (successes, trials)."""
    acc: dict[str, list[int]] = {}
    for c in cells:
        a = acc.setdefault(c[key], [0, 0])
        a[0] += c["successes"]
        a[1] += c["trials"]
    return {name: (k, n) for name, (k, n) in acc.items() if k == 0 or k == n}


def _outcome(k: int) -> str:
    return "every trial failed" if k == 0 else "every trial succeeded"


def _separation(cells: Sequence[Mapping[str, Any]]) -> str | None:
    """Why the MLE of the setting coefficients does not exist (None if it may)."""
    for name, (k, n) in _degenerate(cells, "setting").items():
        return (
            f"perfect prediction: in setting {name!r} {_outcome(k)} ({k}/{n}), so the "
            "logistic coefficients are infinite (separation); no model is reported"
        )
    return None


def logistic_model(cells: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> dict[str, Any]:
    """Fit the model on ledger cells (setting, condition, checkpoint_id, successes, trials)."""
    confidence = check_confidence(confidence)
    usable = _usable_cells(cells)
    if isinstance(usable, dict):
        return usable
    cells, dropped = usable
    import numpy as np

    x, y, groups, names, conds = _design(cells)
    n_trials = int(y.sum())
    per_setting: dict[str, set[int]] = {}
    for c in cells:
        per_setting.setdefault(c["setting"], set()).add(int(c.get("checkpoint_id") or 0))
    n_clusters = len(set(groups.tolist()))
    clustered = any(len(v) > 1 for v in per_setting.values())
    if np.linalg.matrix_rank(x) < x.shape[1]:
        return _not_fitted("design matrix is rank-deficient (a condition is confounded)")
    res = _fit(x, y, groups, clustered)
    if isinstance(res, dict):
        return res
    params = np.asarray(res.params, dtype=float)
    cov = np.asarray(res.cov_params(), dtype=float)
    k = len(names)
    if clustered:
        g = n_clusters
        factor = (g / (g - 1)) * ((n_trials - 1) / (n_trials - k)) if g > 1 else float("nan")
        cov = cov * factor
        se_type = (
            f"cluster-robust by checkpoint ({n_clusters} clusters; small-sample factor "
            "G/(G-1)*(N-1)/(N-K))"
        )
    else:
        se_type = "model-based (one checkpoint per setting, so no clustering is possible)"
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    converged = bool(getattr(res, "converged", True))
    if not converged or not np.all(np.isfinite(params)) or np.any(np.abs(params) > 30):
        return _not_fitted(
            "the fit did not converge to finite coefficients (quasi-separation); no model is "
            "reported"
        )
    return {
        "fitted": True,
        "reason": None,
        "formula": "success ~ jerk * curvature + C(condition)",
        "family": "binomial, logit link (statsmodels GLM on setting x condition x checkpoint "
        "cells, equivalent to the trial-level fit)",
        "se_type": se_type,
        "n_trials": n_trials,
        "n_cells": len(cells),
        "n_clusters": n_clusters,
        "reference_condition": conds[0],
        "dropped_conditions": [
            {"condition": name, "successes": k, "trials": n} for name, (k, n) in dropped.items()
        ],
        "coefficients": _coefficients(names, params, se, confidence),
        "notes": _notes(conds[0], dropped, clustered, n_clusters),
    }


def _usable_cells(
    cells: Sequence[Mapping[str, Any]],
) -> tuple[list[Mapping[str, Any]], dict[str, tuple[int, int]]] | dict[str, Any]:
    """The component settings' cells the model is fitted on and the conditions dropped for
    separation, or the not-fitted result that says why there is no model."""
    cells = [c for c in cells if c["setting"] in FACTORIAL and c["trials"] > 0]
    present = {c["setting"] for c in cells}
    missing = [s for s in FACTORIAL if s not in present]
    if missing:
        return _not_fitted(f"component setting(s) without trials: {', '.join(missing)}")
    # A condition whose trials all failed (or all succeeded) has an infinite fixed effect and
    # adds nothing to the likelihood of the other coefficients in the limit, so the MLE of
    # those is the fit without its cells: drop it and say so. A separated setting is the
    # effect of interest itself, so then nothing is reported.
    dropped = _degenerate(cells, "condition")
    kept = [c for c in cells if c["condition"] not in dropped]
    if dropped and not kept:
        name, (k, n) = next(iter(dropped.items()))
        return _not_fitted(
            f"perfect prediction: in condition {name!r} {_outcome(k)} ({k}/{n}) and no other "
            "condition has both outcomes (separation); no model is reported"
        )
    reason = _separation(kept)
    if reason:
        return _not_fitted(reason)
    return kept, dropped


def _design(cells: Sequence[Mapping[str, Any]]) -> tuple[Any, Any, Any, list[str], list[str]]:
    """The binomial GLM's design: X (the terms, then one indicator per non-reference
    condition), y (successes, failures), the checkpoint of each cell, the term names and the
    conditions (the reference first: vocabulary order, then others as they appear)."""
    import numpy as np

    conds = [c for c in CONDITIONS if any(x["condition"] == c for x in cells)]
    conds += [c for c in dict.fromkeys(x["condition"] for x in cells) if c not in conds]
    cond_terms = [f"condition[{c}]" for c in conds[1:]]
    names = list(TERMS) + cond_terms
    x = np.zeros((len(cells), len(names)))
    y = np.zeros((len(cells), 2))
    groups = np.zeros(len(cells), dtype=int)
    for i, c in enumerate(cells):
        j, k = FACTORIAL[c["setting"]]
        x[i, :4] = (1.0, float(j), float(k), float(j and k))
        if c["condition"] != conds[0]:
            x[i, 4 + conds.index(c["condition"]) - 1] = 1.0
        y[i] = (c["successes"], c["trials"] - c["successes"])
        groups[i] = int(c.get("checkpoint_id") or 0)
    return x, y, groups, names, conds


def _fit(x: Any, y: Any, groups: Any, clustered: bool) -> Any:
    """The statsmodels binomial GLM fit (cluster-robust by checkpoint when ``clustered``,
    without statsmodels' own correction), or the not-fitted result when it fails."""
    import numpy as np
    from statsmodels.genmod import families
    from statsmodels.genmod.generalized_linear_model import GLM
    from statsmodels.tools.sm_exceptions import (
        ConvergenceWarning,
        PerfectSeparationError,
        PerfectSeparationWarning,
    )

    model = GLM(y, x, family=families.Binomial())
    with warnings.catch_warnings():
        warnings.simplefilter("error", PerfectSeparationWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            if clustered:
                return model.fit(
                    cov_type="cluster", cov_kwds={"groups": groups, "use_correction": False}
                )
            return model.fit()
        except (PerfectSeparationError, PerfectSeparationWarning):
            return _not_fitted("perfect prediction (separation): the MLE does not exist")
        except (ValueError, np.linalg.LinAlgError) as exc:
            return _not_fitted(f"model could not be fitted: {exc}")


def _coefficients(
    names: Sequence[str], params: Any, se: Any, confidence: float
) -> list[dict[str, Any]]:
    """Per term: log-odds estimate, SE, Wald interval, odds ratio and p (normal reference)."""
    from scipy.stats import norm

    z = norm.ppf(0.5 + confidence / 2)
    coefs = []
    for name, b, s in zip(names, params, se, strict=True):
        zval = b / s if s > 0 else float("nan")
        coefs.append(
            {
                "term": name,
                "estimate": float(b),
                "se": float(s),
                "low": float(b - z * s),
                "high": float(b + z * s),
                "odds_ratio": float(math.exp(b)),
                "p_value": float(2 * norm.sf(abs(zval))) if math.isfinite(zval) else None,
            }
        )
    return coefs


def _notes(
    reference: str, dropped: Mapping[str, tuple[int, int]], clustered: bool, n_clusters: int
) -> list[str]:
    """What the coefficients are, the dropped conditions and the few-clusters warning."""
    notes = [
        "Coefficients are log-odds; jerk and curvature are the priors' indicators (Table I), "
        f"condition is a covariate with reference level {reference!r}.",
        "Wald intervals and p-values (normal reference); descriptive, not preregistered tests.",
    ]
    for name, (k, n) in dropped.items():
        notes.append(
            f"Condition {name!r} is left out of the fit: {_outcome(k)} ({k}/{n}), so its "
            "coefficient is infinite (separation); the other coefficients are the limit of "
            "the maximum-likelihood fit, i.e. the fit on the remaining conditions."
        )
    if clustered and n_clusters < MIN_CLUSTERS_NOTE:
        notes.append(
            f"Only {n_clusters} clusters: cluster-robust standard errors are unreliable with "
            "few clusters (they tend to be too small)."
        )
    return notes
