"""Between-training-run intraclass correlation (ICC) of trial success, with an interval.

A setting's trials are clustered in its training runs (checkpoints): trials of one run share
its weights, so they succeed together more often than trials of different runs. The ICC
``rho`` is the share of the outcome variance that lies between runs; for binary outcomes it is
``Var(p_run) / (p (1 - p))`` (the beta-binomial's ``1 / (a + b + 1)``).

Estimator: the one-way ANOVA estimator for binary data (Fleiss 1981, *Statistical Methods for
Rates and Proportions*, ch. 13; Ridout, Demetrio & Firth 1999, Biometrics 55:137-148, the
"ANOVA" estimator), ``rho = (MSB - MSW) / (MSB + (n0 - 1) MSW)``, computed from each run's
successes and trials. With several settings the runs are nested in settings, so a setting's
own effect is not counted as between-run variance: MSB is the between-runs-within-settings
mean square (``df = runs - settings``) and ``n0 = (N - sum_s sum_i n_si^2 / N_s) / df``
(Searle 1971, *Linear Models*, 10.6, the unbalanced nested one-way coefficient).

Interval: the F-based interval for the one-way random-effects ICC (Searle 1971; Shrout &
Fleiss 1979, ICC(1,1)): with ``F = MSB / MSW``, ``F_L = F / F_{1-a/2}(df_b, df_w)`` and
``F_U = F * F_{1-a/2}(df_w, df_b)``, the bounds are ``(F_x - 1) / (F_x + n0 - 1)``. Exact for
balanced normal data; for binary outcomes and unequal runs it is the usual approximation
(n0 in place of the common run size). With two runs per setting ``df_b`` is small and the
interval is wide: that is the honest size of what two runs say.

The lower bound can be negative (the ANOVA estimator's range is ``[-1/(n0-1), 1]``); planning
(``analysis.power``) uses ``max(rho, 0)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.ledger.errors import MpregError

METHOD = (
    "one-way ANOVA estimator of the intraclass correlation for binary data (Fleiss 1981; "
    "Ridout, Demetrio & Firth 1999), training runs nested in settings; F-based interval "
    "(Searle 1971; Shrout & Fleiss 1979 ICC(1,1)) with n0 for unequal run sizes"
)


def icc_from_mean_squares(
    msb: float, msw: float, df_b: float, df_w: float, n0: float, confidence: float = 0.95
) -> dict[str, Any]:
    """ICC, its F-based interval and the F test of ICC = 0, from one-way ANOVA mean squares."""
    from scipy.stats import f as fdist

    from mpreg.analysis.intervals import check_confidence

    alpha = 1.0 - check_confidence(confidence)
    if df_b < 1 or df_w < 1:
        raise MpregError(
            f"an ICC needs at least 2 runs and 2 trials in one run (df {df_b:g}, {df_w:g})"
        )
    if n0 <= 1:
        raise MpregError(f"an ICC needs more than one trial per run (n0 = {n0:g})")
    out: dict[str, Any] = {
        "msb": msb, "msw": msw, "df_between": df_b, "df_within": df_w, "n0": n0,
        "confidence": 1.0 - alpha,
    }  # fmt: skip
    if msw == 0.0:
        # Every run all-success or all-failure: no within-run variance.
        val = None if msb == 0.0 else 1.0
        out.update({"icc": val, "low": val, "high": val, "f": None, "p_value": None})
        return out
    icc = (msb - msw) / (msb + (n0 - 1.0) * msw)
    f = msb / msw
    f_low = f / float(fdist.ppf(1.0 - alpha / 2.0, df_b, df_w))
    f_high = f * float(fdist.ppf(1.0 - alpha / 2.0, df_w, df_b))
    low = (f_low - 1.0) / (f_low + n0 - 1.0)
    high = (f_high - 1.0) / (f_high + n0 - 1.0)
    out.update(
        {"icc": icc, "low": min(low, icc), "high": min(1.0, max(high, icc)), "f": f,
         "p_value": float(fdist.sf(f, df_b, df_w))}
    )  # fmt: skip
    return out


def binary_icc(
    groups: Mapping[str, Sequence[tuple[int, int]]], confidence: float = 0.95
) -> dict[str, Any]:
    """Between-run ICC of binary success; ``groups``: setting -> [(successes, trials) per run].

    Settings with fewer than two runs add nothing (no between-run contrast) and are left out.
    """
    used = {s: [(int(k), int(n)) for k, n in runs if n > 0] for s, runs in groups.items()}
    used = {s: runs for s, runs in used.items() if len(runs) >= 2}
    if not used:
        raise MpregError("an ICC needs a setting with at least 2 training runs")
    n_total = runs_total = 0
    ssb = ssw = sum_sq = 0.0
    for runs in used.values():
        for k, n in runs:
            if not 0 <= k <= n:
                raise MpregError(f"successes must be in 0..{n}, got {k}")
        ns = sum(n for _, n in runs)
        ks = sum(k for k, _ in runs)
        n_total += ns
        runs_total += len(runs)
        ssw += sum(k - k * k / n for k, n in runs)
        ssb += sum(k * k / n for k, n in runs) - ks * ks / ns
        sum_sq += sum(n * n for _, n in runs) / ns
    df_b = runs_total - len(used)
    df_w = n_total - runs_total
    n0 = (n_total - sum_sq) / df_b
    out = icc_from_mean_squares(ssb / df_b, ssw / df_w if df_w else 0.0, df_b, df_w, n0,
                                confidence)  # fmt: skip
    out.update(
        {"settings": list(used), "runs": runs_total, "trials": n_total, "method": METHOD}
    )  # fmt: skip
    return out


def training_run_icc(
    runs: Sequence[Mapping[str, Any]], confidence: float = 0.95
) -> dict[str, Any] | None:
    """The report's ICC block from `analysis.runs` rows: pooled over the settings with two or
    more runs, and per such setting; None when no setting has two runs."""
    groups: dict[str, list[tuple[int, int]]] = {}
    for r in runs:
        groups.setdefault(str(r["setting"]), []).append((int(r["successes"]), int(r["trials"])))
    multi = {s: g for s, g in groups.items() if len(g) >= 2}
    if not multi:
        return None
    try:
        pooled = binary_icc(multi, confidence)
    except MpregError as exc:
        return {"pooled": None, "per_setting": [], "reason": str(exc), "method": METHOD}
    per = []
    for s, g in multi.items():
        try:
            one = binary_icc({s: g}, confidence)
        except MpregError as exc:
            per.append({"setting": s, "runs": len(g), "icc": None, "reason": str(exc)})
            continue
        per.append(
            {"setting": s, **{k: v for k, v in one.items() if k not in ("settings", "method")}}
        )
    pooled = {k: v for k, v in pooled.items() if k != "method"}
    return {"pooled": pooled, "per_setting": per, "method": METHOD}
