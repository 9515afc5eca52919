"""Executed-motion metrics per setting (median, IQR) and their association with success.

Read from the ledger's ``trials`` table (only the metric columns that hold any value), with the
corrections applied: excluded trials are dropped and relabelled ones take the corrected outcome.
Association with success, per setting and pooled: Mann-Whitney U (two-sided, scipy
``mannwhitneyu``, asymptotic with tie correction for large samples) between the metric in
successful and failed trials, with the rank-biserial correlation r = 2U/(n1 n0) - 1 (positive:
larger values in successful trials). Descriptive: metrics are recorded outcomes, not
randomized, and an association is not a mechanism.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.ledger.vocabulary import METRICS

ASSOCIATION_TEST = (
    "Mann-Whitney U, two-sided (scipy.stats.mannwhitneyu), success vs failure; "
    "effect size rank-biserial r = 2U/(n_success*n_failure) - 1"
)


def present_metrics(engine: Any) -> list[str]:
    """Metric columns with at least one non-null value (one aggregate query)."""
    sql = "SELECT " + ", ".join(f"COUNT({m})" for m in METRICS) + " FROM trials"
    with engine.connect() as conn:
        row = conn.exec_driver_sql(sql).first()
    return [m for m, n in zip(METRICS, row, strict=True) if n]


def _lit(name: str) -> str:
    return "'" + str(name).replace("'", "''") + "'"


def load_metrics(
    engine: Any,
    corrections: Sequence[Mapping[str, Any]],
    settings: Sequence[str],
    metrics: Sequence[str] | None = None,
    where: str | None = None,
    extra: Sequence[str] = (),
):
    """Kept trials' metrics as arrays: (setting codes, success 0/1, values[n, len(metrics)]).

    Setting codes index ``settings``. ``extra``: numeric SQL expressions over a trials row
    (e.g. ``checkpoint_id``) read with each trial and appended to ``values`` after the metric
    columns; they do not select trials. Uncorrected trials are fetched in one query through the
    DB-API cursor (no per-row ORM work), setting and outcome packed into one integer in SQL;
    the few corrected trials are fetched by id and their corrections applied here. ``where``
    (a predicate on trials rows, `mpreg.analysis.scope`) limits the trials read.
    """
    import numpy as np

    metrics = list(metrics) if metrics is not None else present_metrics(engine)
    if not metrics or not settings:
        return None
    code = (
        "CASE setting "
        + " ".join(f"WHEN {_lit(s)} THEN {i}" for i, s in enumerate(settings))
        + " ELSE -1 END"
    )
    packed = f"({code}) * 2 + CASE WHEN success THEN 1 ELSE 0 END"
    any_metric = " OR ".join(f"{m} IS NOT NULL" for m in metrics)
    if where:
        any_metric = f"{any_metric}) AND ({where}"
    cols = ", ".join([*metrics, *extra])
    corrected = sorted({int(c["trial_id"]) for c in corrections})
    excluded = {int(c["trial_id"]) for c in corrections if c["action"] == "exclude"}
    relabel: dict[int, int] = {}
    for c in sorted(corrections, key=lambda c: c["id"]):
        if c["action"] == "relabel" and c.get("new_success") is not None:
            relabel[int(c["trial_id"])] = int(bool(c["new_success"]))
    not_corrected = " AND id NOT IN (SELECT trial_id FROM corrections)" if corrected else ""
    main_sql = f"SELECT {packed}, {cols} FROM trials WHERE ({any_metric}){not_corrected}"
    with engine.connect() as conn:
        cur = conn.connection.driver_connection.cursor()
        try:
            cur.execute(main_sql)
            main = np.array(cur.fetchall(), dtype=float).reshape(-1, 1 + len(metrics) + len(extra))
            extra = []
            if corrected:
                ids = ", ".join(str(i) for i in corrected)
                cur.execute(
                    f"SELECT id, {packed}, {cols} FROM trials WHERE ({any_metric}) "
                    f"AND id IN ({ids})"
                )
                for row in cur.fetchall():
                    tid = int(row[0])
                    if tid in excluded:
                        continue
                    p = int(row[1])
                    if tid in relabel:
                        p = (p // 2) * 2 + relabel[tid]
                    extra.append((p, *row[2:]))
        finally:
            cur.close()
    if extra:
        main = np.vstack([main, np.array(extra, dtype=float)])
    main = main[main[:, 0] >= 0]
    packed_codes = main[:, 0].astype(np.int64)
    return packed_codes // 2, packed_codes % 2, main[:, 1:], metrics


def _assoc(values, success) -> dict[str, Any]:
    import numpy as np
    from scipy.stats import mannwhitneyu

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
    if ok.size and bad.size:
        res = mannwhitneyu(ok, bad, alternative="two-sided")
        out["u"] = float(res.statistic)
        out["p_value"] = float(res.pvalue)
        out["rank_biserial"] = float(2 * res.statistic / (ok.size * bad.size) - 1)
    return out


def motion_summary(
    engine: Any,
    corrections: Sequence[Mapping[str, Any]],
    settings: Sequence[str],
    metrics: Sequence[str] | None = None,
    where: str | None = None,
    loaded: Any = None,
) -> dict[str, Any] | None:
    """Per-setting median/IQR of each recorded metric and its association with success
    (over the trials ``where`` selects; all of them by default). ``loaded``: the trials as
    ``load_metrics`` returned them (extra columns after the metrics are ignored)."""
    import numpy as np

    if loaded is None:
        loaded = load_metrics(engine, corrections, settings, metrics, where)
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
