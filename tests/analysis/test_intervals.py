"""Wilson and Newcombe intervals: statsmodels agreement, published worked examples, properties."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from statsmodels.stats.proportion import confint_proportions_2indep, proportion_confint

from mpreg.analysis.factorial import CONTRASTS, contrast, factorial
from mpreg.analysis.intervals import newcombe_difference, score_test_p, wilson
from mpreg.analysis.pairwise import pairwise
from mpreg.ledger.errors import MpregError


def wilson_closed_form(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson (1927) score interval written out, independent of statsmodels."""
    p = k / n
    centre = (2 * n * p + z * z) / (2 * (n + z * z))
    half = z * math.sqrt(z * z + 4 * n * p * (1 - p)) / (2 * (n + z * z))
    return centre - half, centre + half


def newcombe10_closed_form(k1, n1, k2, n2):
    """Newcombe (1998b) method 10 written out from two Wilson intervals."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_closed_form(k1, n1)
    l2, u2 = wilson_closed_form(k2, n2)
    d = p1 - p2
    return d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt(
        (u1 - p1) ** 2 + (p2 - l2) ** 2
    )


# Newcombe RG (1998a) Statist. Med. 17:857-872, Table II, method 3 (Wilson score, no CC).
SINGLE = [
    ((81, 263), (0.2553, 0.3662)),
    ((15, 148), (0.0624, 0.1605)),
    ((0, 20), (0.0000, 0.1611)),
    ((1, 29), (0.0061, 0.1718)),
]

# Newcombe RG (1998b) Statist. Med. 17:873-890, Table II, method 10 (hybrid score, no CC).
# Example (c) 6/7 - 2/7: statsmodels and the closed form both give 0.0582 to 0.8062 (the
# value in Newcombe's table for method 10); the 0.0765 to 0.8136 quoted in our brief is not
# method 10 and is not reproduced by any statsmodels method (see docs/analysis.md).
DIFFERENCE = [
    ((56, 70, 48, 80), (0.0524, 0.3339)),
    ((9, 10, 3, 10), (0.1705, 0.8090)),
    ((6, 7, 2, 7), (0.0582, 0.8062)),
    ((5, 56, 0, 29), (-0.0381, 0.1926)),
]


@pytest.mark.parametrize(("counts", "expected"), SINGLE)
def test_wilson_published_examples(counts, expected):
    low, high = wilson(*counts)
    assert round(low, 4) == pytest.approx(expected[0], abs=1e-12)
    assert round(high, 4) == pytest.approx(expected[1], abs=1e-12)


@pytest.mark.parametrize(("counts", "expected"), DIFFERENCE)
def test_newcombe_published_examples(counts, expected):
    diff, low, high = newcombe_difference(*counts)
    k1, n1, k2, n2 = counts
    assert diff == pytest.approx(k1 / n1 - k2 / n2)
    assert round(low, 4) == pytest.approx(expected[0], abs=1e-12)
    assert round(high, 4) == pytest.approx(expected[1], abs=1e-12)
    lo2, hi2 = newcombe10_closed_form(*counts)
    assert low == pytest.approx(lo2, abs=1e-9) and high == pytest.approx(hi2, abs=1e-9)


def test_wilson_equals_statsmodels_for_paper_counts():
    for k in (70, 69, 66, 67, 58, 49):
        for conf in (0.9, 0.95, 0.99):
            ref = proportion_confint(k, 80, alpha=1 - conf, method="wilson")
            assert wilson(k, 80, conf) == pytest.approx(ref, abs=0, rel=0)


def test_bad_arguments():
    for args in ((5, 0), (6, 5), (-1, 5)):
        with pytest.raises(MpregError):
            wilson(*args)
    with pytest.raises(MpregError):
        wilson(1, 2, confidence=1.5)


def test_score_test_degenerate_is_one():
    assert score_test_p(0, 10, 0, 12) == 1.0
    assert score_test_p(10, 10, 12, 12) == 1.0
    assert score_test_p(70, 80, 70, 80) == pytest.approx(1.0)


counts = st.integers(min_value=1, max_value=500).flatmap(
    lambda n: st.tuples(st.integers(min_value=0, max_value=n), st.just(n))
)
confidences = st.sampled_from([0.8, 0.9, 0.95, 0.99])


@settings(max_examples=150, deadline=None)
@given(counts, confidences)
def test_wilson_bounds_contain_rate(kn, conf):
    k, n = kn
    low, high = wilson(k, n, conf)
    assert 0.0 <= low <= k / n <= high <= 1.0


@settings(max_examples=60, deadline=None)
@given(counts, counts, confidences)
def test_newcombe_contains_difference(a, b, conf):
    diff, low, high = newcombe_difference(a[0], a[1], b[0], b[1], conf)
    assert -1.0 <= low <= diff <= high <= 1.0
    ref = confint_proportions_2indep(a[0], a[1], b[0], b[1], method="newcomb", alpha=1 - conf)
    assert low == pytest.approx(max(-1.0, min(diff, ref[0])), abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(counts, counts, counts, counts)
def test_factorial_identities(f, j, c, n):
    rows = [
        {"setting": "full", "successes": f[0], "trials": f[1]},
        {"setting": "jerk_only", "successes": j[0], "trials": j[1]},
        {"setting": "curvature_only", "successes": c[0], "trials": c[1]},
        {"setting": "neither", "successes": n[0], "trials": n[1]},
    ]
    out = factorial(rows)
    s = {e["name"]: e for e in out["simple_effects"]}
    est = {k: v["estimate"] for k, v in s.items()}
    tol = 1e-9
    assert out["interaction"]["estimate"] == pytest.approx(
        est["jerk_with_curvature"] - est["jerk_without_curvature"], abs=tol
    )
    assert out["interaction"]["estimate"] == pytest.approx(
        est["curvature_with_jerk"] - est["curvature_without_jerk"], abs=tol
    )
    assert out["main_effect_jerk"]["estimate"] == pytest.approx(
        (est["jerk_with_curvature"] + est["jerk_without_curvature"]) / 2, abs=tol
    )
    assert out["main_effect_curvature"]["estimate"] == pytest.approx(
        (est["curvature_with_jerk"] + est["curvature_without_jerk"]) / 2, abs=tol
    )
    for e in [
        out["main_effect_jerk"],
        out["main_effect_curvature"],
        out["interaction"],
        *s.values(),
    ]:
        assert e["low"] <= e["estimate"] + tol and e["estimate"] <= e["high"] + tol
    # A simple effect's MOVER interval is Newcombe's method 10.
    d, lo, hi = newcombe_difference(j[0], j[1], n[0], n[1])
    assert s["jerk_without_curvature"]["low"] == pytest.approx(100 * lo, abs=1e-7)
    assert s["jerk_without_curvature"]["high"] == pytest.approx(100 * hi, abs=1e-7)


def test_factorial_needs_all_four():
    assert factorial([{"setting": "full", "successes": 1, "trials": 2}]) is None
    coef = CONTRASTS["interaction"][1]
    assert set(coef) == {"full", "jerk_only", "curvature_only", "neither"}
    assert contrast(coef, {s: (1, 2) for s in coef})["estimate"] == 0.0


def test_pairwise_order_and_holm():
    rows = [
        {"setting": "b", "successes": 70, "trials": 80},
        {"setting": "a", "successes": 49, "trials": 80},
        {"setting": "c", "successes": 58, "trials": 80},
    ]
    out = pairwise(rows)
    assert [(r["a"], r["b"]) for r in out] == [("b", "a"), ("b", "c"), ("a", "c")]
    assert out[0]["difference"] == pytest.approx(21 / 80)
    ps = sorted(r["p_value"] for r in out)
    holm = sorted(r["p_holm"] for r in out)
    assert holm[0] == pytest.approx(min(1, 3 * ps[0]))
    assert all(h >= p for h, p in zip(holm, ps, strict=True))
