"""Reading the replication against the original, as replication science does.

Per preregistered hypothesis (treatment minus control), at two units, labelled:

* **one rule** for consistent / inconsistent / inconclusive (``classify``; the verdict and the
  report use it): *consistent* when the original's estimate lies inside the replication's
  interval AND the between-studies interval of d_replication - d_original contains 0;
  *inconsistent* when the between-studies interval excludes 0 AND the original's estimate lies
  outside the replication's interval; *inconclusive* otherwise (the two signals disagree).
  The between-studies interval is built from each study's own interval for its difference,
  so it never collapses at 0/n or n/n as Wald variances do: at the trial level a MOVER
  interval (Zou & Donner 2008) from the four arms' Wilson intervals (the Newcombe-style contrast
  (p1 - p2) - (p3 - p4), ``factorial.contrast``); at the run level the replication's Welch
  SE on run rates and the original's Newcombe half-width (read as a normal SE, per side) are
  added in quadrature and referred to t on the Welch-Satterthwaite df of the sum (Satterthwaite
  1946; the original's df infinite), since the MOVER quadrature of a t(~4) half-width and a
  normal one over-covered (0.971-0.975); its p is the largest alpha at which the interval
  still excludes 0 (found by bisection on the level).
* **TOST** of the primary hypothesis against the original's effect: equivalence bounds
  +-margin (``analysis.equivalence_margin``, else |original effect|), trial level with
  statsmodels ``tost_proportions_2indep`` (score method), run level with statsmodels
  ``ttost_ind`` on the run rates (Welch); the upper one-sided part alone says whether an
  effect as large as the original's is rejected.
* **replication Bayes factor** (Verhagen & Wagenmakers 2014, J Exp Psychol Gen 143:1457-
  1475), normal approximation on the log odds ratio: the original's posterior under a flat
  prior, N(theta_o, s_o^2), is the replication hypothesis' prior, so BF_r0 =
  N(theta_r; theta_o, s_o^2 + s_r^2) / N(theta_r; 0, s_r^2); s_r is the trial-level Wald SE
  (trials independent) or the run-level CR2 SE (``analysis/cluster_robust.py``).
* **heterogeneity** between the two studies on the log odds ratio: Cochran's Q on 1 df and
  I^2 = max(0, (Q - 1)/Q) (Higgins & Thompson 2002), with trial-level variances, with ours
  times the design effect 1 + (m - 1) ICC, and with both studies' times it (if the original's
  trials were clustered as ours). Heterogeneity, not refutation: the cells differ in base rate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import Any

RULE = (
    "consistent: the original's estimate inside the replication's interval and the "
    "between-studies interval (d_replication - d_original) containing 0; inconsistent: "
    "the between-studies interval excluding 0 and the original outside the replication's "
    "interval; inconclusive: otherwise"
)
BETWEEN_METHOD = {
    "trial": "MOVER interval for (p1 - p2)_replication - (p1 - p2)_original from the four "
    "arms' Wilson intervals (Zou & Donner 2008); p by inverting it",
    "run": "the replication's Welch SE on run rates and the original's Newcombe half-widths "
    "(as normal SEs) combined per side, t on the Welch-Satterthwaite df of their sum; p by "
    "inverting it",
}


def classify(in_interval: bool | None, rejects: bool | None) -> str | None:
    """The one rule (``RULE``): consistent / inconsistent / inconclusive."""
    if in_interval is None or rejects is None:
        return None
    if in_interval and not rejects:
        return "consistent"
    if rejects and not in_interval:
        return "inconsistent"
    return "inconclusive"


def _invert(interval: Any, lo_p: float = 1e-12) -> float:
    """p of a nested family of intervals: the largest alpha whose interval excludes 0."""
    lo, hi = interval(0.5)
    if lo <= 0 <= hi:  # contains 0 even at 50%: p >= 0.5; search (0.5, 1)
        a, b = 0.5, 1.0 - 1e-12
        for _ in range(45):
            m = (a + b) / 2
            lo, hi = interval(1 - m)
            a, b = (a, m) if not (lo <= 0 <= hi) else (m, b)
        return (a + b) / 2
    a, b = lo_p, 0.5
    lo, hi = interval(1 - lo_p)
    if not (lo <= 0 <= hi):
        return lo_p
    for _ in range(45):
        m = (a + b) / 2
        lo, hi = interval(1 - m)
        a, b = (m, b) if lo <= 0 <= hi else (a, m)
    return (a + b) / 2


def _wilson(k: int, n: int, conf: float) -> tuple[float, float]:
    """Wilson score limits in closed form (the same as statsmodels' ``wilson``; fast, for the
    bisection that inverts the MOVER interval)."""
    from scipy.special import ndtri

    z = float(ndtri(0.5 + conf / 2))
    p = k / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def _mover(terms: Sequence[tuple[float, float, float, float]]) -> tuple[float, float, float]:
    """MOVER (Zou & Donner 2008) for sum c_i e_i from (c_i, e_i, low_i, high_i)."""
    est = lo_sq = hi_sq = 0.0
    for c, e, lo, hi in terms:
        a, b = sorted((c * lo, c * hi))
        est += c * e
        lo_sq += (c * e - a) ** 2
        hi_sq += (b - c * e) ** 2
    return est, est - math.sqrt(lo_sq), est + math.sqrt(hi_sq)


def _trials_interval(rep: Sequence[int], orig: Sequence[int], conf: float) -> tuple[float, ...]:
    arms = [
        (1.0, rep[0], rep[1]),
        (-1.0, rep[2], rep[3]),
        (-1.0, orig[0], orig[1]),
        (1.0, orig[2], orig[3]),
    ]
    est, lo, hi = _mover([(c, k / n, *_wilson(k, n, conf)) for c, k, n in arms])
    # the estimate in exact rational arithmetic, as factorial.contrast: -0.08125, not
    # -0.08125000000000004 (which a table would round the other way)
    exact = float(sum(Fraction(int(c)) * Fraction(k, n) for c, k, n in arms))
    return exact, exact - (est - lo), exact + (hi - est)


def between_trials(rep: Sequence[int], orig: Sequence[int], confidence: float) -> dict[str, Any]:
    """MOVER-Wilson interval and p of d_rep - d_orig; rep/orig = (kt, nt, kc, nc)."""
    d, lo, hi = _trials_interval(rep, orig, confidence)
    p = _invert(lambda conf: _trials_interval(rep, orig, conf)[1:])
    return {"difference": d, "low": lo, "high": hi, "p_value": p, "method": BETWEEN_METHOD["trial"]}


def _welch_parts(t: Sequence[float], c: Sequence[float]) -> tuple[float, float, float] | None:
    """Difference of means, Welch SE and df (None when both arms have zero variance)."""
    import statistics

    vt, vc = statistics.variance(t) / len(t), statistics.variance(c) / len(c)
    if vt + vc == 0:
        return None
    df = (vt + vc) ** 2 / (vt**2 / (len(t) - 1) + vc**2 / (len(c) - 1))
    return statistics.fmean(t) - statistics.fmean(c), math.sqrt(vt + vc), df


def between_runs(
    t_rates: Sequence[float], c_rates: Sequence[float], orig: Sequence[int], confidence: float
) -> dict[str, Any] | None:
    """Interval and p of (mean run difference) - d_orig: Welch SE and the original's
    Newcombe half-widths combined per side, t on the Welch-Satterthwaite df."""
    from scipy.special import ndtri, stdtrit

    if len(t_rates) < 2 or len(c_rates) < 2:
        return None
    parts = _welch_parts(t_rates, c_rates)
    if parts is None:
        return None
    d_r, se, df = parts
    d_o = orig[0] / orig[1] - orig[2] / orig[3]

    def interval(conf: float) -> tuple[float, float]:
        z = float(ndtri(0.5 + conf / 2))
        _, l_o, u_o = _mover(
            [
                (1.0, orig[0] / orig[1], *_wilson(orig[0], orig[1], conf)),
                (-1.0, orig[2] / orig[3], *_wilson(orig[2], orig[3], conf)),
            ]
        )
        # each side: the original's Newcombe half-width as a normal SE beside the Welch SE,
        # referred to t on the Welch-Satterthwaite df of their sum (the original's df: inf)
        out = []
        for half_o, sign in ((u_o - d_o, -1.0), (d_o - l_o, 1.0)):  # low end, high end
            se_o = half_o / z if z > 0 else 0.0
            total = se**2 + se_o**2
            df_sum = total**2 / (se**4 / df)
            out.append(d_r - d_o + sign * float(stdtrit(df_sum, 0.5 + conf / 2)) * math.sqrt(total))
        return out[0], out[1]

    lo, hi = interval(confidence)
    return {
        "difference": d_r - d_o,
        "low": lo,
        "high": hi,
        "p_value": _invert(interval),
        "method": BETWEEN_METHOD["run"],
    }


def tost_trials(kt: int, nt: int, kc: int, nc: int, margin: float) -> dict[str, Any]:
    """TOST of |p_t - p_c| < margin (statsmodels tost_proportions_2indep, score)."""
    import warnings

    from statsmodels.stats.proportion import tost_proportions_2indep

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = tost_proportions_2indep(
            kt, nt, kc, nc, -margin, margin, method="score", compare="diff"
        )
    return {
        "p_value": float(res.pvalue),
        "p_lower": float(res.results_larger.pvalue),
        "p_upper": float(res.results_smaller.pvalue),
        "margin": margin,
        "method": "statsmodels tost_proportions_2indep (score), bounds +-margin",
    }


def tost_runs(t_rates: Sequence[float], c_rates: Sequence[float], margin: float) -> dict[str, Any]:
    """TOST on run rates (statsmodels ttost_ind, Welch), bounds +-margin."""
    import numpy as np
    from statsmodels.stats.weightstats import ttost_ind

    p, lower, upper = ttost_ind(
        np.asarray(t_rates, float), np.asarray(c_rates, float), -margin, margin, usevar="unequal"
    )
    return {
        "p_value": float(p),
        "p_lower": float(lower[1]),
        "p_upper": float(upper[1]),
        "margin": margin,
        "method": "statsmodels ttost_ind on run rates (Welch), bounds +-margin",
    }


def log_odds_ratio(kt: int, nt: int, kc: int, nc: int) -> tuple[float, float]:
    """log OR and its Wald variance (0.5 added to every cell when one is empty)."""
    a, b, c, d = kt, nt - kt, kc, nc - kc
    if 0 in (a, b, c, d):
        a, b, c, d = a + 0.5, b + 0.5, c + 0.5, d + 0.5
    return math.log(a * d / (b * c)), 1 / a + 1 / b + 1 / c + 1 / d


def replication_bf(theta_r: float, se_r: float, theta_o: float, se_o: float) -> dict[str, Any]:
    """Verhagen & Wagenmakers' replication BF_r0, normal approximation (module doc)."""
    from scipy.stats import norm

    log_h_r = norm.logpdf(theta_r, theta_o, math.hypot(se_o, se_r))
    log_h_0 = norm.logpdf(theta_r, 0.0, se_r)
    return {
        "bf_r0": math.exp(log_h_r - log_h_0),
        "log10_bf_r0": (log_h_r - log_h_0) / math.log(10),
        "theta_replication": theta_r,
        "se_replication": se_r,
        "theta_original": theta_o,
        "se_original": se_o,
    }


