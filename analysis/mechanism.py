"""The executed-motion mechanism: did executed jerk fall under the jerk prior, and does it
mediate success?

For each preregistered comparison (treatment vs control setting: the locked protocol's
hypotheses, else the paper's H1-H5 as paper-replication.toml states them) and each of
`MECHANISM_METRICS` that the ledger records, over the report's analysed trials (same scope,
corrections applied, read by `mpreg.analysis.motion.load_metrics`):

1. **Did the metric fall?** Median and IQR per arm; Mann-Whitney U, two-sided (scipy
   ``mannwhitneyu``), treatment vs control, with rank-biserial r = 2U/(n_t n_c) - 1 (positive:
   larger values under treatment); and the treated-minus-control difference of means from
   statsmodels OLS ``metric ~ treated + C(condition)`` with cluster-robust covariance by
   checkpoint (``cov_type="cluster"``, t reference with G - 1 df), beside the same fit's
   model-based (iid) interval. The Mann-Whitney p treats trials as independent; the clustered
   one allows trials of one training run to be correlated.
2. **Does it mediate success?** statsmodels ``Mediation`` (Imai, Keele and Tingley 2010),
   outcome model GLM Binomial ``success ~ treated + metric + C(condition)``, mediator model
   OLS ``metric ~ treated + C(condition)``, both fitted with cluster-robust covariance by
   checkpoint (so the parametric draws from ``cov_params()`` reflect clustering),
   ``method="parametric"``, ``n_rep=N_REP``, ``rng=np.random.default_rng(SEED)`` (a fresh
   generator per comparison and metric: the report is byte-for-byte reproducible). ACME, ADE
   (averages over the two arms), total effect and proportion mediated, each with its
   percentile interval and p. Conditions in which every trial of the comparison had the same
   outcome are left out of the mediation fit (their fixed effect is infinite) and named.

A part that cannot be estimated (too few trials or checkpoints, one outcome only, a failed fit)
carries ``estimated: false`` and the reason; nothing here raises on bad data.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.ledger.vocabulary import METRICS

MECHANISM_METRICS: tuple[str, ...] = ("executed_jerk_rms", "log_dimensionless_jerk")
SEED = 20250611
N_REP = 1000
MIN_TRIALS = 10
MIN_CHECKPOINTS = 2

MANN_WHITNEY = (
    "Mann-Whitney U, two-sided (scipy.stats.mannwhitneyu), treatment vs control; rank-biserial "
    "r = 2U/(n_treatment*n_control) - 1 (positive: larger under treatment)"
)
DIFFERENCE = (
    "OLS metric ~ treated + C(condition) (statsmodels), treated-minus-control difference of "
    "means; cluster-robust covariance by checkpoint (cov_type='cluster', small-sample "
    "correction, t reference with G - 1 df); iid_low/iid_high: the same fit's model-based "
    "interval"
)
MEDIATION = (
    f"statsmodels Mediation (Imai, Keele & Tingley 2010), method='parametric', n_rep={N_REP}, "
    f"rng=numpy default_rng({SEED}); outcome GLM Binomial (logit) success ~ treated + metric "
    "+ C(condition); mediator OLS metric ~ treated + C(condition); both cluster-robust by "
    "checkpoint; ACME and ADE averaged over the two arms; percentile intervals; proportion "
    "mediated: median of the draws"
)
INDEPENDENCE_NOTE = (
    "The Mann-Whitney p treats trials as independent; the clustered difference and the "
    "mediation intervals do not (trials of one checkpoint, i.e. one training run, may be "
    "correlated). With few checkpoints per arm the cluster-robust standard errors are "
    "themselves unreliable (they tend to be too small): compare the clustered interval with "
    "the iid one, and read both as descriptive."
)
CAVEAT = (
    "The motion metrics are post-treatment outcomes measured over the whole trial, and they are "
    "themselves affected by how far the trial got: a failed trial stops early (or ends in an "
    "abort) and its path is shorter and differently shaped, so success also drives the metric. "
    "The mediation estimates are therefore descriptive under strong assumptions (sequential "
    "ignorability: no unmeasured mediator-outcome confounding, no reverse effect of the "
    "outcome on the metric); they are not a proof of mechanism."
)


# --------------------------------------------------------------- array-level
def _design(treated: Any, conditions: Any, metric: Any = None) -> tuple[Any, list[str], list[int]]:
    """Design matrix [1, treated, (metric), condition dummies] and its column names."""
    import numpy as np

    levels = [int(c) for c in np.unique(np.asarray(conditions))]
    cols = [np.ones(len(treated)), np.asarray(treated, dtype=float)]
    names = ["intercept", "treated"]
    if metric is not None:
        cols.append(np.asarray(metric, dtype=float))
        names.append("metric")
    for lev in levels[1:]:
        cols.append((np.asarray(conditions) == lev).astype(float))
        names.append(f"condition[{lev}]")
    return np.column_stack(cols), names, levels


def _arm(values: Any, groups: Any) -> dict[str, Any]:
    """n, median, quartiles and checkpoints of one arm's metric values."""
    import numpy as np

    out: dict[str, Any] = {"n": int(values.size), "checkpoints": int(np.unique(groups).size)}
    if values.size:
        q1, med, q3 = (float(x) for x in np.quantile(values, [0.25, 0.5, 0.75]))
        out.update({"median": med, "q1": q1, "q3": q3, "iqr": q3 - q1})
    else:
        out.update({"median": None, "q1": None, "q3": None, "iqr": None})
    return out


