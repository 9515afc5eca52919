"""Assemble the report: one JSON-able dict (see docs/report-json.md), then Markdown, HTML
(self-contained, figures inline as SVG), CSV/JSON tables and figure files from it.
"""

from __future__ import annotations

import csv
import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mpreg.analysis.counts import SYSTEM_NOTE, Dataset
from mpreg.analysis.factorial import MOVER_METHOD, factorial
from mpreg.analysis.intervals import (
    NEWCOMBE_METHOD,
    SCORE_TEST,
    WILSON_METHOD,
    check_confidence,
    wilson,
)
from mpreg.analysis.pairwise import HOLM, pairwise
from mpreg.ledger.errors import MpregError

REPORT_VERSION = 1

CAVEATS = [
    "Overlapping intervals are not a test: whether two settings' marginal Wilson intervals "
    "overlap says nothing definite about their difference; see the pairwise intervals.",
    "A tie is not equivalence: equal or nearly equal counts do not show that two settings "
    "perform the same; that needs an equivalence margin fixed in advance.",
    "Pooled results say nothing per condition: a pooled rate can hide opposite differences "
    "between conditions.",
    "Pairwise p-values and the factorial decomposition are descriptive (not preregistered "
    "tests); Holm's adjustment covers the pairwise family only.",
    "Wilson intervals treat trials as independent Bernoulli draws; they do not include "
    "training-run (checkpoint) variability unless several checkpoints per setting were run.",
]


def _with_interval(row: Mapping[str, Any], confidence: float) -> dict[str, Any]:
    k, n = int(row["successes"]), int(row["trials"])
    low, high = wilson(k, n, confidence)
    out = {
        "setting": row["setting"],
        "label": row.get("label") or row["setting"],
        "successes": k,
        "trials": n,
        "rate": k / n,
        "wilson_low": low,
        "wilson_high": high,
    }
    if "condition" in row:
        out = {"setting": row["setting"], "condition": row["condition"], **out}
    for extra in ("aborts", "excluded"):
        if extra in row:
            out[extra] = int(row[extra])
    return out


def _corrections(ds: Dataset) -> dict[str, Any]:
    rows = []
    for c in ds.corrections:
        rows.append(
            {
                "id": c["id"],
                "trial_id": c["trial_id"],
                "action": c["action"],
                "new_success": None if c.get("new_success") is None else bool(c["new_success"]),
                "operator": c["operator"],
                "reason": c["reason"],
                "created_at": c["created_at"],
            }
        )
    relabelled = sum(int(c.get("relabelled", 0)) for c in ds.cells)
    return {
        "applied": ds.kind == "ledger",
        "recorded": ds.recorded,
        "excluded": ds.excluded,
        "relabelled_changed": relabelled,
        "listed": rows,
    }


