"""The report's prose from its document: the source line, the verdict, what the scope left
out, and the text blocks (methods, model status, corrections, caveats) after the tables.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mpreg.analysis.report_tables import _c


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