def mann_whitney(treat: Any, ctrl: Any) -> dict[str, Any] | None:
    """Two-sided Mann-Whitney U of treatment vs control values with rank-biserial r."""
    from mpreg.analysis.large_sample import LARGE
    from mpreg.analysis.large_sample import mann_whitney as from_sorted

    if not treat.size or not ctrl.size:
        return None
    if treat.size + ctrl.size > LARGE:  # the same U and p from one sort (large_sample)
        u, p = from_sorted(treat, ctrl)
    else:
        from scipy.stats import mannwhitneyu

        res = mannwhitneyu(treat, ctrl, alternative="two-sided")
        u, p = float(res.statistic), float(res.pvalue)
    return {
        "u": u,
        "p_value": p,
        "rank_biserial": float(2 * u / (treat.size * ctrl.size) - 1),
        "independence": "treats trials as independent",
    }


def _size_reason(metric: Any, treated: Any, groups: Any, what: str) -> str | None:
    """Why an arm is too small for ``what`` (trials or checkpoints), or None."""
    import numpy as np

    for arm, label in ((1, "treatment"), (0, "control")):
        sel = np.asarray(treated) == arm
        n = int(sel.sum())
        if n < MIN_TRIALS:
            return f"the {label} arm has {n} trial(s) with the metric (< {MIN_TRIALS}) for {what}"
        g = len(set(np.asarray(groups)[sel].tolist()))
        if g < MIN_CHECKPOINTS:
            return (
                f"the {label} arm has {g} checkpoint(s) (< {MIN_CHECKPOINTS}): a "
                f"checkpoint-clustered {what} needs several training runs per arm"
            )
    return None