def build(ds: Dataset, confidence: float = 0.95, mediation: bool = False) -> dict[str, Any]:
    """The report document for a dataset (plain JSON types, unrounded proportions).

    ``mediation`` also fits the executed-motion mediation models (slow, and their
    ignorability assumption fails by construction: see ``mechanism.MEDIATION_OFF``)."""
    confidence = check_confidence(confidence)
    settings = [_with_interval(r, confidence) for r in ds.settings]
    conditions = [_with_interval(r, confidence) for r in ds.conditions]
    doc: dict[str, Any] = {
        "mpreg_report": REPORT_VERSION,
        "source": {"kind": ds.kind, "description": ds.source},
        "confidence": confidence,
        "settings": settings,
        "factorial": factorial(settings, confidence),
        "pairwise": pairwise(settings, confidence),
        "conditions": conditions,
        "model": None,
        "training_runs": None,
        "run_level": None,
        "motion": None,
        "mechanism": None,
        "corrections": _corrections(ds),
        "scope": ds.scope.to_dict() if ds.scope is not None else None,
        "system_comparison": None,
        "original_comparison": None,
        "replication": None,
        "caveats": list(CAVEATS),
        "notes": list(ds.notes),
        "methods": {
            "rate_interval": WILSON_METHOD,
            "pairwise_interval": NEWCOMBE_METHOD,
            "pairwise_test": SCORE_TEST,
            "pairwise_adjustment": HOLM,
            "factorial_interval": MOVER_METHOD,
        },
    }
    if ds.ledger is not None:  # what the figures and the page's source line quote
        from mpreg.analysis.figures import _basename
        from mpreg.ledger.errors import display_url

        shown = ds.ledger_display or display_url(ds.ledger.url)
        doc["source"]["ledger_name"] = _basename(shown)
        doc["source"]["ledger_head"] = ds.ledger.quoted_head()
    if doc["factorial"] is None:
        doc["notes"].append(
            "Factorial decomposition not computed: it needs all four component settings "
            "(full, jerk_only, curvature_only, neither)."
        )
    if ds.kind == "ledger":
        from mpreg.analysis.model import logistic_model
        from mpreg.analysis.motion import motion_summary
        from mpreg.analysis.runs import training_runs

        doc["model"] = logistic_model(ds.cells, confidence)
        protocol = _scope_protocol(ds)  # read once: run level, mechanism and original use it
        pairs: list[dict[str, Any]] = []
        pairs_from = ""
        if ds.ledger is not None:
            pairs, pairs_from = _preregistered_pairs(protocol)
            ckpts = {int(c["id"]): c for c in ds.ledger.checkpoints()}
            doc["training_runs"] = training_runs(
                ds.cells, ckpts, [r["setting"] for r in settings], confidence
            )
            from mpreg.analysis.icc import training_run_icc

            doc["training_runs"]["icc"] = training_run_icc(doc["training_runs"]["runs"], confidence)
            from mpreg.analysis.run_level import run_level

            unit = protocol.analysis.unit if protocol is not None else "trial"
            test = protocol.analysis.primary_test if protocol is not None else ""
            doc["run_level"] = run_level(
                doc["training_runs"]["runs"], pairs, pairs_from, confidence, cells=ds.cells,
                settings=[r["setting"] for r in settings],
                conditions=list(dict.fromkeys(str(c["condition"]) for c in ds.cells)),
                unit=unit, primary_test=test,
            )  # fmt: skip
        if ds.ledger is not None and ds.metric_counts:
            from mpreg.analysis.mechanism import extra_columns
            from mpreg.analysis.motion import load_metrics

            present = [m for m, n in ds.metric_counts.items() if n]
            where = ds.scope.where_sql if ds.scope is not None else None
            names = [r["setting"] for r in settings]
            conds = [str(c["condition"]) for c in ds.conditions]
            # read once for the motion summary and the mechanism (10^6 trials: seconds each)
            loaded = load_metrics(ds.ledger.engine, ds.corrections, names, present, where,
                                  extra=extra_columns(list(dict.fromkeys(conds))))  # fmt: skip
            doc["motion"] = motion_summary(
                ds.ledger.engine, ds.corrections, names, present, where, loaded=loaded
            )
            doc["mechanism"] = _mechanism(
                ds, doc, present, pairs, pairs_from, confidence, mediation, loaded
            )
        doc["original_comparison"] = _original_comparison(protocol, doc, confidence)
        doc["replication"] = _replication(protocol, doc)
    else:
        doc["model"] = {
            "fitted": False,
            "coefficients": None,
            "reason": "needs trial-level data (a ledger); counts alone carry no checkpoint "
            "or trial structure",
        }
    if ds.system_comparison is not None:
        doc["system_comparison"] = {
            "note": SYSTEM_NOTE,
            "excluded_from_component_attribution": True,
            "settings": [_with_interval(r, confidence) for r in ds.system_comparison],
        }
    return doc


def _scope_protocol(ds: Dataset) -> Any:
    """The locked protocol the report's scope analyses (its trials), or None."""
    scope = ds.scope
    if ds.ledger is None or scope is None or scope.mode != "protocol" or not scope.protocol:
        return None
    from mpreg.ledger.protocol import locked_protocol

    return locked_protocol(ds.ledger, int(scope.protocol["id"])).protocol


def _preregistered_pairs(protocol: Any) -> tuple[list[dict[str, Any]], str]:
    """The preregistered comparisons and where they come from: the hypotheses of the locked
    protocol in scope (`_scope_protocol`), else, for None, the paper's (the shipped
    protocol's H1-H5). Each pair: name, role, treatment, control, alternative, alpha."""
    pairs_from = "the locked protocol's hypotheses (treatment vs control)"
    if protocol is None:  # the paper's own comparisons, as the shipped protocol states them
        from mpreg.data import data_path
        from mpreg.ledger.protocol import load_protocol

        protocol = load_protocol(data_path("protocols", "paper-replication.toml"))
        pairs_from = (
            "no locked protocol in scope: the paper's hypotheses H1-H5 as "
            "data/protocols/paper-replication.toml states them (treatment vs control)"
        )
    hyps = [("primary", protocol.primary)] + [("secondary", h) for h in protocol.secondary]
    pairs = [
        {"name": h.name, "role": role, "treatment": h.treatment, "control": h.control,
         "alternative": h.alternative, "alpha": h.alpha}
        for role, h in hyps
    ]  # fmt: skip
    return pairs, pairs_from