def heterogeneity(theta_r: float, v_r: float, theta_o: float, v_o: float) -> dict[str, Any]:
    """Cochran's Q (1 df), its p and I^2 for two estimates."""
    from scipy.stats import chi2

    q = (theta_r - theta_o) ** 2 / (v_r + v_o)
    return {
        "q": q,
        "df": 1,
        "p_value": float(chi2.sf(q, 1)),
        "i2": max(0.0, (q - 1) / q) if q > 0 else 0.0,
    }


def reading(
    protocol: Any,
    settings: Sequence[Mapping[str, Any]],
    original: Mapping[str, tuple[int, int]],
    run_level: Mapping[str, Any] | None,
    design_effect: float | None,
) -> dict[str, Any]:
    """The report's and verdict's ``replication`` block (see the module doc)."""
    rep = {str(r["setting"]): (int(r["successes"]), int(r["trials"])) for r in settings}
    alpha = protocol.analysis.consistency_alpha
    conf = 1 - alpha
    rl = {r["name"]: r for r in ((run_level or {}).get("comparisons") or [])}
    rows = []
    hyps = [("primary", protocol.primary)] + [("secondary", h) for h in protocol.secondary]
    for role, h in hyps:
        row: dict[str, Any] = {
            "name": h.name,
            "role": role,
            "treatment": h.treatment,
            "control": h.control,
            "trial": None,
            "run": None,
        }
        if h.treatment not in original or h.control not in original:
            rows.append(row)
            continue
        if not rep.get(h.treatment, (0, 0))[1] or not rep.get(h.control, (0, 0))[1]:
            rows.append(row)
            continue
        counts = (*rep[h.treatment], *rep[h.control])
        orig = (*original[h.treatment], *original[h.control])
        row["trial"], o_est, o_lor = _trial_reading(role, h, counts, orig, conf, design_effect)
        run = rl.get(h.name)
        if run is not None and run.get("estimated"):
            row["run"] = _run_reading(role, run, orig, o_est["estimate"], o_lor, conf)
        if role == "primary":
            effect = protocol.analysis.original_effect
            effect = o_est["estimate"] if effect is None else effect
            margin = protocol.analysis.equivalence_margin or abs(effect)
            row["original_effect"] = effect
            if margin > 0:
                row["trial"]["tost"] = tost_trials(*counts, margin)
                if row["run"] is not None:
                    row["run"]["tost"] = tost_runs(
                        [x["rate"] for x in run["treatment_runs"]],
                        [x["rate"] for x in run["control_runs"]],
                        margin,
                    )
        rows.append(row)
    return {
        "rule": RULE,
        "alpha": alpha,
        "hypotheses": rows,
        "bf_note": "replication Bayes factor BF_r0 (Verhagen & Wagenmakers 2014), normal "
        "approximation on the log odds ratio, for the primary hypothesis: > 1 favours an "
        "effect like the original's over none, < 1 favours none over it (it compares only "
        "these two; an effect far from both, e.g. of the opposite sign, can give BF > 1)",
        "heterogeneity_note": "Q and I^2 on the log odds ratio between the two studies: "
        "heterogeneity of the two cells (their base rates differ), not a refutation",
    }