def _fit(model: Any, groups: Any, **kw: Any) -> Any:
    """Fit with cluster-robust covariance by checkpoint; statsmodels' warnings become errors."""
    from statsmodels.tools.sm_exceptions import ConvergenceWarning, PerfectSeparationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", PerfectSeparationWarning)
        warnings.simplefilter("error", ConvergenceWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        return model.fit(cov_type="cluster", cov_kwds={"groups": groups}, **kw)


def metric_difference(
    metric: Any, treated: Any, groups: Any, conditions: Any, confidence: float = 0.95
) -> dict[str, Any]:
    """Treated-minus-control difference of mean metric, clustered by checkpoint (and iid)."""
    import numpy as np

    reason = _size_reason(metric, treated, groups, "difference")
    if reason:
        return {"estimated": False, "reason": reason}
    if np.ptp(np.asarray(metric, dtype=float)) == 0:
        return {"estimated": False, "reason": "the metric takes one value only"}
    try:
        fit = _ols(metric, treated, groups, conditions, confidence)
    except Exception as exc:  # noqa: BLE001 - any fit failure becomes a stated reason
        return {"estimated": False, "reason": f"the OLS fit failed: {_why(exc)}"}
    if fit is None:
        return {"estimated": False, "reason": "the design is rank-deficient"}
    est, se, low, high, p, ilow, ihigh, se_iid = fit
    if not all(math.isfinite(v) for v in (est, se, low, high)):
        return {"estimated": False, "reason": "the OLS fit gave non-finite estimates"}
    return {
        "estimated": True,
        "reason": None,
        "estimate": est,
        "low": low,
        "high": high,
        "p_value": p if math.isfinite(p) else None,
        "se": se,
        "iid_low": ilow,
        "iid_high": ihigh,
        "se_iid": se_iid,
        "n_trials": int(len(metric)),
        "n_checkpoints": int(np.unique(np.asarray(groups)).size),
        "independence": "clustered by checkpoint (trials of one training run not independent)",
    }


def _ols(metric: Any, treated: Any, groups: Any, conditions: Any,
         confidence: float) -> tuple[float, ...] | None:  # fmt: skip
    """(estimate, se, low, high, p, iid_low, iid_high, se_iid) of the treated coefficient:
    statsmodels on the trials, or above ``large_sample.LARGE`` trials the same fit from its
    cells' sufficient statistics; None when the design is rank-deficient."""
    import numpy as np

    from mpreg.analysis.large_sample import LARGE, ols_cluster

    if len(metric) > LARGE:
        try:
            r = ols_cluster(metric, treated, conditions, groups, confidence)
        except ValueError:
            return None
        return (r["estimate"], r["se"], r["low"], r["high"], r["p_value"], r["iid_low"],
                r["iid_high"], r["se_iid"])  # fmt: skip
    from statsmodels.regression.linear_model import OLS

    x, _, _ = _design(treated, conditions)
    alpha = 1 - confidence
    if np.linalg.matrix_rank(x) < x.shape[1]:
        return None
    model = OLS(np.asarray(metric, dtype=float), x)
    res = _fit(model, np.asarray(groups), use_t=True)
    iid = model.fit()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        low, high = (float(v) for v in np.asarray(res.conf_int(alpha))[1])
        ilow, ihigh = (float(v) for v in np.asarray(iid.conf_int(alpha))[1])
        est, se, p = float(res.params[1]), float(res.bse[1]), float(res.pvalues[1])
        return est, se, low, high, p, ilow, ihigh, float(iid.bse[1])


def _why(exc: BaseException) -> str:
    """A one-line description of a statsmodels/numpy failure."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _effect(summary: Any, row: str) -> dict[str, Any]:
    """estimate, low, high, p of one row of statsmodels' mediation summary."""
    vals = [float(v) for v in summary.loc[row]]
    return {
        "estimate": vals[0] if math.isfinite(vals[0]) else None,
        "low": vals[1] if math.isfinite(vals[1]) else None,
        "high": vals[2] if math.isfinite(vals[2]) else None,
        "p_value": vals[3] if math.isfinite(vals[3]) else None,
    }


def mediation(
    success: Any,
    treated: Any,
    metric: Any,
    groups: Any,
    conditions: Any,
    confidence: float = 0.95,
    seed: int = SEED,
    n_rep: int = N_REP,
) -> dict[str, Any]:
    """ACME, ADE, total effect and proportion mediated of treated -> metric -> success."""
    import numpy as np

    success = np.asarray(success, dtype=float)
    treated = np.asarray(treated, dtype=float)
    metric = np.asarray(metric, dtype=float)
    groups = np.asarray(groups)
    conditions = np.asarray(conditions)
    if not success.size or success.min() == success.max():
        what = "no trial" if not success.size else (
            "every trial succeeded" if success.min() == 1 else "every trial failed")  # fmt: skip
        return {
            "estimated": False,
            "dropped_conditions": [],
            "reason": f"success and failure are not both present ({what})",
        }
    dropped = []
    for lev in sorted({int(c) for c in conditions.tolist()}):
        s = success[conditions == lev]
        if s.min() == s.max():
            dropped.append({"condition": lev, "trials": int(s.size), "successes": int(s.sum())})
    if dropped:
        keep = ~np.isin(conditions, [d["condition"] for d in dropped])
        success, treated, metric = success[keep], treated[keep], metric[keep]
        groups, conditions = groups[keep], conditions[keep]
    base = {"estimated": False, "dropped_conditions": dropped}
    if not success.size:
        return {**base, "reason": "no condition has both success and failure"}
    reason = _size_reason(metric, treated, groups, "mediation")
    if reason:
        return {**base, "reason": reason}
    if np.ptp(metric) == 0:
        return {**base, "reason": "the metric takes one value only"}
    try:
        result = _fit_mediation(success, treated, metric, groups, conditions, seed, n_rep)
        summary = result.summary(alpha=1 - confidence)
    except Exception as exc:  # noqa: BLE001 - separation, singular fits etc. become a reason
        return {**base, "reason": f"the mediation fit failed: {_why(exc)}"}
    out = {
        "estimated": True,
        "reason": None,
        "acme": _effect(summary, "ACME (average)"),
        "ade": _effect(summary, "ADE (average)"),
        "total": _effect(summary, "Total effect"),
        "proportion_mediated": _effect(summary, "Prop. mediated (average)"),
        "n_trials": int(success.size),
        "n_checkpoints": len(set(groups.tolist())),
        "dropped_conditions": dropped,
    }
    if out["acme"]["estimate"] is None or out["total"]["estimate"] is None:
        return {**base, "reason": "the mediation fit gave non-finite effects"}
    return out


def _fit_mediation(
    success: Any, treated: Any, metric: Any, groups: Any, conditions: Any, seed: int, n_rep: int
) -> Any:
    """The statsmodels Mediation fit (clustered outcome and mediator models)."""
    import numpy as np
    from statsmodels.genmod import families
    from statsmodels.genmod.generalized_linear_model import GLM
    from statsmodels.regression.linear_model import OLS
    from statsmodels.stats.mediation import Mediation
    from statsmodels.tools.sm_exceptions import (
        ConvergenceWarning,
        PerfectSeparationWarning,
        SpecificationWarning,
    )

    x_out, _, _ = _design(treated, conditions, metric)
    x_med, _, _ = _design(treated, conditions)
    for x in (x_out, x_med):
        if np.linalg.matrix_rank(x) < x.shape[1]:
            raise ValueError("the design is rank-deficient")
    outcome = GLM(success, x_out, family=families.Binomial())
    mediator = OLS(metric, x_med)
    kw = {"cov_type": "cluster", "cov_kwds": {"groups": groups}}
    med = Mediation(
        outcome, mediator, exposure=(1, 1), mediator=2,
        outcome_fit_kwargs=kw, mediator_fit_kwargs=kw,
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", PerfectSeparationWarning)
        warnings.simplefilter("error", ConvergenceWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        # Mediation refits the GLM with its init keywords, freq_weights (all ones) included,
        # and statsmodels then warns that cluster covariance ignores weights: none are used.
        warnings.simplefilter("ignore", SpecificationWarning)
        return med.fit(method="parametric", n_rep=n_rep, rng=np.random.default_rng(seed))


MEDIATION_OFF = (
    "not estimated by default (`mpreg report --mediation` runs it): executed jerk depends on "
    "the trial's duration, which depends on the outcome (failures run to the time limit), so "
    "sequential ignorability fails by construction, and its intervals rest on the comparison's "
    "few training runs; no mediation claim is made"
)


def compare(
    metric: Any,
    success: Any,
    treated: Any,
    groups: Any,
    conditions: Any,
    confidence: float = 0.95,
    mediate: bool = True,
) -> dict[str, Any]:
    """One comparison x metric: per-arm summary, Mann-Whitney, clustered difference, mediation
    (``mediate=False``: not fitted, the reason stated instead)."""
    import numpy as np

    metric, treated = np.asarray(metric, dtype=float), np.asarray(treated)
    groups = np.asarray(groups)
    t, c = treated == 1, treated == 0
    return {
        "treatment_arm": _arm(metric[t], groups[t]),
        "control_arm": _arm(metric[c], groups[c]),
        "mann_whitney": mann_whitney(metric[t], metric[c]),
        "difference": metric_difference(metric, treated, groups, conditions, confidence),
        "mediation": (
            mediation(success, treated, metric, groups, conditions, confidence)
            if mediate
            else {"estimated": False, "reason": MEDIATION_OFF, "dropped_conditions": []}
        ),
    }


# --------------------------------------------------------------- the report
def mechanism(
    ledger: Any,
    scope: Any,
    settings: Sequence[str],
    conditions: Sequence[str],
    pairs: Sequence[Mapping[str, str]],
    pairs_from: str,
    metrics: Sequence[str],
    confidence: float = 0.95,
    mediate: bool = False,
    loaded: Any = None,
) -> dict[str, Any] | None:
    """The report's ``mechanism`` block over the trials ``scope`` analyses (None: no metric);
    mediation only with ``mediate`` (see ``MEDIATION_OFF``). ``loaded``: the trials already
    read by ``motion.load_metrics`` with the conditions (deduplicated, in order; the report
    reads them once for this block and the motion summary)."""
    import numpy as np

    from mpreg.analysis.motion import load_metrics

    metrics = [m for m in MECHANISM_METRICS if m in metrics]
    if not metrics or not pairs:
        return None
    conds = list(dict.fromkeys(conditions))
    if loaded is None:
        loaded = load_metrics(ledger, scope, settings, metrics, conditions=conds)
    if loaded is None:
        return None
    codes, success, values, names = loaded
    cols = [names.index(m) for m in metrics]  # the metric columns, then the two extras
    ckpt, cond = values[:, len(names)].astype(np.int64), values[:, len(names) + 1]
    values = np.column_stack([values[:, c] for c in cols])
    rows = []
    for pair in pairs:
        tname, cname = str(pair["treatment"]), str(pair["control"])
        for j, m in enumerate(metrics):
            row: dict[str, Any] = {"name": pair["name"], "treatment": tname, "control": cname,
                                   "metric": m, "unit": METRICS[m]}  # fmt: skip
            if tname not in settings or cname not in settings:
                missing = tname if tname not in settings else cname
                rows.append({**row, **_empty(f"no analysed trials in setting {missing!r}")})
                continue
            it, ic = settings.index(tname), settings.index(cname)
            sel = np.isin(codes, [it, ic]) & ~np.isnan(values[:, j])
            row.update(
                compare(values[sel, j], success[sel], (codes[sel] == it).astype(int),
                        ckpt[sel], cond[sel].astype(np.int64), confidence, mediate)
            )  # fmt: skip
            for d in row["mediation"]["dropped_conditions"]:
                d["condition"] = conds[d["condition"]] if d["condition"] < len(conds) else "?"
            rows.append(row)
    return {
        "metrics": metrics,
        "pairs_from": pairs_from,
        "confidence": confidence,
        "comparisons": rows,
        "conditions": conds,
        "min_trials": MIN_TRIALS,
        "min_checkpoints": MIN_CHECKPOINTS,
        "mediation_fitted": mediate,
        "seed": SEED,
        "n_rep": N_REP,
        "methods": {
            "mann_whitney": MANN_WHITNEY,
            "difference": DIFFERENCE,
            "mediation": MEDIATION,
        },  # fmt: skip
        "independence_note": INDEPENDENCE_NOTE,
        "caveat": CAVEAT,
    }


def _empty(reason: str) -> dict[str, Any]:
    """A comparison with no trials: every part not estimated, for ``reason``."""
    arm = {"n": 0, "checkpoints": 0, "median": None, "q1": None, "q3": None, "iqr": None}
    return {
        "treatment_arm": dict(arm),
        "control_arm": dict(arm),
        "mann_whitney": None,
        "difference": {"estimated": False, "reason": reason},
        "mediation": {"estimated": False, "reason": reason, "dropped_conditions": []},
    }


CSV_COLUMNS = [
    "name", "treatment", "control", "metric", "n_treatment", "n_control",
    "checkpoints_treatment", "checkpoints_control", "median_treatment", "iqr_treatment",
    "median_control", "iqr_control", "mw_u", "mw_p", "rank_biserial", "difference",
    "difference_low", "difference_high", "difference_p", "difference_iid_low",
    "difference_iid_high", "difference_reason", "acme", "acme_low", "acme_high", "acme_p",
    "ade", "ade_low", "ade_high", "ade_p", "total", "total_low", "total_high", "total_p",
    "prop_mediated", "prop_mediated_low", "prop_mediated_high", "prop_mediated_p",
    "mediation_n_trials", "mediation_n_checkpoints", "mediation_reason",
]  # fmt: skip


def csv_rows(block: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One flat row per comparison x metric for mechanism.csv."""
    out = []
    for r in block["comparisons"]:
        ta, ca, mw = r["treatment_arm"], r["control_arm"], r["mann_whitney"] or {}
        d, med = r["difference"], r["mediation"]
        row = {k: r[k] for k in ("name", "treatment", "control", "metric")}
        row.update({
            "n_treatment": ta["n"], "n_control": ca["n"],
            "checkpoints_treatment": ta["checkpoints"], "checkpoints_control": ca["checkpoints"],
            "median_treatment": ta["median"], "iqr_treatment": ta["iqr"],
            "median_control": ca["median"], "iqr_control": ca["iqr"],
            "mw_u": mw.get("u"), "mw_p": mw.get("p_value"),
            "rank_biserial": mw.get("rank_biserial"),
            "difference": d.get("estimate"), "difference_low": d.get("low"),
            "difference_high": d.get("high"), "difference_p": d.get("p_value"),
            "difference_iid_low": d.get("iid_low"), "difference_iid_high": d.get("iid_high"),
            "difference_reason": d.get("reason"),
            "mediation_n_trials": med.get("n_trials"),
            "mediation_n_checkpoints": med.get("n_checkpoints"),
            "mediation_reason": med.get("reason"),
        })  # fmt: skip
        for key, col in (("acme", "acme"), ("ade", "ade"), ("total", "total"),
                         ("proportion_mediated", "prop_mediated")):  # fmt: skip
            e = med.get(key) or {}
            row.update({col: e.get("estimate"), f"{col}_low": e.get("low"),
                        f"{col}_high": e.get("high"), f"{col}_p": e.get("p_value")})  # fmt: skip
        out.append(row)
    return out