def _mechanism(
    ds: Dataset,
    doc: dict[str, Any],
    metrics: Sequence[str],
    pairs: Sequence[Mapping[str, Any]],
    pairs_from: str,
    confidence: float,
    mediation: bool = False,
    loaded: Any = None,
) -> dict[str, Any] | None:
    """The executed-motion mechanism block (analysis/mechanism.py) on the analysed trials,
    for the preregistered comparisons (`_preregistered_pairs`)."""
    from mpreg.analysis.mechanism import mechanism

    pairs = [{k: p[k] for k in ("name", "treatment", "control")} for p in pairs]
    return mechanism(
        ds.ledger.engine,
        ds.corrections,
        [r["setting"] for r in doc["settings"]],
        [str(c["condition"]) for c in ds.conditions],
        pairs,
        pairs_from,
        metrics,
        ds.scope.where_sql if ds.scope is not None else None,
        confidence,
        mediation,
        loaded,
    )


def _original_comparison(
    protocol: Any, doc: dict[str, Any], confidence: float
) -> dict[str, Any] | None:
    """The original beside the replication, when the ledger's locked protocol (the one the
    report's scope analyses, `_scope_protocol`) names the study it replicates; else None."""
    if protocol is None:
        return None
    from mpreg.analysis.original import comparison

    try:
        return comparison(protocol, doc["settings"], confidence)
    except MpregError as exc:  # e.g. the named original counts are not shipped
        doc["notes"].append(f"Original beside replication not shown: {exc}.")
        return None


def _replication(protocol: Any, doc: dict[str, Any]) -> dict[str, Any] | None:
    """Both readings against the original (analysis/replication.py), when the report's
    protocol names the study it replicates; the design effect from the pooled ANOVA ICC."""
    if doc.get("original_comparison") is None or protocol is None:
        return None
    from mpreg.analysis.replication import reading
    from mpreg.analysis.verdict import original_counts

    tr = doc.get("training_runs") or {}
    pooled = (tr.get("icc") or {}).get("pooled") or {}
    deff = None
    if pooled.get("icc") is not None and pooled.get("runs"):
        m = pooled["trials"] / pooled["runs"]
        deff = 1 + (m - 1) * max(0.0, pooled["icc"])
    block = reading(protocol, doc["settings"], original_counts(protocol), doc.get("run_level"),
                    deff)  # fmt: skip
    block["unit"] = protocol.analysis.unit
    return block


# ------------------------------------------------------------------- tables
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


# ----------------------------------------------------------------- markdown
def _md_table(cols: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    esc = [[str(c).replace("|", "\\|") for c in r] for r in rows]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r) + " |" for r in esc]
    return "\n".join(lines)


