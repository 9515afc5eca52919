"""The preregistered verdict: primary and secondary analyses on the ledger, against the original.

For each hypothesis (treatment minus control success rate, corrections applied):

* **estimate** with the two-sided interval at the hypothesis's ``confidence`` (method as
  declared, default Newcombe hybrid score), and for a one-sided hypothesis the one-sided
  ``1 - alpha`` bound (the matching bound of the two-sided ``1 - 2 alpha`` interval);
* **p-value** of the declared test with the declared sidedness (score test by default,
  statsmodels ``test_proportions_2indep``; ``fisher`` uses scipy's exact test); secondary
  hypotheses also get a Holm-adjusted p-value over the secondary family when declared;
* **original**: the same estimate, interval and p-value from the original study's counts
  (``data/paper/fig2_counts.csv`` unless the protocol names another file);
* **consistency**: (a) whether the original estimate lies inside the replication's two-sided
  interval; (b) a z-test of the difference between the two studies' estimates,
  ``(d_rep - d_orig) / sqrt(sum of the four arms' p(1-p)/n)`` (Wald variances, two-sided),
  with its interval at ``1 - consistency_alpha``; the studies are called *consistent* when
  that test does not reject at ``analysis.consistency_alpha``; (c) whether the replication is
  significant in the original's direction.

The verdict refuses while ``conformance.check`` finds violations, unless
``allow_deviations``; the deviations (violations and warnings) always travel with it.
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from collections.abc import Mapping
from typing import Any

from mpreg.analysis.replication import RULE
from mpreg.ledger.errors import MpregError

TEST_LABELS = {
    "score": "score test (statsmodels test_proportions_2indep, method='score')",
    "wald": "Wald test (statsmodels test_proportions_2indep, method='wald')",
    "agresti-caffo": "Agresti-Caffo test (statsmodels test_proportions_2indep)",
    "fisher": "Fisher exact test (scipy.stats.fisher_exact)",
}
INTERVAL_LABELS = {
    "newcombe": "Newcombe hybrid score interval (statsmodels, method='newcomb')",
    "score": "Miettinen-Nurminen score interval (statsmodels, method='score')",
    "wald": "Wald interval (statsmodels, method='wald')",
    "agresti-caffo": "Agresti-Caffo interval (statsmodels, method='agresti-caffo')",
}
BETWEEN_STUDIES = (
    "MOVER interval for d_replication - d_original from the four arms' Wilson intervals "
    "(Zou & Donner 2008), two-sided, p by inverting it"
)


class VerdictRefused(MpregError):
    """The ledger has protocol violations and ``allow_deviations`` was not given."""

    def __init__(self, message: str, deviations: list[Any]) -> None:
        super().__init__(message)
        self.deviations = deviations


def read_counts(path: Any) -> dict[str, tuple[int, int]]:
    """setting -> (successes, trials) of a counts CSV's pooled rows (rows with a condition are
    left out), read and validated by the one counts-file reader, ``analysis.counts``."""
    from mpreg.analysis.counts import read_counts_csv, validate_rows

    pooled = [r for r in read_counts_csv(path) if not r.get("condition")]
    return {
        r["setting"]: (r["successes"], r["trials"]) for r in validate_rows(pooled, what=str(path))
    }


def original_counts(protocol: Any) -> dict[str, tuple[int, int]]:
    """The original study's counts named by the protocol (under mpreg.data)."""
    from mpreg.data import data_path

    path = data_path(*protocol.analysis.original_counts.split("/"))
    if not path.exists():
        raise MpregError(f"original counts not found: {path}")
    return read_counts(path)


def test_p(k1: int, n1: int, k2: int, n2: int, test: str, alternative: str) -> float:
    """p-value of H0: p1 == p2 against ``alternative`` (larger: p1 > p2)."""
    if test == "fisher":
        from scipy.stats import fisher_exact

        alt = {"larger": "greater", "smaller": "less", "two-sided": "two-sided"}[alternative]
        return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]], alternative=alt)[1])
    from statsmodels.stats.proportion import test_proportions_2indep

    pooled = (k1 + k2) / (n1 + n2)
    if pooled in (0.0, 1.0):
        return 1.0  # both arms all-failure or all-success: the statistic is 0/0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = test_proportions_2indep(
            k1, n1, k2, n2, method=test, compare="diff", alternative=alternative
        )
    p = float(res.pvalue)
    return 1.0 if math.isnan(p) else min(1.0, max(0.0, p))


