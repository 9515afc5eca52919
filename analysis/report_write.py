"""The report written to a folder: report.json, report.md, report.html, the CSV tables and
the figure files (``build_figures``: every figure the document supports).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mpreg.analysis.report_render import html_report, markdown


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


def write(
    doc: Mapping[str, Any],
    out_dir: str | Path,
    figures: bool = True,
    figure_formats: Sequence[str] = ("png", "pdf", "svg"),
) -> list[Path]:
    """Write report.md, report.html, report.json, the CSV tables and (unless ``figures`` is
    False: the golden tests' fast path) the figures, which the pages then leave out. Figure
    files are written in ``figure_formats`` (png, pdf, svg); report.html inlines the SVG in
    any case and report.md links the PNGs where written, else the SVG files (then written
    too, so that its links resolve)."""
    from mpreg.analysis import figures as F

    formats = tuple(f for f in ("png", "pdf", "svg") if f in figure_formats)
    link = "png" if "png" in formats else "svg"
    if link == "svg" and "svg" not in formats:
        formats += ("svg",)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    figs = build_figures(doc) if figures else []
    svgs = []
    for stem, caption, fig in figs:
        paths, svg = F.save_with_svg(fig, out, stem, formats)
        written += paths
        svgs.append((caption, svg))
    # no F.close: no pyplot holds these figures, so they go with this list (clearing each
    # one first cost about 0.1 s of the v3 report)
    stems = [s for s, _, _ in figs]
    del figs
    (out / "report.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    (out / "report.md").write_text(markdown(doc, [f"{s}.{link}" for s in stems]))
    (out / "report.html").write_text(html_report(doc, svgs, stems))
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