def _trial_reading(
    role: str, h: Any, counts: tuple[int, int, int, int], orig: tuple[int, int, int, int],
    conf: float, design_effect: float | None,
) -> tuple[dict[str, Any], dict[str, Any], tuple[float, float]]:  # fmt: skip
    """The trial-level reading of one hypothesis against the original (every trial
    independent), the original's estimate and its log odds ratio with its variance."""
    from mpreg.analysis.verdict import estimate

    kt, nt, kc, nc = counts
    okt, ont, okc, onc = orig
    r_est, o_est = estimate(kt, nt, kc, nc, h), estimate(okt, ont, okc, onc, h)
    b = between_trials(counts, orig, conf)
    inside = bool(r_est["low"] <= o_est["estimate"] <= r_est["high"])
    rejects = bool(not (b["low"] <= 0 <= b["high"]))
    th_r, v_r = log_odds_ratio(kt, nt, kc, nc)
    th_o, v_o = log_odds_ratio(okt, ont, okc, onc)
    deff = max(1.0, design_effect or 1.0)
    trial = {
        "unit": "trial (every trial independent)",
        "replication": {k: r_est[k] for k in ("estimate", "low", "high")},
        "original": {k: o_est[k] for k in ("estimate", "low", "high")},
        "original_in_interval": inside,
        "between_studies": b,
        "rejects": rejects,
        "reading": classify(inside, rejects),
        "bf": (
            replication_bf(th_r, math.sqrt(v_r), th_o, math.sqrt(v_o))
            if role == "primary"
            else None
        ),
        "heterogeneity": heterogeneity(th_r, v_r, th_o, v_o),
        "heterogeneity_design_effect": heterogeneity(th_r, v_r * deff, th_o, v_o),
        "heterogeneity_both_clustered": heterogeneity(th_r, v_r * deff, th_o, v_o * deff),
        "design_effect": deff,
    }
    return trial, o_est, (th_o, v_o)