def difference_interval(
    k1: int, n1: int, k2: int, n2: int, method: str, confidence: float
) -> tuple[float, float, float]:
    """(difference, low, high) of k1/n1 - k2/n2 with a two-sided interval."""
    if method == "newcombe":
        from mpreg.analysis.intervals import newcombe_difference

        return newcombe_difference(k1, n1, k2, n2, confidence)
    from statsmodels.stats.proportion import confint_proportions_2indep

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        low, high = confint_proportions_2indep(
            k1, n1, k2, n2, method=method, compare="diff", alpha=1 - confidence
        )
    diff = (k1 * n2 - k2 * n1) / (n1 * n2)
    return diff, max(-1.0, min(diff, float(low))), min(1.0, max(diff, float(high)))


def estimate(k1: int, n1: int, k2: int, n2: int, hyp: Any) -> dict[str, Any]:
    """Estimate, two-sided interval, one-sided bound and p-value for one hypothesis."""
    diff, low, high = difference_interval(k1, n1, k2, n2, hyp.interval, hyp.confidence)
    out: dict[str, Any] = {
        "estimate": diff,
        "low": low,
        "high": high,
        "bound": None,
        "bound_side": None,
        "p_value": test_p(k1, n1, k2, n2, hyp.test, hyp.alternative),
    }
    if hyp.one_sided:
        _, lo2, hi2 = difference_interval(k1, n1, k2, n2, hyp.interval, 1 - 2 * hyp.alpha)
        out["bound"] = lo2 if hyp.alternative == "larger" else hi2
        out["bound_side"] = "lower" if hyp.alternative == "larger" else "upper"
    return out


def between_studies(
    rep: tuple[int, int, int, int], orig: tuple[int, int, int, int], alpha: float
) -> dict[str, Any]:
    """d_rep - d_orig with its MOVER-Wilson interval at 1 - alpha and p (``BETWEEN_STUDIES``;
    was a Wald z-test, whose variances vanish at 0/n and n/n)."""
    from mpreg.analysis.replication import between_trials

    out = between_trials(rep, orig, 1 - alpha)
    out["method"] = BETWEEN_STUDIES
    return out


def analysed_trials(ledger: Any, protocol_id: int | None = None) -> tuple[list[dict], Any]:
    """The protocol's analysed trials (corrections applied) and their `Scope` (what was left
    out and why): the one definition in `mpreg.analysis.scope`, shared with the report."""
    from mpreg.analysis.scope import ANALYSED, scope_of_trials, trial_scope

    scope = trial_scope(ledger, protocol_id)
    keep = {i for i, s in scope_of_trials(ledger, scope).items() if s == ANALYSED}
    return [t for t in ledger.trials() if int(t["id"]) in keep], scope


def counts_from_trials(
    trials: list[Mapping[str, Any]], settings: tuple[str, ...], conditions: tuple[str, ...]
) -> tuple[dict[str, dict[str, int]], dict[tuple[str, str], dict[str, int]]]:
    """Per-setting and per-cell successes/trials/excluded (corrections applied)."""
    per: dict[str, dict[str, int]] = {s: defaultdict(int) for s in settings}
    cell: dict[tuple[str, str], dict[str, int]] = {
        (s, c): defaultdict(int) for s in settings for c in conditions
    }
    for t in trials:
        for d in (per.get(t["setting"]), cell.get((t["setting"], t["condition"]))):
            if d is None:
                continue
            if t["excluded"]:
                d["excluded"] += 1
                continue
            d["trials"] += 1
            d["successes"] += int(bool(t["effective_success"]))
    return per, cell


def verdict(
    ledger: Any, protocol_id: int | None = None, allow_deviations: bool = False
) -> dict[str, Any]:
    """Run the preregistered analyses (see the module doc); raises VerdictRefused."""
    from mpreg.analysis.conformance import check, summary
    from mpreg.ledger.protocol import locked_protocol

    devs = check(ledger, protocol_id)
    counts = summary(devs)
    if counts["violations"] and not allow_deviations:
        raise VerdictRefused(
            f"{counts['violations']} protocol violation(s): the preregistered analysis does not "
            "apply as it stands (see `mpreg replicate check`; --allow-deviations to run it anyway)",
            devs,
        )
    lp = locked_protocol(ledger, protocol_id)
    p = lp.protocol
    original = original_counts(p)
    trials, scope = analysed_trials(ledger, lp.id)
    per, cell = counts_from_trials(trials, p.setting_names, p.condition_names)
    settings_rows = _settings_rows(p, per, original)
    roles = [("primary", p.primary)] + [("secondary", h) for h in p.secondary]
    hyps = [_hypothesis(role, h, per, original, p.analysis.consistency_alpha) for role, h in roles]
    _adjust(hyps, p.analysis.secondary_adjustment)
    runs_block, replication = _run_level(trials, p, settings_rows, original)
    by_name = {h["name"]: h for h in (replication or {}).get("hypotheses", [])}
    for r in hyps:
        r["significant"] = None if r["p_adjusted"] is None else bool(r["p_adjusted"] < r["alpha"])
        rd = by_name.get(r["name"]) or {}
        r["readings"] = {u: (rd.get(u) or {}).get("reading") for u in ("trial", "run")}
        r["unit"] = p.analysis.unit
        r["conclusion"] = _conclusion(r)

    return {
        "protocol": {
            "id": lp.id,
            "title": p.title,
            "version": p.version,
            "sha256": lp.sha256,
            "locked_at": lp.locked_at,
        },  # fmt: skip
        "violations": counts["violations"],
        "warnings": counts["warnings"],
        "allowed_deviations": bool(counts["violations"]) and allow_deviations,
        "deviations": [d.to_dict() for d in devs],
        "scope": scope.to_dict(),
        "settings": settings_rows,
        "conditions": _condition_rows(p, cell),
        "hypotheses": hyps,
        "unit": p.analysis.unit,
        "run_level": runs_block,
        "replication": replication,
        "notes": [*scope.describe(), *VERDICT_NOTES],
    }


