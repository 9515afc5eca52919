"""Per-training-run counts and the between-run test, against worked examples and the ledger."""

from __future__ import annotations

import math

import pytest

from mpreg.analysis.counts import from_ledger
from mpreg.analysis.report import build
from mpreg.analysis.runs import training_runs


def _cells(setting, per_run, conditions=("seen", "pose")):
    """Split each run's (successes, trials) over the conditions, as the ledger's cells are."""
    out = []
    for cid, (k, n) in per_run.items():
        for i, cond in enumerate(conditions):
            kk = k // len(conditions) + (k % len(conditions) if i == 0 else 0)
            nn = n // len(conditions) + (n % len(conditions) if i == 0 else 0)
            out.append({"setting": setting, "condition": cond, "checkpoint_id": cid,
                        "successes": kk, "trials": nn})  # fmt: skip
    return out


def test_two_runs_use_fisher_exact_tea_tasting():
    # Fisher (1935), the lady tasting tea: 3 of 4 right in each group, two-sided p = 34/70.
    cells = _cells("neither", {1: (3, 4), 2: (1, 4)})
    ckpts = {
        1: {"sha256": "a" * 64, "training_seed": 0},
        2: {"sha256": "b" * 64, "training_seed": 1},
    }
    res = training_runs(cells, ckpts, ["neither"])
    runs = res["runs"]
    assert [(r["checkpoint"], r["training_seed"], r["successes"], r["trials"]) for r in runs] == [
        ("a" * 12, 0, 3, 4), ("b" * 12, 1, 1, 4)
    ]  # fmt: skip
    assert all(r["wilson_low"] < r["rate"] < r["wilson_high"] for r in runs)
    (t,) = res["between_runs"]
    assert t["p_value"] == pytest.approx(34 / 70, abs=1e-12)
    assert "Fisher" in t["test"] and (t["min_rate"], t["max_rate"]) == (0.25, 0.75)


def test_three_runs_use_pearson_chi_square_closed_form():
    # 10/30, 20/30, 15/30: every expected count is 15, X^2 = 100/15, df 2, p = exp(-X^2/2).
    cells = _cells("full", {1: (10, 30), 2: (20, 30), 3: (15, 30)})
    res = training_runs(cells, {}, ["full"])
    (t,) = res["between_runs"]
    assert t["runs"] == 3 and "chi-square" in t["test"]
    assert t["p_value"] == pytest.approx(math.exp(-(100 / 15) / 2), rel=1e-9)
    # every run failed every trial: no test is defined
    res = training_runs(_cells("full", {1: (0, 10), 2: (0, 10), 3: (0, 10)}), {}, ["full"])
    assert res["between_runs"][0]["p_value"] is None


def test_single_run_settings_get_no_test_and_order_follows_settings():
    cells = _cells("neither", {5: (4, 10)}) + _cells("full", {1: (7, 10), 2: (6, 10)})
    res = training_runs(cells, {}, ["full", "neither"])
    assert [r["setting"] for r in res["runs"]] == ["full", "full", "neither"]
    assert [t["setting"] for t in res["between_runs"]] == ["full"]


def test_report_training_runs_match_the_ledger(ledger_path):
    ds = from_ledger(f"sqlite:///{ledger_path}")
    doc = build(ds)
    trials = ds.ledger.trials(include_excluded=False)
    ds.ledger.close()
    runs = doc["training_runs"]["runs"]
    assert len(runs) == 10 and {r["training_seed"] for r in runs} == {0, 1}
    for r in runs:
        mine = [t for t in trials if t["checkpoint_id"] == r["checkpoint_id"]]
        assert r["trials"] == len(mine)
        assert r["successes"] == sum(bool(t["effective_success"]) for t in mine)
    assert len(doc["training_runs"]["between_runs"]) == 5