def _run_reading(
    role: str, run: Mapping[str, Any], orig: tuple[int, int, int, int], o_estimate: float,
    o_lor: tuple[float, float], conf: float,
) -> dict[str, Any]:  # fmt: skip
    """The run-level reading of one hypothesis (its run-level comparison, estimated) against
    the original: between-studies interval on the run rates, the one rule, the CR2 BF."""
    t_rates = [x["rate"] for x in run["treatment_runs"]]
    c_rates = [x["rate"] for x in run["control_runs"]]
    br = between_runs(t_rates, c_rates, orig, conf)
    inside_r = bool(run["low"] <= o_estimate <= run["high"])
    rej_r = None if br is None else bool(not (br["low"] <= 0 <= br["high"]))
    cr2 = run.get("cr2") or {}
    th_o, v_o = o_lor
    return {
        "unit": "training run",
        "replication": {
            "estimate": run["difference"],
            "low": run["low"],
            "high": run["high"],
        },
        "original_in_interval": inside_r,
        "between_studies": br,
        "rejects": rej_r,
        "reading": classify(inside_r, rej_r),
        "bf": (
            replication_bf(cr2["log_odds_ratio"], cr2["se"], th_o, math.sqrt(v_o))
            if cr2.get("estimated") and role == "primary"
            else None
        ),
    }
