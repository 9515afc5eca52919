"""The 2 x 2 component decomposition over full, jerk_only, curvature_only and neither.

With rates p_FULL (both priors), p_J (jerk only), p_C (curvature only), p_N (neither):

- simple effects: jerk without curvature p_J - p_N, jerk with curvature p_FULL - p_C,
  curvature without jerk p_C - p_N, curvature with jerk p_FULL - p_J;
- main effect of each prior: the average of its two simple effects,
  jerk (p_FULL - p_C + p_J - p_N) / 2, curvature (p_FULL - p_J + p_C - p_N) / 2;
- interaction (difference in differences): p_FULL - p_J - p_C + p_N, which equals the jerk
  effect with curvature minus without, and the curvature effect with jerk minus without.

All in percentage points. Point estimates are computed in exact rational arithmetic, so the
paper's counts give exactly +3.125, +1.875 and -3.75. Each contrast sum(c_i p_i) of independent
proportions gets a MOVER-Wilson interval (Zou & Donner 2008; Newcombe 1998b method 10 is the
special case of one difference): with Wilson limits (l_i, u_i) of each p_i,

    low  = est - sqrt(sum_i (c_i p_i - min(c_i l_i, c_i u_i))^2)
    high = est + sqrt(sum_i (max(c_i l_i, c_i u_i) - c_i p_i)^2)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import Any

from mpreg.analysis.intervals import wilson
from mpreg.ledger.vocabulary import FACTORIAL

MOVER_METHOD = (
    "MOVER-Wilson interval for a linear contrast of independent proportions "
    "(Zou & Donner 2008; equals Newcombe 1998 method 10 for a single difference)"
)

# name -> (description, coefficients over FULL, J, C, N)
CONTRASTS: dict[str, tuple[str, dict[str, Fraction]]] = {
    "jerk_without_curvature": (
        "minimum jerk, speed-curvature off (jerk_only - neither)",
        {"jerk_only": Fraction(1), "neither": Fraction(-1)},
    ),
    "jerk_with_curvature": (
        "minimum jerk, speed-curvature on (full - curvature_only)",
        {"full": Fraction(1), "curvature_only": Fraction(-1)},
    ),
    "curvature_without_jerk": (
        "speed-curvature, minimum jerk off (curvature_only - neither)",
        {"curvature_only": Fraction(1), "neither": Fraction(-1)},
    ),
    "curvature_with_jerk": (
        "speed-curvature, minimum jerk on (full - jerk_only)",
        {"full": Fraction(1), "jerk_only": Fraction(-1)},
    ),
    "main_effect_jerk": (
        "minimum jerk, averaged over speed-curvature off and on",
        {k: Fraction(1, 2) * (1 if FACTORIAL[k][0] else -1) for k in FACTORIAL},
    ),
    "main_effect_curvature": (
        "speed-curvature, averaged over minimum jerk off and on",
        {k: Fraction(1, 2) * (1 if FACTORIAL[k][1] else -1) for k in FACTORIAL},
    ),
    "interaction": (
        "difference in differences: full - jerk_only - curvature_only + neither",
        {k: Fraction(1 if FACTORIAL[k][0] == FACTORIAL[k][1] else -1) for k in FACTORIAL},
    ),
}
SIMPLE = (
    "jerk_without_curvature",
    "jerk_with_curvature",
    "curvature_without_jerk",
    "curvature_with_jerk",
)


def contrast(
    coef: Mapping[str, Fraction],
    counts: Mapping[str, tuple[int, int]],
    confidence: float = 0.95,
) -> dict[str, Any]:
    """Estimate and MOVER-Wilson interval of sum(c_i p_i), in percentage points."""
    est = sum((c * Fraction(counts[s][0], counts[s][1]) for s, c in coef.items()), Fraction(0))
    lo_sq = hi_sq = 0.0
    for s, c in coef.items():
        k, n = counts[s]
        p = k / n
        lo, hi = wilson(k, n, confidence)
        a, b = sorted((float(c) * lo, float(c) * hi))
        lo_sq += (float(c) * p - a) ** 2
        hi_sq += (b - float(c) * p) ** 2
    e = float(est)
    return {
        "estimate": float(est * 100),
        "low": 100.0 * (e - math.sqrt(lo_sq)),
        "high": 100.0 * (e + math.sqrt(hi_sq)),
        "method": MOVER_METHOD,
        "units": "percentage points",
    }


def factorial(rows: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> dict[str, Any] | None:
    """The decomposition when all four component settings are present, else None."""
    counts = {r["setting"]: (int(r["successes"]), int(r["trials"])) for r in rows}
    if not all(s in counts for s in FACTORIAL):
        return None
    out: dict[str, Any] = {}
    for name in ("main_effect_jerk", "main_effect_curvature", "interaction"):
        desc, coef = CONTRASTS[name]
        out[name] = {"name": name, "description": desc, **contrast(coef, counts, confidence)}
    out["simple_effects"] = [
        {"name": n, "description": CONTRASTS[n][0], **contrast(CONTRASTS[n][1], counts, confidence)}
        for n in SIMPLE
    ]
    out["settings"] = {
        s: {"jerk": FACTORIAL[s][0], "curvature": FACTORIAL[s][1]} for s in FACTORIAL
    }
    out["note"] = (
        "Descriptive decomposition of aggregate proportions (as in the paper): not an "
        "inferential factorial estimate, and a negative interaction is not proof of antagonism."
    )
    return out
