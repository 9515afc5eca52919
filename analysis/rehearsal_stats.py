"""The rehearsal's statistics: the sim runner against the real path on the simulator.

``runner.rehearsal_compare.Comparison`` pairs the two paths' records trial by trial; what it
reports about them is computed here, so the runner holds no statistics of its own:

- :func:`success_difference`: rehearsal minus sim success rate with Newcombe's hybrid score
  interval (``analysis.intervals.newcombe_difference``) and whether it covers 0.
- :func:`metric_comparison`: one executed-motion metric on both paths: sample sizes,
  quartiles, whether the interquartile ranges overlap, and the two-sample Kolmogorov-Smirnov
  p (``scipy.stats.ks_2samp``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def success_difference(rehearsal_successes: int, sim_successes: int, n: int) -> dict[str, Any]:
    """Rehearsal minus sim success rate over ``n`` paired trials, with Newcombe 95 % bounds."""
    from mpreg.analysis.intervals import newcombe_difference

    diff, lo, hi = newcombe_difference(rehearsal_successes, n, sim_successes, n)
    return {"rehearsal_minus_sim": diff, "newcombe_95": [lo, hi],
            "covers_0": bool(lo <= 0.0 <= hi)}  # fmt: skip


def ks_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided two-sample Kolmogorov-Smirnov p of ``a`` against ``b`` (scipy)."""
    from scipy.stats import ks_2samp

    return float(ks_2samp(a, b).pvalue)


def metric_comparison(sim: Sequence[float | None], rehearsal: Sequence[float | None]) -> dict:
    """One metric on both paths (None values left out): counts, and with at least two values
    a side, quartiles, interquartile-range overlap and the KS p."""
    a = np.array([v for v in sim if v is not None], dtype=float)
    b = np.array([v for v in rehearsal if v is not None], dtype=float)
    if len(a) < 2 or len(b) < 2:
        return {"n_sim": len(a), "n_rehearsal": len(b)}
    qa, qb = np.percentile(a, [25, 50, 75]), np.percentile(b, [25, 50, 75])
    return {
        "n_sim": len(a), "n_rehearsal": len(b),
        "sim_quartiles": [float(v) for v in qa],
        "rehearsal_quartiles": [float(v) for v in qb],
        "iqr_overlap": bool(qa[0] <= qb[2] and qb[0] <= qa[2]),
        "ks_p": ks_p(a, b),
    }  # fmt: skip
