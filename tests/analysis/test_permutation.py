"""The exact permutation test on run rates: a hand-enumerated 3 vs 3 case and the p floor."""

from __future__ import annotations

import itertools
from fractions import Fraction

import pytest

from mpreg.analysis.permutation import p_floor, permutation_test

# Runs 0.5, 0.2, 0.7 (treatment) vs 0.4, 0.1, 0.3: the pooled rates sum to 2.2, so a split's
# difference of means is (2 S - 2.2) / 3 for its treatment sum S; observed S = 1.4 (+0.2).
# The 20 treatment triples with S >= 1.4, by hand: {.7,.5,.4} 1.6, {.7,.5,.3} 1.5,
# {.7,.5,.2} 1.4, {.7,.4,.3} 1.4 -> 4/20; with S <= 1.4: the other 16 and the two at 1.4 -> 18/20.
T, C = [0.5, 0.2, 0.7], [0.4, 0.1, 0.3]


def test_hand_enumerated_three_vs_three():
    assert permutation_test(T, C, "larger")["p_value"] == pytest.approx(float(Fraction(4, 20)))
    assert permutation_test(T, C, "smaller")["p_value"] == pytest.approx(float(Fraction(18, 20)))
    two = permutation_test(T, C, "two-sided")
    assert two["p_value"] == pytest.approx(0.4)  # 2 x min(4/20, 18/20)
    assert two["relabellings"] == 20 and two["p_floor"] == pytest.approx(0.1)
    assert two["difference"] == pytest.approx(0.2)


def test_matches_an_independent_enumeration():
    t, c = [0.14, 0.23, 0.34], [0.61, 0.45, 0.5, 0.2]
    pool = t + c
    obs = sum(t) / 3 - sum(c) / 4
    ge = 0
    combos = list(itertools.combinations(range(7), 3))
    for idx in combos:
        a = [pool[i] for i in idx]
        b = [pool[i] for i in range(7) if i not in idx]
        ge += sum(a) / 3 - sum(b) / 4 >= obs - 1e-12
    assert permutation_test(t, c, "larger")["p_value"] == pytest.approx(ge / len(combos))


def test_complete_separation_gives_the_floor():
    # study v3's H2: every full run below every neither run
    res = permutation_test([0.140625, 0.234375, 0.34375], [0.609375, 0.453125, 0.5])
    assert res["p_value"] == pytest.approx(0.1) == res["p_floor"]
    assert permutation_test([1, 2, 3], [4, 5, 6], "smaller")["p_value"] == pytest.approx(0.05)


def test_floor_and_refusals():
    assert p_floor(3, 3, "two-sided") == pytest.approx(0.1)
    assert p_floor(3, 3, "larger") == pytest.approx(0.05)
    assert p_floor(5, 5, "two-sided") == pytest.approx(2 / 252)
    assert permutation_test([], [0.1])["estimated"] is False
    with pytest.raises(ValueError):
        permutation_test([0.1], [0.2], "bigger")
