"""Every pairwise difference of success rates: Newcombe interval, score-test p, Holm adjustment.

Public API (stable; used by the replication verdict):

- ``pairwise(rows, confidence=0.95) -> list[dict]``: ``rows`` is a sequence of mappings with
  ``setting``, ``successes``, ``trials`` in input order. Returns one dict per unordered pair
  ``(a, b)`` with ``a`` before ``b`` in input order: ``a``, ``b``, ``difference`` (rate a minus
  rate b, a proportion), ``low``, ``high`` (Newcombe hybrid score interval), ``p_value``
  (two-sided score test), ``p_holm`` (Holm 1979 step-down adjustment over all pairs),
  ``test``, ``interval_method``, ``adjustment``.
- ``compare(k1, n1, k2, n2, confidence=0.95) -> dict``: the same for one pair, unadjusted.

These are descriptive comparisons: the paper pre-specified no pairwise test.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.analysis.intervals import (
    NEWCOMBE_METHOD,
    SCORE_TEST,
    check_confidence,
    newcombe_difference,
    score_test_p,
)

HOLM = "Holm (1979) step-down, statsmodels multipletests(method='holm'), over all pairs"


def compare(k1: int, n1: int, k2: int, n2: int, confidence: float = 0.95) -> dict[str, Any]:
    """One pair: difference k1/n1 - k2/n2, its Newcombe interval and the score-test p-value."""
    diff, low, high = newcombe_difference(k1, n1, k2, n2, confidence)
    return {
        "difference": diff,
        "low": low,
        "high": high,
        "p_value": score_test_p(k1, n1, k2, n2),
        "test": SCORE_TEST,
        "interval_method": NEWCOMBE_METHOD,
    }


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-adjusted p-values, in the order given."""
    if not p_values:
        return []
    from statsmodels.stats.multitest import multipletests

    return [float(p) for p in multipletests(list(p_values), method="holm")[1]]


def pairwise(rows: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> list[dict[str, Any]]:
    """All pairs in input order (a before b), with Holm-adjusted p-values."""
    check_confidence(confidence)
    out: list[dict[str, Any]] = []
    for i, a in enumerate(rows):
        for b in rows[i + 1 :]:
            d = compare(
                int(a["successes"]), int(a["trials"]),
                int(b["successes"]), int(b["trials"]), confidence,
            )  # fmt: skip
            out.append({"a": a["setting"], "b": b["setting"], **d})
    for row, p in zip(out, holm([r["p_value"] for r in out]), strict=True):
        row["p_holm"] = p
        row["adjustment"] = HOLM
    return out
