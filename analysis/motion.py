"""Executed-motion metrics per setting (median, IQR) and their association with success.

Read by the ledger room (`mpreg.ledger.readout.metric_rows`: only the metric columns that hold
any value, corrections applied: excluded trials dropped, relabelled ones with the corrected
outcome).
Association with success, per setting and pooled: Mann-Whitney U (two-sided, scipy
``mannwhitneyu``, asymptotic with tie correction for large samples) between the metric in
successful and failed trials, with the rank-biserial correlation r = 2U/(n1 n0) - 1 (positive:
larger values in successful trials). Descriptive: metrics are recorded outcomes, not
randomized, and an association is not a mechanism.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mpreg.ledger.vocabulary import METRICS

ASSOCIATION_TEST = (
    "Mann-Whitney U, two-sided (scipy.stats.mannwhitneyu), success vs failure; "
    "effect size rank-biserial r = 2U/(n_success*n_failure) - 1"
)


def load_metrics(
    ledger: Any,
    scope: Any,
    settings: Sequence[str],
    metrics: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
):
    """Kept analysed trials' metrics as arrays: (setting codes, success 0/1, values[n, k],
    metrics), corrections applied, as `mpreg.ledger.readout.metric_rows` reads them (with
    ``conditions``: checkpoint id and condition index appended to ``values``). ``scope``: the
    `mpreg.analysis.scope.Scope` analysed (None: every trial)."""
    from mpreg.ledger.readout import metric_rows

    selection = scope.selection if scope is not None else None
    return metric_rows(ledger, selection, settings, metrics, conditions)


def _assoc(values, success) -> dict[str, Any]:
    import numpy as np

    ok = values[success == 1]
    bad = values[success == 0]
    out: dict[str, Any] = {
        "n_success": int(ok.size),
        "n_failure": int(bad.size),
        "median_success": float(np.median(ok)) if ok.size else None,
        "median_failure": float(np.median(bad)) if bad.size else None,
        # quartiles per outcome, for the figure that keeps successes and failures apart
        "q1_success": float(np.quantile(ok, 0.25)) if ok.size else None,
        "q3_success": float(np.quantile(ok, 0.75)) if ok.size else None,
        "q1_failure": float(np.quantile(bad, 0.25)) if bad.size else None,
        "q3_failure": float(np.quantile(bad, 0.75)) if bad.size else None,
        "u": None,
        "p_value": None,
        "rank_biserial": None,
    }
    if ok.size and bad.size:  # scipy's, or the same U and p from one sort when large
        from mpreg.analysis.mechanism import mann_whitney

        mw = mann_whitney(ok, bad)
        out.update({k: mw[k] for k in ("u", "p_value", "rank_biserial")})
    return out


def motion_summary(
    ledger: Any,
    scope: Any,
    settings: Sequence[str],
    metrics: Sequence[str] | None = None,
    loaded: Any = None,
) -> dict[str, Any] | None:
    """Per-setting median/IQR of each recorded metric and its association with success
    (over the trials ``scope`` analyses; None: all of them). ``loaded``: the trials as
    ``load_metrics`` returned them (extra columns after the metrics are ignored)."""
    import numpy as np

    if loaded is None:
        loaded = load_metrics(ledger, scope, settings, metrics)
    if loaded is None:
        return None
    codes, success, values, metrics = loaded
    rows, assoc = [], []
    for j, m in enumerate(metrics):
        col = values[:, j]
        ok = ~np.isnan(col)
        if not ok.any():
            continue
        for i, s in enumerate(settings):
            sel = ok & (codes == i)
            v = col[sel]
            if v.size == 0:
                continue
            q1, med, q3 = (float(x) for x in np.quantile(v, [0.25, 0.5, 0.75]))
            rows.append(
                {"setting": s, "metric": m, "unit": METRICS[m], "n": int(v.size),
                 "median": med, "q1": q1, "q3": q3, "iqr": q3 - q1}
            )  # fmt: skip
            assoc.append({"setting": s, "metric": m, **_assoc(v, success[sel])})
        assoc.append({"setting": "(pooled)", "metric": m, **_assoc(col[ok], success[ok])})
    if not rows:
        return None
    return {
        "metrics": [m for m in metrics if any(r["metric"] == m for r in rows)],
        "per_setting": rows,
        "association": assoc,
        "association_test": ASSOCIATION_TEST,
        "quantiles": "numpy quantile, linear interpolation; IQR = q3 - q1",
        "note": (
            "Metrics are recorded, not randomized; association with success is descriptive and "
            "the pooled row mixes settings."
        ),
    }