VERDICT_NOTES = (
    "Differences are treatment minus control success rates (proportions).",
    "Intervals are two-sided at each hypothesis's confidence; `bound` is the one-sided "
    "1 - alpha bound of a one-sided hypothesis.",
    f"Reading against the original, one rule: {RULE}. The between-studies interval is "
    "built from each study's own intervals, so it does not collapse at 0/n or n/n (trial "
    "level: MOVER, Zou & Donner 2008, from the four arms' Wilson intervals; run level: the "
    "Welch SE on run rates and the original's Newcombe half-widths, t on the "
    "Welch-Satterthwaite df); both readings (trial, training run) are given, the "
    "protocol's declared unit (analysis.unit, default trial) first.",
    "A non-significant difference is not evidence of no effect; a tie is not equivalence.",
)


def _settings_rows(
    p: Any, per: Mapping[str, Mapping[str, int]], original: Mapping[str, tuple[int, int]]
) -> list[dict[str, Any]]:
    """Per declared setting: analysed successes, trials, exclusions, rate with its Wilson
    interval, and the original's counts."""
    from mpreg.analysis.intervals import wilson

    rows = []
    for s in p.setting_names:
        k, n = per[s]["successes"], per[s]["trials"]
        lo, hi = wilson(k, n) if n else (None, None)
        ok, on = original.get(s, (None, None))
        rows.append(
            {
                "setting": s, "successes": k, "trials": n, "excluded": per[s]["excluded"],
                "rate": k / n if n else None, "wilson_low": lo, "wilson_high": hi,
                "original_successes": ok, "original_trials": on,
                "original_rate": ok / on if on else None,
            }
        )  # fmt: skip
    return rows


def _condition_rows(
    p: Any, cell: Mapping[tuple[str, str], Mapping[str, int]]
) -> list[dict[str, Any]]:
    """Per declared setting x condition: analysed successes, trials and rate."""
    rows = []
    for s in p.setting_names:
        for c in p.condition_names:
            d = cell[(s, c)]
            k, n = d["successes"], d["trials"]
            rows.append(
                {"setting": s, "condition": c, "successes": k, "trials": n,
                 "rate": k / n if n else None}
            )  # fmt: skip
    return rows


def _hypothesis(
    role: str, h: Any, per: Mapping[str, Mapping[str, int]],
    original: Mapping[str, tuple[int, int]], consistency_alpha: float,
) -> dict[str, Any]:  # fmt: skip
    """One preregistered hypothesis at the trial level: its estimate, interval and p, the
    original's estimate and the reading against it (``consistency``)."""
    kt, nt = per[h.treatment]["successes"], per[h.treatment]["trials"]
    kc, nc = per[h.control]["successes"], per[h.control]["trials"]
    row: dict[str, Any] = {
        "name": h.name, "role": role, "statement": h.statement,
        "treatment": h.treatment, "control": h.control, "alternative": h.alternative,
        "alpha": h.alpha, "confidence": h.confidence,
        "test": TEST_LABELS[h.test], "interval_method": INTERVAL_LABELS[h.interval],
        "treatment_successes": kt, "treatment_trials": nt,
        "control_successes": kc, "control_trials": nc,
    }  # fmt: skip
    if nt and nc:
        row.update(estimate(kt, nt, kc, nc, h))
    else:
        row.update(
            {"estimate": None, "low": None, "high": None, "bound": None, "bound_side": None,
             "p_value": None}
        )  # fmt: skip
    row["p_adjusted"] = row["p_value"]
    row["adjustment"] = None
    o = None
    if h.treatment in original and h.control in original:
        (okt, ont), (okc, onc) = original[h.treatment], original[h.control]
        o = estimate(okt, ont, okc, onc, h)
        o.update(
            {"treatment_successes": okt, "treatment_trials": ont,
             "control_successes": okc, "control_trials": onc}
        )  # fmt: skip
    row["original"] = o
    row["consistency"] = None
    if o is not None and row["estimate"] is not None:
        from mpreg.analysis.replication import classify

        b = between_studies(
            (kt, nt, kc, nc),
            (o["treatment_successes"], o["treatment_trials"], o["control_successes"],
             o["control_trials"]),
            consistency_alpha,
        )  # fmt: skip
        inside = bool(row["low"] <= o["estimate"] <= row["high"])
        rejects = bool(not (b["low"] <= 0 <= b["high"]))
        label = classify(inside, rejects)
        row["consistency"] = {
            "original_in_interval": inside,
            "between_studies": b,
            "rejects": rejects,
            "reading": label,
            "consistent": label == "consistent",
        }
    return row


