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


# ------------------------------------------------------------ training runs (design effect)
def test_design_effect_closed_form():
    # equal runs: 1 + (m - 1) rho
    assert P.design_effect(0.05, 20) == pytest.approx(1.95)
    assert P.design_effect(0.05, [20, 20, 20]) == pytest.approx(1.95)
    # unequal runs: 1 + (sum m^2 / sum m - 1) rho = 1 + (1000 / 40 - 1) 0.1
    assert P.design_effect(0.1, [10, 30]) == pytest.approx(3.4)
    assert P.design_effect(0.0, [10, 30]) == 1.0
    assert P.design_effect(1.0, 40) == pytest.approx(40.0)  # one run is one observation


def test_clustered_power_is_statsmodels_at_the_effective_n():
    h = proportion_effectsize(0.875, 0.825)
    c = P.clustered(0.825, 0.875, 0.05, runs=4, trials_per_run=20, icc=0.05)
    assert c["design_effect"] == pytest.approx(1.95)
    n_eff = 80 / 1.95
    assert c["effective_trials_per_arm"] == pytest.approx(n_eff)
    one = next(f for f in c["figures"] if f["sidedness"] == "one-sided")
    assert one["value"] == pytest.approx(
        NormalIndPower().power(h, nobs1=n_eff, alpha=0.05, alternative="larger")
    )
    assert one["without_clustering"] == pytest.approx(
        P.power_at(0.825, 0.875, 80, 0.05, "one-sided")
    )
    assert one["value"] < one["without_clustering"]
    # no between-run correlation: the unclustered figures
    c0 = P.clustered(0.825, 0.875, 0.05, runs=4, trials_per_run=20, icc=0.0)
    assert c0["figures"][0]["value"] == pytest.approx(c0["figures"][0]["without_clustering"])
    # the grid is monotone in runs at fixed trials per run
    g = [x["power"] for x in c["grid"] if x["trials_per_run"] == 40]
    assert g == sorted(g) and len(g) == len(P.DEFAULT_GRID_RUNS)


def test_required_runs_and_trials_per_run():
    c = P.clustered(0.8, 0.9, 0.05, runs=10, trials_per_run=20, icc=0.02)
    one = next(q for q in c["required"] if q["sidedness"] == "one-sided")
    need = P.n_per_arm(0.8, 0.9, 0.05, 0.8, "one-sided")
    assert one["effective_trials_per_arm"] == pytest.approx(need)
    deff = P.design_effect(0.02, 20)
    r = one["runs_needed_at_trials_per_run"]
    assert r * 20 / deff >= need > (r - 1) * 20 / deff
    m = one["trials_per_run_needed_at_runs"]
    assert 10 * m / P.design_effect(0.02, m) >= need > 10 * (m - 1) / P.design_effect(0.02, m - 1)
    # with few runs no number of trials per run suffices: n_eff < runs / rho
    few = P.clustered(0.8, 0.9, 0.05, runs=2, trials_per_run=20, icc=0.02)
    q = next(q for q in few["required"] if q["sidedness"] == "one-sided")
    assert q["trials_per_run_needed_at_runs"] is None
    assert q["max_effective_trials_at_runs"] == pytest.approx(100.0)
    # a negative estimate is planned as 0, and said so
    neg = P.clustered(0.8, 0.9, 0.05, runs=2, trials_per_run=20, icc=-0.01)
    assert neg["icc"] == -0.01 and neg["icc_used"] == 0.0 and neg["design_effect"] == 1.0


@pytest.mark.parametrize("sizes", [[25, 25, 25, 25], [5, 15, 30, 50]])
def test_design_effect_matches_a_beta_binomial_simulation(sizes):
    """Clustered binary trials with a known ICC (beta-binomial runs): the pooled rate's
    variance over repeated studies is the binomial variance times DEFF."""
    import numpy as np
    from scipy.stats import betabinom

    p, rho, reps = 0.8, 0.1, 20000
    a_plus_b = 1 / rho - 1  # beta-binomial: rho = 1 / (a + b + 1)
    a, b = p * a_plus_b, (1 - p) * a_plus_b
    rng = np.random.default_rng(20261215)
    k = sum(betabinom(m, a, b).rvs(size=reps, random_state=rng) for m in sizes)
    n = sum(sizes)
    pooled = k / n
    ratio = pooled.var(ddof=1) / (p * (1 - p) / n)
    deff = P.design_effect(rho, sizes)
    # Monte Carlo SE of a variance ratio ~ ratio * sqrt(2 / (reps - 1)) (1% here); 5 SE
    assert ratio == pytest.approx(deff, rel=5 * (2 / (reps - 1)) ** 0.5)
    assert abs(pooled.mean() - p) < 0.01
    # and it is not the unclustered variance
    assert ratio > 1.5


def test_icc_from_variance():
    assert P.icc_from_variance(0.016, 0.8) == pytest.approx(0.1)
    from mpreg.ledger.errors import MpregError

    with pytest.raises(MpregError, match="exceeds p"):
        P.icc_from_variance(0.2, 0.8)
    with pytest.raises(MpregError):
        P.design_effect(1.5, 10)


