"""The report's run-level and replication tables and text (Markdown/HTML share them).

Both readings are always shown, labelled by their unit: the trial-level one (every trial an
independent draw, the preregistered reading of protocols that declare no unit) and the
run-level one (the training run, the unit that received the setting).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

Table = tuple[list[str], list[list[str]]]


def _p(p: float | None, digits: int = 3) -> str:
    from mpreg.analysis.report_tables import pval

    return pval(p, digits)


def _pp(x: float | None) -> str:
    return "" if x is None else f"{100 * x:+.1f}"


def _ci(e: Mapping[str, Any] | None, scale: float = 100.0, fmt: str = "+.1f") -> str:
    if not e or e.get("low") is None:
        return ""
    return f"{scale * e['low']:{fmt}} to {scale * e['high']:{fmt}}"


def _lor(e: Mapping[str, Any] | None) -> str:
    if not e:
        return ""
    if not e.get("estimated"):
        return f"not estimated: {e.get('reason')}"
    return (
        f"{e['log_odds_ratio']:+.2f} ({e['low']:+.2f} to {e['high']:+.2f}), "
        f"t({e['df']:g}) p {_p(e['p_value'])}"
    )


def run_inference_table(doc: Mapping[str, Any]) -> Table | None:
    """Per hypothesis: exact permutation p (with its floor), CR2 and GLMM log odds ratios."""
    rl = doc.get("run_level")
    if not rl or not rl["comparisons"]:
        return None
    glmm = {c["name"]: c for c in ((rl.get("glmm") or {}).get("comparisons") or [])}
    cols = ["hypothesis (treatment - control)", "runs", "mean run difference (pp)",
            "exact permutation p (floor)", "CR2 logistic: log OR (CI), p",
            "GLMM: log OR (CI), p"]  # fmt: skip
    rows = []
    for r in rl["comparisons"]:
        perm = r.get("permutation") or {}
        perm_txt = (f"{_p(perm['p_value'])} ({_p(perm['p_floor'])})" if perm.get("estimated")
                    else f"not computed: {perm.get('reason')}")  # fmt: skip
        g = glmm.get(r["name"])
        rows.append([
            f"{r['name']} ({r['treatment']} - {r['control']}, {r['alternative']})",
            f"{r['runs_treatment']} vs {r['runs_control']}",
            _pp(perm.get("difference")), perm_txt, _lor(r.get("cr2")),
            _lor(g) if g else ("" if rl.get("glmm") is None else
                               f"not fitted: {rl['glmm'].get('reason')}"),
        ])  # fmt: skip
    return cols, rows


def readings_table(doc: Mapping[str, Any]) -> Table | None:
    """Per hypothesis and unit: replication vs original, between-studies interval, reading."""
    rep = doc.get("replication")
    if not rep or not rep["hypotheses"]:
        return None
    cols = ["hypothesis", "unit", "replication pp (CI)", "original pp",
            f"replication - original pp ({100 * (1 - rep['alpha']):g}% CI), p",
            "original inside replication CI", "reading (one rule)"]  # fmt: skip
    rows = []
    for h in rep["hypotheses"]:
        for unit in ("trial", "run"):
            r = h.get(unit)
            if r is None:
                continue
            b = r.get("between_studies")
            orig = (h.get("trial") or {}).get("original") or {}
            rows.append([
                h["name"], r["unit"],
                f"{_pp(r['replication']['estimate'])} ({_ci(r['replication'])})",
                _pp(orig.get("estimate")),
                "" if b is None else f"{_pp(b['difference'])} ({_ci(b)}), p {_p(b['p_value'])}",
                "yes" if r["original_in_interval"] else "no", r["reading"] or "not read",
            ])  # fmt: skip
    return cols, rows


def primary_table(doc: Mapping[str, Any]) -> Table | None:
    """The primary hypothesis against the original's effect: TOST and replication BF."""
    rep = doc.get("replication")
    prim = next((h for h in (rep or {}).get("hypotheses", []) if h["role"] == "primary"), None)
    if not prim or not prim.get("trial") or "tost" not in prim["trial"]:
        return None
    cols = ["unit", "equivalence bounds (pp)", "TOST p (equivalent)",
            "p (an effect >= the upper bound rejected)", "replication BF_r0"]  # fmt: skip
    rows = []
    for unit in ("trial", "run"):
        r = prim.get(unit)
        if not r or "tost" not in r:
            continue
        t, bf = r["tost"], r.get("bf")
        rows.append([
            r["unit"], f"+-{100 * t['margin']:.1f}", _p(t["p_value"]), _p(t["p_upper"]),
            "" if not bf else f"{bf['bf_r0']:.3g}",
        ])  # fmt: skip
    return cols, rows


def heterogeneity_table(doc: Mapping[str, Any]) -> Table | None:
    """Q / I^2 between the two studies on the log odds ratio, three variance assumptions."""
    rep = doc.get("replication")
    rows = []
    for h in (rep or {}).get("hypotheses", []):
        t = h.get("trial")
        if not t:
            continue
        cells = []
        for key in ("heterogeneity", "heterogeneity_design_effect",
                    "heterogeneity_both_clustered"):  # fmt: skip
            q = t[key]
            cells.append(f"Q {q['q']:.2f}, p {_p(q['p_value'])}, I2 {100 * q['i2']:.0f}%")
        rows.append([h["name"], *cells])
    if not rows:
        return None
    deff = next(h["trial"]["design_effect"] for h in rep["hypotheses"] if h.get("trial"))
    cols = ["hypothesis", "trials independent",
            f"ours x design effect {deff:.2f}", "both studies x design effect"]  # fmt: skip
    return cols, rows


def text_lines(doc: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """Method and reading paragraphs for the run-level and replication sections."""
    out = []
    rl = doc.get("run_level")
    if rl:
        lines = [rl.get("unit_note", "")] if rl.get("unit_note") else []
        m = rl.get("methods") or {}
        lines += [f"Exact permutation test: {m.get('permutation')}.",
                  f"Cluster-robust: {m.get('cr2')}."]  # fmt: skip
        g = rl.get("glmm")
        if g and g.get("fitted"):
            lines.append(
                f"GLMM: {g['method']}; {g['runs']} runs, {g['trials']} trials; between-run "
                f"SD {g['sigma']:.3f} on the logit scale (latent-scale ICC {g['icc_latent']:.3f})."
            )
        elif g:
            lines.append(f"GLMM not fitted: {g.get('reason')}.")
        icc = rl.get("icc_ml") or {}
        anova = (((doc.get("training_runs") or {}).get("icc") or {}).get("pooled")) or {}
        if icc.get("estimated"):
            side = (
                "" if anova.get("icc") is None else f" beside the ANOVA estimate {anova['icc']:.3f}"
            )
            lines.append(
                f"Between-run ICC by maximum likelihood (beta-binomial): {icc['icc']:.3f} "
                f"({100 * icc['confidence']:g}% profile interval {icc['low']:.3f} to "
                f"{icc['high']:.3f}){side}; {icc['method']}."
            )
        lines.append(
            "A p at its floor is the smallest p the number of runs allows; a non-significant "
            "run-level result is no evidence of no effect."
        )
        out.append(("Run-level inference", lines))
    rep = doc.get("replication")
    if rep:
        out.append(("Reading against the original", [
            f"Rule: {rep['rule']}.", rep["bf_note"] + ".", rep["heterogeneity_note"] + ".",
            "Trial-level reading: every trial an independent draw; run-level reading: the "
            "training run is the unit (between-run variation in the standard errors).",
        ]))  # fmt: skip
    return out
