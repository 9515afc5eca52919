"""`replicate power` agrees with statsmodels and with the issue's figures."""

from __future__ import annotations

import pytest
from statsmodels.stats.power import NormalIndPower
from statsmodels.stats.proportion import proportion_effectsize

from mpreg.analysis import power as P
from mpreg.data import data_path
from mpreg.ledger.protocol import load_protocol


def test_headline_figures():
    r = P.analysis()
    fig = {(f["figure"].split(" ")[0], f["sidedness"]): f for f in r["figures"]}
    assert fig[("power", "two-sided")]["value"] == pytest.approx(0.14, abs=0.01)
    assert fig[("power", "one-sided")]["value"] == pytest.approx(0.22, abs=0.01)
    assert fig[("trials", "two-sided")]["rounded_up"] == pytest.approx(800, abs=10)
    assert fig[("trials", "one-sided")]["rounded_up"] == pytest.approx(630, abs=10)
    assert r["effect_size_h"] == pytest.approx(proportion_effectsize(0.875, 0.825))


def test_agrees_with_statsmodels():
    h = proportion_effectsize(0.9, 0.8)
    sm = NormalIndPower()
    assert P.power_at(0.8, 0.9, 120, 0.05, "one-sided") == pytest.approx(
        sm.power(h, nobs1=120, alpha=0.05, alternative="larger")
    )
    assert P.power_at(0.8, 0.9, 120, 0.01, "two-sided") == pytest.approx(
        sm.power(h, nobs1=120, alpha=0.01, alternative="two-sided")
    )
    assert P.n_per_arm(0.8, 0.9, 0.05, 0.9, "two-sided") == pytest.approx(
        sm.solve_power(h, nobs1=None, alpha=0.05, power=0.9, alternative="two-sided")
    )
    # a decrease is tested one-sided in its own direction
    assert P.power_at(0.9, 0.8, 120, 0.05, "one-sided") == pytest.approx(
        P.power_at(0.8, 0.9, 120, 0.05, "one-sided"), rel=1e-6
    )


def test_protocol_power_over_effects():
    p = load_protocol(data_path("protocols", "paper-replication.toml"))
    r = P.protocol_analysis(p)
    assert r["trials_per_arm"] == 80 and r["primary_sidedness"] == "one-sided"
    assert (r["p0"], r["p1"]) == (0.825, 0.875)
    diffs = [round(g["difference"], 4) for g in r["effects"]]
    assert diffs == [0.025, 0.05, 0.075, 0.1, 0.125, 0.15]
    powers = [g["power_one_sided"] for g in r["effects"]]
    assert powers == sorted(powers)
    five = r["effects"][1]
    assert five["power_two_sided"] == pytest.approx(0.144, abs=0.001)
    assert five["n_one_sided"] == 627 and five["n_two_sided"] == 796


def test_bad_input():
    from mpreg.ledger.errors import MpregError

    with pytest.raises(MpregError):
        P.analysis(p0=0.8, p1=0.8)
    with pytest.raises(MpregError):
        P.analysis(p0=1.2)