def _text_blocks(doc: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """Paragraph lists per section: method notes, model status, corrections, caveats."""
    out = []
    m = doc["methods"]
    out.append(
        (
            "Methods",
            [
                f"Rates: {m['rate_interval']}, {_c(doc)}% two-sided.",
                f"Pairwise: {m['pairwise_interval']}; p-values: {m['pairwise_test']}; "
                f"{m['pairwise_adjustment']}.",
            ]
            + ([f"Factorial: {m['factorial_interval']}."] if doc["factorial"] else []),
        )
    )
    tr = doc.get("training_runs")
    if tr and tr["between_runs"]:
        tests = sorted({t["test"] for t in tr["between_runs"]})
        out.append(("Training runs", [
            "Each checkpoint is one independent training run; its counts pool every condition "
            "it was evaluated in. Between-run test: " + "; ".join(tests) + ". Descriptive, "
            "not preregistered; a large p-value does not show that the runs agree.",
        ] + _icc_lines(tr)))  # fmt: skip
    rl = doc.get("run_level")
    if rl:
        title = ("Run-level analysis (the protocol's unit)" if rl.get("unit") == "run"
                 else "Run-level sensitivity analysis (not preregistered)")  # fmt: skip
        out.append((title, [
            f"Comparisons: {rl['pairs_from']}.", f"Welch: {rl['method']}.", rl["note"],
        ]))  # fmt: skip
    from mpreg.analysis.report_readings import text_lines

    out += text_lines(doc)
    model = doc["model"]
    if model:
        if model.get("fitted"):
            lines = [f"{model['formula']}; {model['family']}; SEs {model['se_type']}."]
            lines += model.get("notes", [])
        else:
            lines = [f"Not fitted: {model['reason']}."]
        out.append(("Logistic model", lines))
    mech = doc.get("mechanism")
    if mech:
        lines = [
            f"Comparisons: {mech['pairs_from']}; metrics: {', '.join(mech['metrics'])}.",
            f"Medians/IQR and the Mann-Whitney test: {mech['methods']['mann_whitney']}.",
            f"Difference of means: {mech['methods']['difference']}.",
            f"Mediation: {mech['methods']['mediation']}.",
            mech["independence_note"],
        ]
        for r in mech["comparisons"]:
            for d in r["mediation"].get("dropped_conditions") or []:
                lines.append(
                    f"{r['name']}, {r['metric']}: condition {d['condition']!r} left out of the "
                    f"mediation fit ({d['successes']}/{d['trials']} successes: one outcome only)."
                )
        lines.append(mech["caveat"])
        out.append(("Executed-motion mechanism", lines))
    corr = doc["corrections"]
    if corr["applied"]:
        lines = [
            f"{corr['recorded']} trials recorded; {corr['excluded']} excluded by correction; "
            f"{corr['relabelled_changed']} relabelled to a different outcome."
        ]
        for c in corr["listed"]:
            what = c["action"] if c["action"] == "exclude" else (
                f"relabel to {'success' if c['new_success'] else 'failure'}")  # fmt: skip
            lines.append(
                f"Correction {c['id']}: trial {c['trial_id']} {what} by {c['operator']} "
                f"({c['created_at']}): {c['reason']}"
            )
        out.append(("Corrections", lines))
    oc = doc.get("original_comparison")
    if oc:
        out.append(("Original beside replication", [
            f"Replicates: {oc['replicates']} (counts: {oc['original_counts']}).",
            f"{oc['note']} Between-studies interval: {oc['between_studies_method']}, at "
            f"{100 * (1 - oc['consistency_alpha']):g}%; the reading follows the one rule "
            "(see 'Reading against the original').",
        ]))  # fmt: skip
    if doc["system_comparison"]:
        out.append(("System comparison", [doc["system_comparison"]["note"] + "."]))
    if doc["notes"]:
        out.append(("Notes", list(doc["notes"])))
    out.append(("What these numbers do not show", list(doc["caveats"])))
    return out


def _icc_lines(tr: Mapping[str, Any]) -> list[str]:
    """What the between-run ICC is and what it does to a design (report text)."""
    icc = tr.get("icc")
    if not icc:
        return []
    lines = [f"Between-run ICC: {icc['method']}."]
    pooled = icc.get("pooled")
    if pooled and pooled.get("icc") is not None:
        m = pooled["trials"] / pooled["runs"]
        rho = max(0.0, pooled["icc"])
        lines.append(
            f"At the pooled ICC ({pooled['icc']:.3f}) a setting's {m:.0f} trials per run count "
            f"as {m / (1 + (m - 1) * rho):.1f} independent trials each (design effect "
            f"{1 + (m - 1) * rho:.2f}); `mpreg replicate power --icc-from-ledger` plans runs and "
            "trials with it. With few runs per setting the interval is wide."
        )
    elif icc.get("reason"):
        lines.append(f"Between-run ICC not estimated: {icc['reason']}.")
    return lines


def scope_lines(doc: Mapping[str, Any]) -> list[str]:
    """What the report analysed and what it left out, and why (ledger input; else none)."""
    if not doc.get("scope"):
        return []
    from mpreg.analysis.scope import ALL_TRIALS_HINT, describe

    return describe(doc["scope"], ALL_TRIALS_HINT)


def source_line(doc: Mapping[str, Any]) -> str:
    """The source as a reader can use it: a ledger by its file's name and quoted head (a
    reader has no file at the path it had on the machine that wrote the report)."""
    src = doc["source"]
    if src.get("ledger_name") is not None:
        head = f", head {src['ledger_head']}" if src.get("ledger_head") else ""
        return (f"the study's ledger ({src['ledger_name']}{head}; trial-level, corrections "
                "applied)")  # fmt: skip
    return str(src["description"])


def verdict_lines(doc: Mapping[str, Any]) -> list[str]:
    """The verdict, first on the page: per preregistered hypothesis, at the protocol's
    declared unit, whether it is rejected and how it reads against the original."""
    rep = doc.get("replication")
    if not rep or not rep.get("hypotheses"):
        return []
    unit = rep.get("unit") or "trial"
    unit_words = "training run" if unit == "run" else "trial"
    lines = [f"At the protocol's declared unit ({unit_words}); the rule: {rep['rule']}."]
    for h in rep["hypotheses"]:
        r = h.get(unit) or h.get("trial") or {}
        what = ("rejected: evidence of the preregistered difference" if r.get("rejects")
                else "not rejected: no evidence of the preregistered difference")  # fmt: skip
        line = (f"{h['name']} ({h['role']}; {h['treatment']} vs {h['control']}): {what}; "
                f"against the original: {r.get('reading') or 'not read'}")  # fmt: skip
        other = h.get("run") if unit != "run" else None
        if other and other.get("reading"):
            line += (f" (training run as the unit, not preregistered: "
                     f"{'rejected' if other.get('rejects') else 'not rejected'}; "
                     f"{other['reading']})")  # fmt: skip
        lines.append(line + ".")
    return lines


FIGURE_AFTER = {
    "fig2_success": "Success by setting",
    "fig_original_vs_replication": "Original beside replication: preregistered differences",
    "fig_conditions": "Success by setting and condition",
    "fig_metrics": "Executed-motion metrics",
}


def _placed(doc: Mapping[str, Any], stems: Sequence[str]) -> dict[str, list[str]]:
    """Section title -> the figures drawn after that section's table (a figure whose table
    is absent follows the last table)."""
    shown = [t for t, table in sections(doc) if table is not None]
    out: dict[str, list[str]] = {}
    for stem in stems:
        title = FIGURE_AFTER.get(stem)
        out.setdefault(title if title in shown else (shown[-1] if shown else ""), []).append(stem)
    return out


def markdown(doc: Mapping[str, Any], figures: Sequence[str] = ()) -> str:
    """The report as Markdown (the verdict first; each figure after its first table)."""
    parts = ["# mpreg report", "", f"Source: {source_line(doc)}.", ""]
    if verdict_lines(doc):
        parts += ["## Verdict", ""] + [f"- {ln}" for ln in verdict_lines(doc)] + [""]
    if scope_lines(doc):
        parts += [f"- {ln}" for ln in scope_lines(doc)] + [""]
    placed = _placed(doc, [f.rsplit(".", 1)[0] for f in figures])
    by_stem = {f.rsplit(".", 1)[0]: f for f in figures}
    for f in placed.get("", []):
        parts += [f"![{by_stem[f]}]({by_stem[f]})", ""]
    for title, table in sections(doc):
        if table is None:
            continue
        parts += [f"## {title}", "", _md_table(*table), ""]
        for f in placed.get(title, []):
            parts += [f"![{by_stem[f]}]({by_stem[f]})", ""]
    for title, lines in _text_blocks(doc):
        parts += [f"## {title}", ""] + [f"- {ln}" for ln in lines] + [""]
    return "\n".join(parts)


def html_report(doc: Mapping[str, Any], svgs: Sequence[tuple[str, str]] = (),
                stems: Sequence[str] = ()) -> str:  # fmt: skip
    """A self-contained HTML page: the verdict first, then tables, each figure (inline SVG,
    its caption once, as text) after its first table, then methods and caveats. ``stems``:
    the figures' names, in ``svgs`` order (without them the figures follow the tables)."""
    e = html.escape
    body = [f"<h1>mpreg report</h1><p>Source: {e(source_line(doc))}.</p>"]
    if verdict_lines(doc):
        lis = "".join(f"<li>{e(ln)}</li>" for ln in verdict_lines(doc))
        body.append(f"<section id='verdict'><h2>Verdict</h2><ul>{lis}</ul></section>")
    if scope_lines(doc):
        body.append("<ul>" + "".join(f"<li>{e(ln)}</li>" for ln in scope_lines(doc)) + "</ul>")
    stems = list(stems) or [f"figure{i}" for i in range(len(svgs))]
    figs = dict(zip(stems, svgs, strict=True))
    placed = _placed(doc, stems)

    def fig_html(stem: str) -> str:
        caption, svg = figs[stem]
        return f"<figure id='{e(stem)}'>{svg}<figcaption>{e(caption)}</figcaption></figure>"

    body += [fig_html(s) for s in placed.get("", [])]
    for title, table in sections(doc):
        if table is None:
            continue
        cols, rows = table
        head = "".join(f"<th>{e(c)}</th>" for c in cols)
        trs = "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in r) + "</tr>" for r in rows)
        body.append(f"<h2>{e(title)}</h2><div class='tw'><table><tr>{head}</tr>{trs}</table></div>")
        body += [fig_html(s) for s in placed.get(title, [])]
    for title, lines in _text_blocks(doc):
        lis = "".join(f"<li>{e(ln)}</li>" for ln in lines)
        body.append(f"<h2>{e(title)}</h2><ul>{lis}</ul>")
    style = (
        "body{font-family:system-ui,sans-serif;max-width:60rem;margin:2rem auto;padding:0 1rem}"
        "table{border-collapse:collapse;margin:.5rem 0}td,th{border:1px solid #ccc;"
        "padding:.2rem .5rem;text-align:left;overflow-wrap:break-word}figure{margin:1rem 0}"
        "figure svg{max-width:100%;height:auto}figcaption{font-size:.9rem;color:#444}"
        ".tw{max-width:100%;overflow-x:auto}li,p{overflow-wrap:anywhere}"
        "#verdict{border-left:4px solid #1f4e79;padding-left:.8rem}"
    )
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>mpreg report</title>"
        f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n"
    )


