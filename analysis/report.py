"""The report's document model: one JSON-able dict (see docs/report-json.md) built from a
dataset (``build``). Its tables (``report_tables``), prose (``report_text``), Markdown and
HTML renderers (``report_render``) and the writer of its files (``report_write``) are modules
of their own; their public names are importable from here too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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
from mpreg.analysis.report_render import (
    FIGURE_AFTER,
    html_report,
    markdown,
)
from mpreg.analysis.report_tables import (
    between_runs_table,
    condition_table,
    factorial_table,
    icc_table,
    mechanism_fall_table,
    mechanism_mediation_table,
    model_table,
    motion_table,
    num,
    original_rates_table,
    original_table,
    pairwise_table,
    pct,
    pval,
    run_level_table,
    runs_table,
    sections,
    setting_table,
    system_table,
)
from mpreg.analysis.report_text import (
    _text_blocks,
    scope_lines,
    source_line,
    verdict_lines,
)
from mpreg.analysis.report_write import (
    EFFECT_COLUMNS,
    ORIGINAL_COLUMNS,
    PAIR_COLUMNS,
    SETTING_COLUMNS,
    build_figures,
    write,
)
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
    doc = _counts_doc(ds, settings, confidence)
    if ds.kind == "ledger":
        _trial_level(ds, doc, confidence, mediation)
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


def _counts_doc(ds: Dataset, settings: list[dict[str, Any]], confidence: float) -> dict[str, Any]:
    """The document's count-level part (every input has it), the rest of its keys None."""
    doc: dict[str, Any] = {
        "mpreg_report": REPORT_VERSION,
        "source": {"kind": ds.kind, "description": ds.source},
        "confidence": confidence,
        "settings": settings,
        "factorial": factorial(settings, confidence),
        "pairwise": pairwise(settings, confidence),
        "conditions": [_with_interval(r, confidence) for r in ds.conditions],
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

        shown = ds.ledger_display or ds.ledger.shown_url
        doc["source"]["ledger_name"] = _basename(shown)
        doc["source"]["ledger_head"] = ds.ledger.quoted_head()
    if doc["factorial"] is None:
        doc["notes"].append(
            "Factorial decomposition not computed: it needs all four component settings "
            "(full, jerk_only, curvature_only, neither)."
        )
    return doc


def _trial_level(ds: Dataset, doc: dict[str, Any], confidence: float, mediation: bool) -> None:
    """Fill the trial-level blocks of a ledger's document: the logistic model, training runs
    and run-level inference, executed motion and its mechanism, the original's comparison."""
    from mpreg.analysis.model import logistic_model

    doc["model"] = logistic_model(ds.cells, confidence)
    protocol = _scope_protocol(ds)  # read once: run level, mechanism and original use it
    pairs: list[dict[str, Any]] = []
    pairs_from = ""
    if ds.ledger is not None:
        pairs, pairs_from = _preregistered_pairs(protocol)
        _runs(ds, doc, protocol, pairs, pairs_from, confidence)
    if ds.ledger is not None and ds.metric_counts:
        _motion(ds, doc, pairs, pairs_from, confidence, mediation)
    doc["original_comparison"] = _original_comparison(protocol, doc, confidence)
    doc["replication"] = _replication(protocol, doc)


def _runs(
    ds: Dataset, doc: dict[str, Any], protocol: Any, pairs: list[dict[str, Any]],
    pairs_from: str, confidence: float,
) -> None:  # fmt: skip
    """The training runs (per-run success, between-run test, ICC) and run-level inference."""
    from mpreg.analysis.icc import training_run_icc
    from mpreg.analysis.run_level import run_level
    from mpreg.analysis.runs import training_runs

    names = [r["setting"] for r in doc["settings"]]
    ckpts = {int(c["id"]): c for c in ds.ledger.checkpoints()}
    doc["training_runs"] = training_runs(ds.cells, ckpts, names, confidence)
    doc["training_runs"]["icc"] = training_run_icc(doc["training_runs"]["runs"], confidence)
    unit = protocol.analysis.unit if protocol is not None else "trial"
    test = protocol.analysis.primary_test if protocol is not None else ""
    doc["run_level"] = run_level(
        doc["training_runs"]["runs"], pairs, pairs_from, confidence, cells=ds.cells,
        settings=names,
        conditions=list(dict.fromkeys(str(c["condition"]) for c in ds.cells)),
        unit=unit, primary_test=test,
    )  # fmt: skip


def _motion(
    ds: Dataset, doc: dict[str, Any], pairs: list[dict[str, Any]], pairs_from: str,
    confidence: float, mediation: bool,
) -> None:  # fmt: skip
    """The executed-motion summary and mechanism, from one read of the metrics."""
    from mpreg.analysis.motion import load_metrics, motion_summary

    present = [m for m, n in ds.metric_counts.items() if n]
    names = [r["setting"] for r in doc["settings"]]
    conds = [str(c["condition"]) for c in ds.conditions]
    # read once, with the cells, for the motion summary and the mechanism
    if ds.trial_rows is not None and set(present) <= set(ds.trial_rows.metrics):
        loaded = ds.trial_rows.metric_view(names, present, list(dict.fromkeys(conds)))
    else:
        loaded = load_metrics(ds.ledger, ds.scope, names, present,
                              conditions=list(dict.fromkeys(conds)))  # fmt: skip
    doc["motion"] = motion_summary(ds.ledger, ds.scope, names, present, loaded=loaded)
    doc["mechanism"] = _mechanism(
        ds, doc, present, pairs, pairs_from, confidence, mediation, loaded
    )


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
        ds.ledger,
        ds.scope,
        [r["setting"] for r in doc["settings"]],
        [str(c["condition"]) for c in ds.conditions],
        pairs,
        pairs_from,
        metrics,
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


# the tables, prose, renderers and writer live in modules of their own; their names stay
# importable from here (``mpreg.analysis.report`` is the report's one public face)
__all__ = [
    "CAVEATS", "EFFECT_COLUMNS", "FIGURE_AFTER", "ORIGINAL_COLUMNS", "PAIR_COLUMNS",
    "REPORT_VERSION", "SETTING_COLUMNS", "_text_blocks", "between_runs_table", "build",
    "build_figures", "condition_table", "factorial_table", "html_report", "icc_table", "markdown",
    "mechanism_fall_table", "mechanism_mediation_table", "model_table", "motion_table", "num",
    "original_rates_table", "original_table", "pairwise_table", "pct", "pval",
    "run_level_table", "runs_table", "scope_lines", "sections", "setting_table",
    "source_line", "system_table", "verdict_lines", "write",
]  # fmt: skip