def _adjust(hyps: list[dict[str, Any]], adjustment: str) -> None:
    """Holm's adjustment over the secondary family, when the protocol declares it."""
    from mpreg.analysis.pairwise import holm

    sec = [r for r in hyps if r["role"] == "secondary" and r["p_value"] is not None]
    if sec and adjustment == "holm":
        for r, adj in zip(sec, holm([r["p_value"] for r in sec]), strict=True):
            r["p_adjusted"] = adj
            r["adjustment"] = "Holm over the secondary family"


def _run_level(
    trials: list[Mapping[str, Any]],
    p: Any,
    settings_rows: list[dict[str, Any]],
    original: Mapping[str, tuple[int, int]],
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """The run-level block (per-run rates, exact permutation, CR2, GLMM) and both readings
    against the original, from the analysed trials (the report's, so the two agree)."""
    from mpreg.analysis.replication import reading
    from mpreg.analysis.run_level import run_level

    cells: dict[tuple[str, str, int], dict[str, Any]] = {}
    for t in trials:
        if t["excluded"] or t.get("checkpoint_id") is None:
            continue
        key = (t["setting"], t["condition"], int(t["checkpoint_id"]))
        c = cells.setdefault(
            key,
            {
                "setting": key[0],
                "condition": key[1],
                "checkpoint_id": key[2],
                "successes": 0,
                "trials": 0,
            },
        )
        c["trials"] += 1
        c["successes"] += int(bool(t["effective_success"]))
    runs: dict[int, dict[str, Any]] = {}
    for c in cells.values():
        r = runs.setdefault(
            c["checkpoint_id"],
            {
                "setting": c["setting"],
                "successes": 0,
                "trials": 0,
                "checkpoint_id": c["checkpoint_id"],
            },
        )
        r["successes"] += c["successes"]
        r["trials"] += c["trials"]
    run_rows = [dict(r, rate=r["successes"] / r["trials"]) for _, r in sorted(runs.items())]
    pairs = [
        {
            "name": h.name,
            "role": role,
            "treatment": h.treatment,
            "control": h.control,
            "alternative": h.alternative,
            "alpha": h.alpha,
        }
        for role, h in [("primary", p.primary)] + [("secondary", x) for x in p.secondary]
    ]
    block = run_level(
        run_rows,
        pairs,
        "the locked protocol's hypotheses",
        0.95,
        cells=list(cells.values()),
        settings=list(p.setting_names),
        conditions=list(p.condition_names),
        unit=p.analysis.unit,
        primary_test=p.analysis.primary_test,
    )
    if block is None:
        return None, None
    from mpreg.analysis.icc import training_run_icc

    pooled = (training_run_icc(run_rows, 0.95) or {}).get("pooled") or {}
    deff = None
    if pooled.get("icc") is not None and pooled.get("runs"):
        deff = 1 + (pooled["trials"] / pooled["runs"] - 1) * max(0.0, pooled["icc"])
    rows = [r for r in settings_rows if r["trials"]]
    return block, reading(p, rows, original, block, deff)


def _conclusion(r: Mapping[str, Any]) -> str:
    if r["estimate"] is None:
        return "no trials in one of the arms"
    sig = r["significant"]
    side = {"larger": "treatment > control", "smaller": "treatment < control"}.get(
        r["alternative"], "treatment != control"
    )
    unit = r.get("unit") or "trial"
    parts = [
        f"trial level: {'supports' if sig else 'no evidence for'} {side} at alpha {r['alpha']:g}"
    ]
    c = r.get("consistency")
    readings = r.get("readings") or {}
    if c is not None:
        o = r["original"]["estimate"]
        same = (r["estimate"] > 0) == (o > 0) if o != 0 else None
        if sig and same:
            parts.append("significant in the original's direction")
        order = ["run", "trial"] if unit == "run" else ["trial", "run"]
        for u in order:
            label = readings.get(u)
            if label:
                tag = " (declared unit)" if u == unit else ""
                parts.append(f"{u}-level reading{tag}: {label} with the original")
        parts.append(
            "original estimate inside the (trial-level) replication interval"
            if c["original_in_interval"]
            else "original estimate outside the (trial-level) replication interval"
        )
    return "; ".join(parts)