# ------------------------------------------------------------------ writing
def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]], cols: Sequence[str]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(cols), extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})


SETTING_COLUMNS = ["setting", "label", "successes", "trials", "rate", "wilson_low", "wilson_high"]
PAIR_COLUMNS = ["a", "b", "difference", "low", "high", "p_value", "p_holm", "test",
                "interval_method"]  # fmt: skip
EFFECT_COLUMNS = ["name", "description", "estimate", "low", "high", "units", "method"]


ORIGINAL_COLUMNS = [
    "name", "role", "treatment", "control", "original_estimate", "original_low",
    "original_high", "replication_estimate", "replication_low", "replication_high",
    "between_studies_difference", "between_studies_low", "between_studies_high",
    "between_studies_p", "consistent", "reading",
]  # fmt: skip


def _original_rows(oc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One flat row per hypothesis for original_comparison.csv."""
    out = []
    for h in oc["hypotheses"]:
        row = {k: h.get(k) for k in ("name", "role", "treatment", "control", "consistent",
                                     "reading")}  # fmt: skip
        for study in ("original", "replication"):
            e = h[study] or {}
            for k in ("estimate", "low", "high"):
                row[f"{study}_{k}"] = e.get(k)
        b = h["between_studies"] or {}
        row.update({"between_studies_difference": b.get("difference"),
                    "between_studies_low": b.get("low"), "between_studies_high": b.get("high"),
                    "between_studies_p": b.get("p_value")})  # fmt: skip
        out.append(row)
    return out


def build_figures(doc: Mapping[str, Any]) -> list[tuple[str, str, Any]]:
    """(stem, caption, Figure) for every figure this document supports; each says what it
    is of (`figures.context_line`) and uses the design effect the report measures."""
    from mpreg.analysis import figures as F

    paper = doc["source"]["kind"] == "paper"
    ctx = F.context_line(doc)
    icc, m_per_run = F.design_effects(doc)
    runs = (doc.get("training_runs") or {}).get("runs") or []
    fig = F.fig2(doc["settings"], doc["confidence"], paper=paper, context=ctx, runs=runs,
                 icc=icc, m_per_run=m_per_run)  # fmt: skip
    out = [("fig2_success", fig._mpreg_caption, fig)]
    if doc["conditions"]:
        setting_n = {r["setting"]: r["trials"] for r in doc["settings"]}
        fig_c = F.condition_figure(doc["conditions"], doc["confidence"], ctx, icc, m_per_run,
                                   setting_n)  # fmt: skip
        out.append(("fig_conditions", fig_c._mpreg_caption, fig_c))
    oc = doc.get("original_comparison")
    if oc and (oc["hypotheses"] or oc["settings"]):
        fig_o = F.original_figure(oc, doc.get("replication"), ctx)
        out.append(("fig_original_vs_replication", fig_o._mpreg_caption, fig_o))
    if doc["motion"]:
        fig_m = F.metrics_figure(doc["motion"], ctx)
        out.append(("fig_metrics", fig_m._mpreg_caption, fig_m))
    return out


def write(doc: Mapping[str, Any], out_dir: str | Path, figures: bool = True) -> list[Path]:
    """Write report.md, report.html, report.json, the CSV tables and (unless ``figures`` is
    False: the golden tests' fast path) the figures, which the pages then leave out."""
    from mpreg.analysis import figures as F

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    figs = build_figures(doc) if figures else []
    svgs = []
    for stem, caption, fig in figs:
        paths, svg = F.save_with_svg(fig, out, stem)
        written += paths
        svgs.append((caption, svg))
        F.close(fig)
    (out / "report.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    (out / "report.md").write_text(markdown(doc, [f"{s}.png" for s, _, _ in figs]))
    (out / "report.html").write_text(html_report(doc, svgs, [s for s, _, _ in figs]))
    written += [out / "report.json", out / "report.md", out / "report.html"]
    tables = [("settings.csv", doc["settings"], SETTING_COLUMNS),
              ("pairwise.csv", doc["pairwise"], PAIR_COLUMNS)]  # fmt: skip
    if doc["factorial"]:
        f = doc["factorial"]
        effects = [f["main_effect_jerk"], f["main_effect_curvature"], f["interaction"],
                   *f["simple_effects"]]  # fmt: skip
        tables.append(("factorial.csv", effects, EFFECT_COLUMNS))
    if doc["conditions"]:
        tables.append(("conditions.csv", doc["conditions"], ["condition", *SETTING_COLUMNS]))
    if doc.get("training_runs") and doc["training_runs"]["runs"]:
        tables.append(("training_runs.csv", doc["training_runs"]["runs"],
                       ["setting", "checkpoint_id", "checkpoint", "training_seed", "successes",
                        "trials", "rate", "wilson_low", "wilson_high"]))  # fmt: skip
    if doc.get("run_level"):
        from mpreg.analysis.run_level import CSV_COLUMNS as RUN_LEVEL_COLUMNS
        from mpreg.analysis.run_level import csv_rows as run_level_rows

        tables.append(("run_level.csv", run_level_rows(doc["run_level"]), RUN_LEVEL_COLUMNS))
    if doc["model"] and doc["model"].get("fitted"):
        tables.append(
            (
                "model.csv",
                doc["model"]["coefficients"],
                ["term", "estimate", "se", "low", "high", "odds_ratio", "p_value"],
            )
        )
    if doc["motion"]:
        tables.append(
            (
                "metrics.csv",
                doc["motion"]["per_setting"],
                ["metric", "setting", "n", "median", "q1", "q3", "iqr", "unit"],
            )
        )
        tables.append(("metrics_association.csv", doc["motion"]["association"],
                       ["metric", "setting", "n_success", "n_failure", "median_success",
                        "median_failure", "u", "p_value", "rank_biserial"]))  # fmt: skip
    if doc.get("mechanism"):
        from mpreg.analysis.mechanism import CSV_COLUMNS, csv_rows

        tables.append(("mechanism.csv", csv_rows(doc["mechanism"]), CSV_COLUMNS))
    if doc["corrections"]["listed"]:
        tables.append(("corrections.csv", doc["corrections"]["listed"],
                       ["id", "trial_id", "action", "new_success", "operator", "reason",
                        "created_at"]))  # fmt: skip
    if doc.get("original_comparison") and doc["original_comparison"]["hypotheses"]:
        tables.append(("original_comparison.csv", _original_rows(doc["original_comparison"]),
                       ORIGINAL_COLUMNS))  # fmt: skip
    if doc["system_comparison"]:
        tables.append(("system_comparison.csv", doc["system_comparison"]["settings"],
                       SETTING_COLUMNS))  # fmt: skip
    for name, rows, cols in tables:
        _write_csv(out / name, rows, cols)
        written.append(out / name)
    return written
