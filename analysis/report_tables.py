"""The report's tables: number formatting (``pct``, ``num``, ``pval``) and one builder per
table, each (columns, rows) of display text from the report document, in report order
(``sections``); the renderers (``report_render``) and ``mpreg report``'s terminal table use them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def pct(x: float | None, digits: int = 2) -> str:
    return "" if x is None else f"{100 * x:.{digits}f}"


def num(x: float | None, digits: int = 3) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def pval(p: float | None, digits: int = 3) -> str:
    """A p-value at ``digits`` decimals; one that would round to zero is shown as a bound
    ("<0.001"), never as "0.000" (a p-value is never zero)."""
    if p is None:
        return ""
    floor = 10.0**-digits
    return f"<{floor:.{digits}f}" if p < floor / 2 else f"{p:.{digits}f}"


def setting_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    cols = ["setting", "successes/trials", "rate %", f"Wilson {_c(doc)}% CI"]
    rows = [
        [r["label"], f"{r['successes']}/{r['trials']}", pct(r["rate"]),
         f"{pct(r['wilson_low'])} to {pct(r['wilson_high'])}"]
        for r in doc["settings"]
    ]  # fmt: skip
    return cols, rows


def factorial_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    f = doc["factorial"]
    if not f:
        return None
    cols = ["contrast", "estimate (pp)", f"{_c(doc)}% CI (pp)"]
    rows = []
    for item in [f["main_effect_jerk"], f["main_effect_curvature"], f["interaction"],
                 *f["simple_effects"]]:  # fmt: skip
        rows.append([item["name"], f"{item['estimate']:+.3f}",
                     f"{item['low']:+.2f} to {item['high']:+.2f}"])  # fmt: skip
    return cols, rows


def pairwise_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    cols = ["a", "b", "a - b (pp)", f"Newcombe {_c(doc)}% CI (pp)", "p", "p (Holm)"]
    rows = [
        [r["a"], r["b"], f"{100 * r['difference']:+.2f}",
         f"{100 * r['low']:+.2f} to {100 * r['high']:+.2f}", pval(r["p_value"]), pval(r["p_holm"])]
        for r in doc["pairwise"]
    ]  # fmt: skip
    return cols, rows


def condition_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    if not doc["conditions"]:
        return None
    cols = ["setting", "condition", "successes/trials", "rate %", f"Wilson {_c(doc)}% CI"]
    rows = [
        [r["label"], r["condition"], f"{r['successes']}/{r['trials']}", pct(r["rate"]),
         f"{pct(r['wilson_low'])} to {pct(r['wilson_high'])}"]
        for r in doc["conditions"]
    ]  # fmt: skip
    return cols, rows


def _seed(x: Any) -> str:
    return "" if x is None else str(x)


def runs_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    tr = doc.get("training_runs")
    if not tr or not tr["runs"]:
        return None
    cols = ["setting", "checkpoint", "training seed", "successes/trials", "rate %",
            f"Wilson {_c(doc)}% CI"]  # fmt: skip
    rows = [
        [r["setting"], r["checkpoint"], _seed(r["training_seed"]),
         f"{r['successes']}/{r['trials']}", pct(r["rate"]),
         f"{pct(r['wilson_low'])} to {pct(r['wilson_high'])}"]
        for r in tr["runs"]
    ]  # fmt: skip
    return cols, rows


def between_runs_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    tr = doc.get("training_runs")
    if not tr or not tr["between_runs"]:
        return None
    cols = ["setting", "runs", "rate % (lowest to highest run)", "p (equal success across runs)"]
    rows = [
        [t["setting"], str(t["runs"]), f"{pct(t['min_rate'])} to {pct(t['max_rate'])}",
         pval(t["p_value"])]
        for t in tr["between_runs"]
    ]  # fmt: skip
    return cols, rows


def icc_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    tr = doc.get("training_runs")
    icc = tr.get("icc") if tr else None
    if not icc or not icc.get("pooled"):
        return None
    cols = ["settings", "runs", "trials", "ICC", f"{_c(doc)}% CI", "F", "p (ICC = 0)"]
    rows = []
    pooled = icc["pooled"]
    n_set = len(pooled["settings"])
    for label, r in [(f"pooled ({n_set} setting{'s' if n_set > 1 else ''})", pooled)] + [
        (r["setting"], r) for r in icc["per_setting"]
    ]:
        if r.get("icc") is None:
            rows.append([label, str(r.get("runs", "")), str(r.get("trials", "")), "undefined",
                         "", "", ""])  # fmt: skip
            continue
        rows.append([label, str(r["runs"]), str(r["trials"]), num(r["icc"]),
                     f"{num(r['low'])} to {num(r['high'])}", num(r["f"]),
                     pval(r["p_value"])])  # fmt: skip
    return cols, rows


def _pp(x: float | None) -> str:
    return "" if x is None else f"{100 * x:+.2f}"


def run_level_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    rl = doc.get("run_level")
    if not rl or not rl["comparisons"]:
        return None
    cols = ["comparison", "alternative", "runs (treatment/control)", "treatment run rates %",
            "control run rates %", "mean difference (pp)", f"Welch {_c(doc)}% CI (pp)",
            "one-sided bound (pp)", "t (df)", "p"]  # fmt: skip
    rows = []
    for r in rl["comparisons"]:
        rates = [", ".join(pct(x["rate"], 1) for x in r[k]) for k in
                 ("treatment_runs", "control_runs")]  # fmt: skip
        row = [f"{r['name']} ({r['treatment']} - {r['control']})", r["alternative"],
               f"{r['runs_treatment']}/{r['runs_control']}", *rates]  # fmt: skip
        if not r["estimated"]:
            rows.append(row + [_pp(_mean_diff(r)), f"not estimated: {r['reason']}", "", "", ""])
            continue
        bound = "" if r["bound"] is None else f"{r['bound_side']} {_pp(r['bound'])}"
        rows.append(row + [
            _pp(r["difference"]), f"{_pp(r['low'])} to {_pp(r['high'])}", bound,
            f"{r['t']:.3f} ({r['df']:.2f})", pval(r["p_value"], 4),
        ])  # fmt: skip
    return cols, rows


def _mean_diff(r: Mapping[str, Any]) -> float | None:
    """Treatment minus control mean run rate when both arms have runs (else None)."""
    if r["mean_treatment"] is None or r["mean_control"] is None:
        return None
    return r["mean_treatment"] - r["mean_control"]


def model_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    m = doc["model"]
    if not m or not m.get("fitted"):
        return None
    cols = ["term", "log-odds", "SE", f"{_c(doc)}% CI", "odds ratio", "p"]
    rows = [
        [c["term"], num(c["estimate"]), num(c["se"]), f"{num(c['low'])} to {num(c['high'])}",
         num(c["odds_ratio"]), pval(c["p_value"])]
        for c in m["coefficients"]
    ]  # fmt: skip
    return cols, rows


def motion_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    mo = doc["motion"]
    if not mo:
        return None
    cols = ["metric", "setting", "n", "median", "IQR (q1 to q3)"]
    rows = [
        [r["metric"], r["setting"], str(r["n"]), f"{r['median']:.4g}",
         f"{r['q1']:.4g} to {r['q3']:.4g}"]
        for r in mo["per_setting"]
    ]  # fmt: skip
    return cols, rows


def _est_ci(e: Mapping[str, Any] | None, digits: int = 4) -> str:
    """'estimate (low to high)' of an effect dict, '' when absent."""
    if not e or e.get("estimate") is None:
        return ""
    lo, hi = e.get("low"), e.get("high")
    ci = "" if lo is None or hi is None else f" ({lo:+.{digits}g} to {hi:+.{digits}g})"
    return f"{e['estimate']:+.{digits}g}{ci}"


def _arm_text(a: Mapping[str, Any]) -> str:
    if a.get("median") is None:
        return f"n {a['n']}"
    return f"{a['median']:.4g} ({a['q1']:.4g} to {a['q3']:.4g}), n {a['n']}, {a['checkpoints']} ck"


def mechanism_fall_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    mech = doc.get("mechanism")
    if not mech or not mech["comparisons"]:
        return None
    cols = ["comparison", "metric", "treatment median (IQR)", "control median (IQR)",
            "MW p (trials independent)", "rank-biserial r",
            f"treatment - control mean, clustered {_c(doc)}% CI", "p (clustered)"]  # fmt: skip
    rows = []
    for r in mech["comparisons"]:
        mw, d = r["mann_whitney"] or {}, r["difference"]
        rows.append([
            f"{r['name']} ({r['treatment']} - {r['control']})", r["metric"],
            _arm_text(r["treatment_arm"]), _arm_text(r["control_arm"]),
            pval(mw.get("p_value"), 4), num(mw.get("rank_biserial")),
            _est_ci(d) if d["estimated"] else f"not estimated: {d['reason']}",
            pval(d.get("p_value"), 4),
        ])  # fmt: skip
    return cols, rows


def mechanism_mediation_table(
    doc: Mapping[str, Any],
) -> tuple[list[str], list[list[str]]] | None:
    mech = doc.get("mechanism")
    if not mech or not mech["comparisons"]:
        return None
    cols = ["comparison", "metric", f"ACME ({_c(doc)}% CI)", "p", "ADE (CI)", "p",
            "total effect (CI)", "p", "proportion mediated (CI)", "trials",
            "checkpoints"]  # fmt: skip
    rows = []
    for r in mech["comparisons"]:
        m = r["mediation"]
        label = f"{r['name']} ({r['treatment']} - {r['control']})"
        if not m["estimated"]:
            rows.append([label, r["metric"], f"not estimated: {m['reason']}",
                         *[""] * 8])  # fmt: skip
            continue
        rows.append([
            label, r["metric"],
            _est_ci(m["acme"], 3), pval(m["acme"]["p_value"]),
            _est_ci(m["ade"], 3), pval(m["ade"]["p_value"]),
            _est_ci(m["total"], 3), pval(m["total"]["p_value"]),
            _est_ci(m["proportion_mediated"], 3), str(m["n_trials"]), str(m["n_checkpoints"]),
        ])  # fmt: skip
    return cols, rows


def system_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    sc = doc["system_comparison"]
    if not sc:
        return None
    cols = ["system", "successes/trials", "rate %", f"Wilson {_c(doc)}% CI"]
    rows = [
        [r["label"], f"{r['successes']}/{r['trials']}", pct(r["rate"]),
         f"{pct(r['wilson_low'])} to {pct(r['wilson_high'])}"]
        for r in sc["settings"]
    ]  # fmt: skip
    return cols, rows


def _pp_ci(e: Mapping[str, Any] | None) -> str:
    if e is None:
        return ""
    return f"{100 * e['estimate']:+.2f} ({100 * e['low']:+.2f} to {100 * e['high']:+.2f})"


def original_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    oc = doc.get("original_comparison")
    if not oc or not oc["hypotheses"]:
        return None
    cols = ["hypothesis", "treatment - control", "original pp (CI)", "replication pp (CI)",
            "replication - original pp (MOVER CI)", "p (between studies)",
            "reading, trial level (one rule)"]  # fmt: skip
    rows = []
    for h in oc["hypotheses"]:
        b = h["between_studies"]
        rows.append([
            f"{h['name']} ({h['role']})", f"{h['treatment']} - {h['control']}",
            _pp_ci(h["original"]), _pp_ci(h["replication"]),
            "" if b is None else _pp_ci({"estimate": b["difference"], "low": b["low"],
                                         "high": b["high"]}),
            "" if b is None else pval(b["p_value"]),
            h.get("reading") or "",
        ])  # fmt: skip
    return cols, rows


def original_rates_table(doc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    oc = doc.get("original_comparison")
    if not oc or not oc["settings"]:
        return None
    cols = ["setting", "original", f"original Wilson {_c(doc)}% CI", "replication",
            f"replication Wilson {_c(doc)}% CI"]  # fmt: skip

    def cell(e: Mapping[str, Any] | None) -> list[str]:
        if e is None:
            return ["", ""]
        return [f"{e['successes']}/{e['trials']} ({pct(e['rate'])}%)",
                f"{pct(e['wilson_low'])} to {pct(e['wilson_high'])}"]  # fmt: skip

    rows = [[r["label"], *cell(r["original"]), *cell(r["replication"])] for r in oc["settings"]]
    return cols, rows


def _c(doc: Mapping[str, Any]) -> str:
    return f"{100 * doc['confidence']:g}"


def sections(doc: Mapping[str, Any]) -> list[tuple[str, tuple[list[str], list[list[str]]] | None]]:
    """(title, table) pairs in report order; a None table is skipped."""
    from mpreg.analysis import report_readings as RR

    run_unit = (doc.get("run_level") or {}).get("unit") == "run"
    return [
        ("Success by setting", setting_table(doc)),
        (
            "Run-level inference per hypothesis (unit: training run"
            + ("; the protocol's declared unit)" if run_unit else "; not this protocol's unit)"),
            RR.run_inference_table(doc),
        ),
        ("Both readings against the original (unit named per row)", RR.readings_table(doc)),
        (
            "Primary hypothesis against the original's effect: TOST and replication Bayes factor",
            RR.primary_table(doc),
        ),
        ("Heterogeneity between the two studies (log odds ratio)", RR.heterogeneity_table(doc)),
        ("Original beside replication: preregistered differences", original_table(doc)),
        ("Original beside replication: success per setting", original_rates_table(doc)),
        ("2 x 2 component decomposition (percentage points)", factorial_table(doc)),
        ("Pairwise differences (descriptive)", pairwise_table(doc)),
        ("Success by setting and condition", condition_table(doc)),
        ("Success by training run (checkpoint)", runs_table(doc)),
        ("Do a setting's training runs differ?", between_runs_table(doc)),
        ("Between-run intraclass correlation", icc_table(doc)),
        (
            "Run-level sensitivity analysis (post hoc, not preregistered)",
            run_level_table(doc),
        ),
        ("Logistic model", model_table(doc)),
        ("Executed-motion metrics", motion_table(doc)),
        ("Executed motion: did the metric fall under treatment?", mechanism_fall_table(doc)),
        (
            "Executed motion: does the metric mediate success? (descriptive)",
            mechanism_mediation_table(doc),
        ),
        (
            "Earlier non-concurrent system comparison (excluded from component attribution)",
            system_table(doc),
        ),
    ]