# ------------------------------------------------------------------ the command
def build_ledger(path, per_cell: int, checkpoints: int = 2, seed: int = 5) -> None:
    """A real SQLite ledger: every setting x condition x checkpoint, runs differing in rate."""
    import hashlib

    import numpy as np

    from mpreg.ledger.store import Ledger
    from mpreg.ledger.vocabulary import CONDITIONS, SETTINGS

    rng = np.random.default_rng(seed)
    with Ledger.init(f"sqlite:///{path}") as lg:
        records, s = [], 0
        for i, setting in enumerate(SETTINGS):
            for c in range(checkpoints):
                sha = hashlib.sha256(f"{setting}-{c}".encode()).hexdigest()
                cid = lg.register_checkpoint(sha, setting, training_seed=c)
                rate = 0.5 + 0.08 * i - 0.25 * c
                for cond in CONDITIONS:
                    for _ in range(per_cell):
                        s += 1
                        records.append(
                            {"setting": setting, "condition": cond, "seed": s, "checkpoint": cid,
                             "success": bool(rng.random() < rate), "abort": False,
                             "runner": "sim"}
                        )  # fmt: skip
        lg.append_trials(records)


def _cli(*args):
    from typer.testing import CliRunner

    from mpreg.cli.main import app

    return CliRunner().invoke(app, ["replicate", "power", *args])


def test_power_cli_with_an_icc(tmp_path):
    import json

    proto = str(data_path("protocols", "paper-replication.toml"))
    r = _cli("--protocol", proto, "--icc", "0.05", "--runs", "4", "--format", "json",
             "--grid-runs", "2,4", "--grid-trials", "20,40")  # fmt: skip
    assert r.exit_code == 0, r.output
    c = json.loads(r.stdout)["clustering"]
    assert (c["runs_per_setting"], c["trials_per_run"], c["trials_per_arm"]) == (4, 20, 80)
    assert c["design_effect"] == pytest.approx(1.95)
    assert [(g["runs_per_setting"], g["trials_per_run"]) for g in c["grid"]] == [
        (2, 20), (2, 40), (4, 20), (4, 40)
    ]  # fmt: skip
    r = _cli("--protocol", proto, "--icc", "0.05")
    assert r.exit_code == 0 and "design effect" in r.stdout and "trials per run" in r.stdout
    # a variance is converted at the mean of p0 and p1
    r = _cli("--p0", "0.7", "--p1", "0.9", "--between-run-variance", "0.016", "--format", "json")
    c = json.loads(r.stdout)["clustering"]
    assert c["icc"] == pytest.approx(0.1) and c["runs_per_setting"] == 1
    csv = _cli("--icc", "0.1", "--runs", "2", "--format", "csv").stdout.splitlines()
    assert csv[0].startswith("runs_per_setting,trials_per_run")


def test_power_cli_estimates_the_icc_from_a_ledger(tmp_path):
    import json

    from mpreg.analysis.icc import binary_icc

    path = tmp_path / "l.db"
    build_ledger(path, per_cell=10)
    r = _cli("--icc-from-ledger", "--ledger", f"sqlite:///{path}", "--runs", "3", "--format",
             "json")  # fmt: skip
    assert r.exit_code == 0, r.output
    c = json.loads(r.stdout)["clustering"]
    from mpreg.ledger.store import Ledger

    with Ledger.open(f"sqlite:///{path}") as lg:
        groups: dict = {}
        for t in lg.trials():
            g = groups.setdefault(t["setting"], {}).setdefault(t["checkpoint_id"], [0, 0])
            g[0] += int(t["effective_success"])
            g[1] += 1
    expect = binary_icc({s: [tuple(v) for v in g.values()] for s, g in groups.items()})
    assert c["icc"] == pytest.approx(expect["icc"])
    assert c["icc_interval"] == pytest.approx([expect["low"], expect["high"]])
    assert "estimated from ledger" in c["icc_source"]
    assert sum("upper bound" in f["figure"] for f in c["figures"]) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["--icc", "0.1", "--between-run-variance", "0.01"], "give one of"),
        (["--runs", "3"], "need a between-run term"),
        (["--icc", "1.5"], "must be in [0, 1]"),
        (["--icc", "0.1", "--grid-runs", "2,x"], "whole numbers"),
        (["--icc", "0.1", "--runs", "0"], "at least 1"),
        (["--icc", "0.1", "--runs", "200", "--n", "80"], "each run needs at least one trial"),
        (["--p0", "0.9", "--p1", "0.95", "--between-run-variance", "0.2"], "exceeds p(1 - p)"),
    ],
)
def test_power_cli_refuses_in_one_line(args, message, tmp_path):
    r = _cli(*args, "--ledger", f"sqlite:///{tmp_path / 'none.db'}")
    assert r.exit_code == 2, r.output
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_power_cli_icc_from_a_ledger_without_repeated_runs(tmp_path):
    path = tmp_path / "one.db"
    build_ledger(path, per_cell=3, checkpoints=1)
    r = _cli("--icc-from-ledger", "--ledger", f"sqlite:///{path}")
    assert r.exit_code == 2 and "two or more training runs" in r.stderr


def test_power_cli_refuses_a_damaged_ledger_instead_of_using_defaults(tmp_path):
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"not a database" * 100)
    r = _cli("--ledger", f"sqlite:///{bad}")
    assert r.exit_code == 2 and "damaged" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    missing = _cli("--ledger", f"sqlite:///{tmp_path / 'none.db'}")
    assert missing.exit_code == 0 and "source: defaults" in missing.stdout
