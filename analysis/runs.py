"""Success per training run (checkpoint) and whether a setting's runs differ.

The paper asks for independent training runs because a setting's success depends on the run
as well as on the setting; pooled Wilson intervals ignore that. This module reports each
checkpoint's counts and, per setting with two or more runs, a test of equal success across
its runs: Fisher's exact test for two runs (scipy ``fisher_exact``), Pearson's chi-square test
of homogeneity otherwise (scipy ``chi2_contingency``, no continuity correction).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.analysis.intervals import wilson

FISHER = "Fisher's exact test, two-sided (scipy.stats.fisher_exact), runs x (success, failure)"
CHI2 = (
    "Pearson chi-square test of homogeneity (scipy.stats.chi2_contingency, no continuity "
    "correction), runs x (success, failure)"
)


def training_runs(
    cells: Sequence[Mapping[str, Any]],
    checkpoints: Mapping[int, Mapping[str, Any]],
    settings_order: Sequence[str],
    confidence: float = 0.95,
) -> dict[str, Any]:
    """Per-checkpoint counts with Wilson intervals, and a between-run test per setting.

    ``cells`` are the ledger's setting x condition x checkpoint cells (corrections applied);
    ``checkpoints`` maps checkpoint id to its ledger row (sha256, training_seed).
    """
    acc: dict[tuple[str, int], list[int]] = {}
    for c in cells:
        key = (str(c["setting"]), int(c.get("checkpoint_id") or 0))
        a = acc.setdefault(key, [0, 0])
        a[0] += int(c["successes"])
        a[1] += int(c["trials"])
    order = {s: i for i, s in enumerate(settings_order)}
    runs = []
    for (setting, cid), (k, n) in sorted(acc.items(), key=lambda x: (order.get(x[0][0], 99), x[0])):
        if n == 0:
            continue
        ck = checkpoints.get(cid, {})
        low, high = wilson(k, n, confidence)
        runs.append({
            "setting": setting,
            "checkpoint_id": cid,
            "checkpoint": str(ck.get("sha256") or "")[:12],
            "training_seed": ck.get("training_seed"),
            "successes": k,
            "trials": n,
            "rate": k / n,
            "wilson_low": low,
            "wilson_high": high,
        })  # fmt: skip
    tests = []
    for setting in dict.fromkeys(r["setting"] for r in runs):
        rows = [r for r in runs if r["setting"] == setting]
        if len(rows) < 2:
            continue
        table = [[r["successes"], r["trials"] - r["successes"]] for r in rows]
        p, method = _homogeneity_p(table)
        rates = [r["rate"] for r in rows]
        tests.append({
            "setting": setting,
            "runs": len(rows),
            "min_rate": min(rates),
            "max_rate": max(rates),
            "p_value": p,
            "test": method,
        })  # fmt: skip
    return {"runs": runs, "between_runs": tests}


def _homogeneity_p(table: list[list[int]]) -> tuple[float | None, str]:
    """p-value of equal success across runs; None when every run has the same single outcome."""
    from scipy.stats import chi2_contingency, fisher_exact

    col_s = sum(r[0] for r in table)
    col_f = sum(r[1] for r in table)
    if len(table) == 2:
        return float(fisher_exact(table, alternative="two-sided").pvalue), FISHER
    if col_s == 0 or col_f == 0:
        return None, CHI2 + " (undefined: every trial had the same outcome)"
    return float(chi2_contingency(table, correction=False).pvalue), CHI2
