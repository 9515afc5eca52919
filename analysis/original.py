"""The original study beside the replication: the report's between-studies comparison.

When the locked protocol names the study it replicates (``identity.replicates``) and the
original's counts (``analysis.original_counts``, under ``mpreg.data``), the report puts, per
preregistered hypothesis (treatment minus control), the original's estimate from its counts
beside the replication's, each with the hypothesis's declared interval (Newcombe's hybrid
score interval in the shipped protocols) at its declared confidence, and tests the difference
between the two studies' estimates as the verdict does (``verdict.between_studies``: a
MOVER-Wilson interval of d_rep - d_orig at ``1 - analysis.consistency_alpha``, p by inverting
it; the reading by ``replication.classify``, the one rule). Per setting it gives both studies'
rates with Wilson intervals at the report's confidence. The numbers are the verdict's, computed from
the report's analysed trials (the same scope), so the two agree.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.analysis.intervals import wilson

NOTE = (
    "Original: the replicated study's published counts; replication: this ledger's analysed "
    "trials (corrections applied). Per hypothesis both estimates carry the hypothesis's "
    "declared interval; the between-studies test asks whether the two estimates differ, and "
    "not rejecting it does not show the studies agree."
)


def _rate(k: int | None, n: int | None, confidence: float) -> dict[str, Any] | None:
    if not n:
        return None
    low, high = wilson(int(k or 0), int(n), confidence)
    return {"successes": int(k or 0), "trials": int(n), "rate": int(k or 0) / int(n),
            "wilson_low": low, "wilson_high": high}  # fmt: skip


def _arms(est: Mapping[str, Any], kt: int, nt: int, kc: int, nc: int) -> dict[str, Any]:
    return {
        "estimate": est["estimate"], "low": est["low"], "high": est["high"],
        "bound": est["bound"], "bound_side": est["bound_side"], "p_value": est["p_value"],
        "treatment_successes": kt, "treatment_trials": nt,
        "control_successes": kc, "control_trials": nc,
    }  # fmt: skip


def comparison(
    protocol: Any,
    settings: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    original: Mapping[str, tuple[int, int]] | None = None,
) -> dict[str, Any] | None:
    """The between-studies block of the report, or None when the protocol names no original.

    ``settings``: the report's per-setting rows (``setting``, ``successes``, ``trials``);
    ``original``: setting -> (successes, trials), default the protocol's original counts.
    """
    from mpreg.analysis.verdict import (
        BETWEEN_STUDIES,
        INTERVAL_LABELS,
        between_studies,
        estimate,
        original_counts,
    )
    from mpreg.ledger.vocabulary import setting_label

    if not protocol.identity.replicates.strip():
        return None
    orig = dict(original_counts(protocol) if original is None else original)
    rep = {str(r["setting"]): (int(r["successes"]), int(r["trials"])) for r in settings}
    alpha = protocol.analysis.consistency_alpha
    hyps = []
    for role, h in [("primary", protocol.primary)] + [("secondary", h) for h in protocol.secondary]:
        row: dict[str, Any] = {
            "name": h.name, "role": role, "statement": h.statement,
            "treatment": h.treatment, "control": h.control, "alternative": h.alternative,
            "confidence": h.confidence, "interval_method": INTERVAL_LABELS[h.interval],
            "original": None, "replication": None, "between_studies": None,
            "original_in_interval": None, "consistent": None,
        }  # fmt: skip
        o = r = None
        if h.treatment in orig and h.control in orig:
            (kt, nt), (kc, nc) = orig[h.treatment], orig[h.control]
            o = (kt, nt, kc, nc)
            row["original"] = _arms(estimate(kt, nt, kc, nc, h), *o)
        if rep.get(h.treatment, (0, 0))[1] and rep.get(h.control, (0, 0))[1]:
            (kt, nt), (kc, nc) = rep[h.treatment], rep[h.control]
            r = (kt, nt, kc, nc)
            row["replication"] = _arms(estimate(kt, nt, kc, nc, h), *r)
        if o is not None and r is not None:
            b = between_studies(r, o, alpha)
            row["between_studies"] = b
            rr = row["replication"]
            row["original_in_interval"] = bool(
                rr["low"] <= row["original"]["estimate"] <= rr["high"]
            )
            from mpreg.analysis.replication import classify

            rejects = bool(not (b["low"] <= 0 <= b["high"]))
            row["reading"] = classify(row["original_in_interval"], rejects)
            row["consistent"] = row["reading"] == "consistent"
        hyps.append(row)
    names = list(protocol.setting_names)
    names += [s for s in list(orig) + list(rep) if s not in names]
    rates = []
    for s in names:
        if s not in orig and s not in rep:
            continue
        ok, on = orig.get(s, (None, None))
        rk, rn = rep.get(s, (None, None))
        rates.append(
            {"setting": s, "label": setting_label(s), "original": _rate(ok, on, confidence),
             "replication": _rate(rk, rn, confidence)}
        )  # fmt: skip
    return {
        "replicates": protocol.identity.replicates,
        "original_counts": protocol.analysis.original_counts,
        "confidence": confidence,
        "consistency_alpha": alpha,
        "between_studies_method": BETWEEN_STUDIES,
        "hypotheses": hyps,
        "settings": rates,
        "note": NOTE,
    }
