"""Run-level sensitivity analysis (post hoc, NOT preregistered): each training run is one
observation.

The preregistered verdict (``analysis/verdict.py``) compares pooled trial counts with Newcombe
intervals, which treats every trial as an independent draw. Trials of one training run
(checkpoint) are correlated (``analysis/icc.py``), so those intervals are too narrow when runs
differ, and the report's checkpoint-clustered fits have too few clusters (about six per
comparison) for cluster-robust standard errors to be trusted. The standard analysis for few
clusters is the cluster-level analysis: summarise each cluster by one number and compare the
arms with a two-sample t-test on those summaries (Donner & Klar 2000, *Design and Analysis of
Cluster Randomization Trials in Health Research*, Arnold; Hayes & Moulton 2009, *Cluster
Randomised Trials*, Chapman & Hall/CRC, ch. 9, "Analysis based on cluster-level summaries").

For each preregistered comparison (the locked protocol's hypotheses, else the paper's H1-H5;
the report chooses the pairs, as for ``analysis/mechanism.py``):

* each training run's success proportion over all its analysed trials (corrections applied,
  the report's scope: the rows of ``training_runs.runs``) is one observation; every run
  weighs the same, whatever its number of trials;
* treatment vs control runs: Welch's t-test (``scipy.stats.ttest_ind(equal_var=False)``)
  with the hypothesis's sidedness as the verdict defines it (``larger``: treatment >
  control, scipy ``"greater"``; ``smaller``: ``"less"``; ``two-sided``);
* the difference of mean run rates (treatment - control) with its two-sided Welch interval
  at the report's confidence (scipy ``TtestResult.confidence_interval``, scipy >= 1.11), and
  for a one-sided hypothesis the one-sided ``1 - alpha`` bound (from the one-sided test's
  interval, as the verdict reports ``bound``);
* the runs per arm and each run's rate.

Not estimated, with the reason instead (nothing raises, nothing is NaN), when an arm has fewer
than ``MIN_RUNS`` runs or when every run in both arms has its arm's one rate (zero variance
in both arms: t is undefined). Deterministic: the report stays byte-identical across reruns.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

MIN_RUNS = 2
SCIPY_ALTERNATIVE = {"larger": "greater", "smaller": "less", "two-sided": "two-sided"}

METHOD = (
    "cluster-level (run-level) analysis: each training run's success proportion (all its "
    "analysed trials, corrections applied) is one observation; treatment vs control runs by "
    "Welch's t-test (scipy.stats.ttest_ind, equal_var=False) with the hypothesis's sidedness; "
    "difference of mean run rates with its two-sided Welch interval (scipy "
    "TtestResult.confidence_interval) and, for one-sided hypotheses, the one-sided 1 - alpha "
    "bound; p-values not adjusted for multiplicity (Donner & Klar 2000; Hayes & Moulton 2009, "
    "ch. 9)"
)
NOTE = (
    "Post-hoc sensitivity analysis, not in the preregistered protocol: it does not change the "
    "verdict. The preregistered intervals pool trials and treat them as independent; here each "
    "training run counts once, so between-run variation is in the standard error. With few "
    "runs per arm the t reference has few degrees of freedom (about 4 with 3 runs per arm) and "
    "the test has little power: a non-significant result here is not evidence of no effect. "
    "The mean of run rates weighs runs equally; the verdict's pooled rate weighs trials."
)

NOTE_RUN = (
    "The protocol declares the training run as the unit: these are its preregistered "
    "analyses. With few runs per arm the tests have little power and the exact permutation "
    "test cannot go below its floor: a non-significant result is no evidence of no effect."
)


def welch(
    treatment: Sequence[float],
    control: Sequence[float],
    alternative: str = "two-sided",
    confidence: float = 0.95,
    alpha: float = 0.05,
) -> dict[str, Any]:
    """Welch's t-test of treatment vs control run rates (see the module doc).

    ``alternative`` is the protocol's (``larger``, ``smaller``, ``two-sided``); the interval
    is two-sided at ``confidence``; ``bound`` is the one-sided ``1 - alpha`` bound of a
    one-sided hypothesis (None for a two-sided one).
    """
    from scipy.stats import ttest_ind

    t = [float(x) for x in treatment]
    c = [float(x) for x in control]
    out: dict[str, Any] = {
        "estimated": False,
        "reason": None,
        "runs_treatment": len(t),
        "runs_control": len(c),
        "mean_treatment": math.fsum(t) / len(t) if t else None,
        "mean_control": math.fsum(c) / len(c) if c else None,
        "difference": None,
        "low": None,
        "high": None,
        "bound": None,
        "bound_side": None,
        "t": None,
        "df": None,
        "p_value": None,
    }
    if alternative not in SCIPY_ALTERNATIVE:
        raise ValueError(f"alternative must be one of {sorted(SCIPY_ALTERNATIVE)}")
    short = [f"{label} {n}" for label, n in (("treatment", len(t)), ("control", len(c)))
             if n < MIN_RUNS]  # fmt: skip
    if short:
        out["reason"] = f"needs >= {MIN_RUNS} training runs per arm (runs: {', '.join(short)})"
        return out
    if len(set(t)) == 1 and len(set(c)) == 1:
        out["reason"] = (
            "both arms have zero variance (every run of an arm has the same rate): Welch's t "
            "is undefined"
        )
        return out
    alt = SCIPY_ALTERNATIVE[alternative]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # near-identical runs in one arm
        two = ttest_ind(t, c, equal_var=False)
        low, high = (float(v) for v in two.confidence_interval(confidence_level=confidence))
        res = two if alt == "two-sided" else ttest_ind(t, c, equal_var=False, alternative=alt)
        if alt != "two-sided":
            one = res.confidence_interval(confidence_level=1 - alpha)
            out["bound"] = float(one.low if alt == "greater" else one.high)
            out["bound_side"] = "lower" if alt == "greater" else "upper"
    stat, df, p = float(res.statistic), float(res.df), float(res.pvalue)
    if not all(math.isfinite(v) for v in (stat, df, p, low, high)):
        return {**out, "bound": None, "bound_side": None,
                "reason": "Welch's t-test gave non-finite values"}  # fmt: skip
    out.update({
        "estimated": True,
        "difference": out["mean_treatment"] - out["mean_control"],
        "low": low,
        "high": high,
        "t": stat,
        "df": df,
        "p_value": p,
    })  # fmt: skip
    return out


def _run(r: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("checkpoint_id", "checkpoint", "training_seed", "successes", "trials", "rate")
    return {k: r.get(k) for k in keys}


UNIT_NOTE = {
    "trial": (
        "The protocol declares the trial as the unit (or declares no unit): its preregistered "
        "reading pools trials; the run-level reading below answers whether training with the "
        "setting changes a run's success, with the run as the unit."
    ),
    "run": (
        "The protocol declares the training run as the unit of inference: the run-level "
        "reading is the primary one; the trial-level reading is shown beside it, labelled."
    ),
}


def run_level(
    runs: Sequence[Mapping[str, Any]],
    pairs: Sequence[Mapping[str, Any]],
    pairs_from: str,
    confidence: float = 0.95,
    cells: Sequence[Mapping[str, Any]] | None = None,
    settings: Sequence[str] = (),
    conditions: Sequence[str] = (),
    unit: str = "trial",
    primary_test: str = "",
) -> dict[str, Any] | None:
    """The report's ``run_level`` block (None: no pair): per pair Welch's t on run rates, the
    exact permutation test (``analysis/permutation.py``) and, with ``cells`` (run x condition
    counts), the CR2 logistic fit (``analysis/cluster_robust.py``); per block the GLMM
    (``analysis/glmm.py``) and the ML ICC (``analysis/icc_ml.py``).

    ``runs`` are ``training_runs.runs`` (one row per checkpoint: setting, checkpoint_id,
    checkpoint, training_seed, successes, trials, rate); ``pairs`` carry name, role,
    treatment, control, alternative and alpha (the protocol's hypotheses). ``unit`` and
    ``primary_test`` are the protocol's ``analysis.unit`` / ``analysis.primary_test``.
    """
    from mpreg.analysis.cluster_robust import METHOD as CR2_METHOD
    from mpreg.analysis.cluster_robust import compare as cr2_compare
    from mpreg.analysis.icc_ml import icc_ml
    from mpreg.analysis.permutation import METHOD as PERM_METHOD
    from mpreg.analysis.permutation import permutation_test

    if not pairs:
        return None
    rows = []
    for pair in pairs:
        tname, cname = str(pair["treatment"]), str(pair["control"])
        alternative = str(pair.get("alternative") or "two-sided")
        alpha = float(pair.get("alpha") or 0.05)
        t_runs = [_run(r) for r in runs if r["setting"] == tname]
        c_runs = [_run(r) for r in runs if r["setting"] == cname]
        res = welch([r["rate"] for r in t_runs], [r["rate"] for r in c_runs], alternative,
                    confidence, alpha)  # fmt: skip
        perm = permutation_test([r["rate"] for r in t_runs], [r["rate"] for r in c_runs],
                                alternative)  # fmt: skip
        cr2 = cr2_compare(cells, pair, confidence) if cells is not None else None
        rows.append({
            "name": pair["name"], "role": pair.get("role"), "treatment": tname,
            "control": cname, "alternative": alternative, "alpha": alpha,
            **res, "treatment_runs": t_runs, "control_runs": c_runs,
            "permutation": perm, "cr2": cr2,
        })  # fmt: skip
    glmm_block = None
    if cells is not None:
        from mpreg.analysis.glmm import glmm

        glmm_block = glmm(cells, settings, conditions, pairs, confidence)
    return {
        "pairs_from": pairs_from,
        "confidence": confidence,
        "min_runs": MIN_RUNS,
        "comparisons": rows,
        "unit": unit,
        "primary_test": primary_test or ("permutation" if unit == "run" else ""),
        "unit_note": UNIT_NOTE.get(unit, ""),
        "preregistered": unit == "run",
        "glmm": glmm_block,
        "icc_ml": icc_ml(runs, confidence),
        "method": METHOD,
        "methods": {
            "welch": METHOD,
            "permutation": PERM_METHOD,
            "cr2": CR2_METHOD,
            "glmm": glmm_block["method"] if glmm_block else None,
        },  # fmt: skip
        "note": NOTE if unit != "run" else NOTE_RUN,
    }


CSV_COLUMNS = [
    "name", "role", "treatment", "control", "alternative", "alpha", "runs_treatment",
    "runs_control", "treatment_rates", "control_rates", "mean_treatment", "mean_control",
    "difference", "low", "high", "bound", "bound_side", "t", "df", "p_value", "reason",
    "permutation_p", "permutation_p_floor", "cr2_log_odds_ratio", "cr2_low", "cr2_high",
    "cr2_df", "cr2_p", "glmm_log_odds_ratio", "glmm_low", "glmm_high", "glmm_df", "glmm_p",
]  # fmt: skip


def csv_rows(block: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One flat row per comparison for run_level.csv (run rates joined by ';')."""
    out = []
    for r in block["comparisons"]:
        row = {k: r.get(k) for k in CSV_COLUMNS}
        row["treatment_rates"] = ";".join(repr(x["rate"]) for x in r["treatment_runs"])
        row["control_rates"] = ";".join(repr(x["rate"]) for x in r["control_runs"])
        perm, cr2 = r.get("permutation") or {}, r.get("cr2") or {}
        row["permutation_p"], row["permutation_p_floor"] = perm.get("p_value"), perm.get("p_floor")
        for k in ("log_odds_ratio", "low", "high", "df"):
            row[f"cr2_{k}"] = cr2.get(k)
        row["cr2_p"] = cr2.get("p_value")
        g = next((x for x in ((block.get("glmm") or {}).get("comparisons") or [])
                  if x["name"] == r["name"]), {})  # fmt: skip
        for k in ("log_odds_ratio", "low", "high", "df"):
            row[f"glmm_{k}"] = g.get(k)
        row["glmm_p"] = g.get("p_value")
        out.append(row)
    return out
