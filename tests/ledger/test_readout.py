"""The ledger's readout (`mpreg.ledger.readout`) against the raw corrections: for random
correction sequences on a real ledger (SQLite, and PostgreSQL when CI gives a server), every
reader of effective outcomes -- the trial rows, the count cells, the per-setting summary and
the metric arrays -- equals what the corrections table itself says (an exclude removes the
trial; the latest relabel by correction id sets its outcome). And no file under analysis/
runs or holds SQL: analysis receives data from the ledger room."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from unittest import mock

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpreg.ledger import readout, readout_scan
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.store import Ledger

SETTINGS = ("full", "neither", "generic")
CONDITIONS = ("seen", "pose")
N_TRIALS = 24


def _trial(i: int) -> dict:
    """Trial i of the fixed set: 3 settings x 2 conditions x 2 runs, some aborted, some
    rehearsals, some without metrics."""
    setting = SETTINGS[i % 3]
    aborted = i % 7 == 3
    return {
        "setting": setting,
        "condition": CONDITIONS[(i // 3) % 2],
        "seed": i,
        "checkpoint": _sha(setting, (i // 6) % 2),
        "success": (not aborted) and i % 2 == 0,
        "abort": aborted,
        "runner": "rehearsal" if i % 11 == 5 else "sim",
        "executed_jerk_rms": None if i % 5 == 1 else 0.5 + i / 10,
        "duration_s": 10.0 + i,
    }


def _sha(setting: str, run: int) -> str:
    return f"{SETTINGS.index(setting) * 2 + run + 1:x}" * 64


def _fresh(url: str) -> Ledger:
    lg = Ledger.init(url)
    for s in SETTINGS:
        for run in (0, 1):
            lg.register_checkpoint(_sha(s, run), s, training_seed=run)
    lg.append_trials([_trial(i) for i in range(N_TRIALS)])
    return lg


# a correction: (trial index, action, new outcome for a relabel)
corrections_st = st.lists(
    st.tuples(st.integers(0, N_TRIALS - 1), st.sampled_from(("exclude", "relabel")), st.booleans()),
    max_size=30,
)


def _expected(lg: Ledger) -> dict[int, tuple[bool, bool]]:
    """trial id -> (excluded, effective success), from the raw trial and correction rows."""
    with lg.engine.connect() as conn:
        raw = {int(i): bool(s) for i, s in conn.exec_driver_sql("SELECT id, success FROM trials")}
        rows = conn.exec_driver_sql(
            "SELECT id, trial_id, action, new_success FROM corrections ORDER BY id"
        ).fetchall()
    out = {}
    for tid, success in raw.items():
        mine = [r for r in rows if int(r[1]) == tid]
        excluded = any(r[2] == "exclude" for r in mine)
        relabels = [r for r in mine if r[2] == "relabel"]
        out[tid] = (excluded, bool(relabels[-1][3]) if relabels else success)
    return out


def _check(lg: Ledger, fixes: list[tuple[int, str, bool]]) -> None:
    ids = [t["id"] for t in lg.trials()]
    for i, action, new in fixes:
        try:
            lg.correct(
                ids[i], action, "test", "op", new_success=new if action == "relabel" else None
            )
        except LedgerError:  # excluded twice, or an aborted trial relabelled a success
            pass
    want = _expected(lg)
    rows = {t["id"]: t for t in lg.trials()}
    assert {i: (t["excluded"], t["effective_success"]) for i, t in rows.items()} == want

    # the count cells, every trial and the "all" scope (rehearsals left out)
    for sel in (None, readout.EVERY_TRIAL):
        kept = [t for t in rows.values() if sel is None or t["runner"] != "rehearsal"]
        got = {
            (c["setting"], c["condition"], c["checkpoint_id"]): c for c in readout.cells(lg, sel)
        }
        exp: dict[tuple, Counter] = {}
        for t in kept:
            c = exp.setdefault((t["setting"], t["condition"], t["checkpoint_id"]), Counter())
            excluded, now = want[t["id"]]
            c["recorded"] += 1
            c["aborts"] += t["aborted"]
            c["excluded"] += excluded
            c["trials"] += not excluded
            c["successes"] += (not excluded) and now
            c["relabelled"] += (not excluded) and now != t["success"]
            c["n_executed_jerk_rms"] += t["executed_jerk_rms"] is not None
        assert set(got) == set(exp)
        for key, c in exp.items():
            for k in ("recorded", "aborts", "excluded", "trials", "successes", "relabelled"):
                assert got[key][k] == c[k], (key, k)
            assert got[key]["n_executed_jerk_rms"] == c["n_executed_jerk_rms"]
        # the same cells when the scan cannot pack a trial's cell into one number
        with mock.patch.object(readout_scan, "_EXACT", 1):
            assert readout.cells(lg, sel) == sorted(got.values(), key=lambda c: (
                c["setting"], c["condition"], c["checkpoint_id"]))  # fmt: skip

    # the scope's pass counts the covered trials' metric values (exclusions included)
    covered_rows = [t for t in rows.values() if t["runner"] != "rehearsal"]
    sc = readout.scope_counts(lg, readout.EVERY_TRIAL)
    assert sc.recorded == len(rows) and sc.labels.get("analysed", 0) == len(covered_rows)
    assert sc.metrics["executed_jerk_rms"] == sum(
        t["executed_jerk_rms"] is not None for t in covered_rows
    )
    assert sc.metrics["duration_s"] == len(covered_rows) and sc.metrics["sc_r2"] == 0
    assert readout.trial_rows(lg, readout.EVERY_TRIAL).scope_counts() == sc  # one pass, same

    summary = {r["setting"]: r for r in lg.summary()}
    for s in SETTINGS:
        mine = [t for t in rows.values() if t["setting"] == s and not want[t["id"]][0]]
        assert summary[s]["trials"] == len(mine)
        assert summary[s]["successes"] == sum(want[t["id"]][1] for t in mine)

    # the metric arrays: kept trials with the metric, with their effective outcome
    loaded = readout.metric_rows(lg, readout.EVERY_TRIAL, SETTINGS, ["executed_jerk_rms"])
    codes, success, values, _ = loaded
    got_pairs = Counter(zip(codes.tolist(), success.tolist(), values[:, 0].tolist(), strict=True))
    exp_pairs = Counter(
        (SETTINGS.index(t["setting"]), int(want[t["id"]][1]), t["executed_jerk_rms"])
        for t in rows.values()
        if not want[t["id"]][0]
        and t["runner"] != "rehearsal"
        and t["executed_jerk_rms"] is not None
    )
    assert got_pairs == exp_pairs
    # with conditions: each trial's checkpoint id and condition index follow its metrics
    conds = ["pose"]  # "seen" is another condition: index len(conds)
    codes, success, values, _ = readout.metric_rows(
        lg, readout.EVERY_TRIAL, SETTINGS, ["executed_jerk_rms"], conds
    )
    got_rows = Counter(zip(codes.tolist(), success.tolist(), *values.T.tolist(), strict=True))
    exp_rows = Counter(
        (SETTINGS.index(t["setting"]), int(want[t["id"]][1]), t["executed_jerk_rms"],
         float(t["checkpoint_id"]), float(conds.index(t["condition"]) if t["condition"] in conds
                                          else len(conds)))
        for t in rows.values()
        if not want[t["id"]][0]
        and t["runner"] != "rehearsal"
        and t["executed_jerk_rms"] is not None
    )  # fmt: skip
    assert got_rows == exp_rows

    # corrections of covered trials only (rehearsals' corrections left out under the scope)
    covered = {i for i, t in rows.items() if t["runner"] != "rehearsal"}
    scoped = readout.corrections(lg, readout.EVERY_TRIAL)
    assert [c["id"] for c in scoped] == [
        c["id"] for c in readout.corrections(lg) if c["trial_id"] in covered
    ]


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(fixes=corrections_st)
def test_readout_equals_the_raw_corrections_sqlite(tmp_path_factory, fixes):
    url = f"sqlite:///{tmp_path_factory.mktemp('readout') / 'ledger.db'}"
    with _fresh(url) as lg:
        _check(lg, fixes)


@pytest.mark.postgres
@settings(
    max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(fixes=corrections_st)
def test_readout_equals_the_raw_corrections_postgres(fixes):
    from tests.conftest import PG_URL, _reset_postgres

    if not PG_URL:
        pytest.skip("no PostgreSQL server: set MPREG_TEST_POSTGRES_URL (.ci/run does)")
    _reset_postgres(PG_URL)
    with _fresh(PG_URL) as lg:
        _check(lg, fixes)


def test_a_protocol_scope_reads_only_its_trials(tmp_path):
    """A locked protocol's selection: declared cells after the lock, attached by id."""
    with _fresh(f"sqlite:///{tmp_path / 'l.db'}") as lg:
        sel = readout.Selection(1, ("full",), ("seen",), "0000")
        labels = readout.trial_labels(lg, sel)
        assert set(labels.values()) == {"rehearsal", "unattached"}  # no trial has its id
        assert readout.cells(lg, sel) == []
        recorded, counts, gone, metrics = readout.scope_counts(lg, sel)
        assert recorded == N_TRIALS and sum(counts.values()) == N_TRIALS and gone == 0
        assert metrics == {m: 0 for m in metrics} and "executed_jerk_rms" in metrics
        assert readout.trial_rows(lg, sel).scope_counts() == (recorded, counts, gone, metrics)


# SQL in Python source: a statement keyword followed by SQL, a CASE WHEN, a driver call
_SQL = re.compile(
    r"\b(SELECT|INSERT INTO|UPDATE \w+ SET|DELETE FROM|CREATE (TABLE|VIEW|INDEX)|ATTACH|"
    r"PRAGMA|GROUP BY|ORDER BY|CASE WHEN|IS NOT NULL)\b|exec_driver_sql|"
    r"\b(conn|con|cur|cursor|connection|c)\.execute(many)?\(|"
    r"\bsqlalchemy\b|\bsqlite3\b|\.engine\b|cursor\("
)
ANALYSIS = Path(__file__).resolve().parents[2] / "analysis"


def test_no_sql_under_analysis():
    """analysis/ receives data from the ledger room: no file there holds or runs SQL."""
    found = [
        f"{p.name}:{n}: {line.strip()}"
        for p in sorted(ANALYSIS.glob("*.py"))
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if _SQL.search(line)
    ]
    assert found == []


def test_the_sql_scan_sees_sql():
    """The scan above fails on the SQL that analysis/ used to hold."""
    for line in (
        'conn.exec_driver_sql("SELECT COUNT(*) FROM trials")',
        "CASE WHEN success THEN 1 ELSE 0 END",
        "x = ledger.engine.connect()",
        "rows = conn.execute(stmt)",
    ):
        assert _SQL.search(line)
    for line in (
        "the trials an analysis selects, grouped by setting",
        "TightLayoutEngine(rect=rect).execute(fig)",  # matplotlib's, not a database's
    ):
        assert not _SQL.search(line)


def test_float_rows_reads_null_as_nan_as_np_array_does():
    """metric_rows' bulk conversion equals np.array's, NULLs (None) included."""
    import numpy as np

    from mpreg.ledger.readout_scan import _float_rows

    for rows in ([(3, 0.5, 1.0), (4, 2.0, 7.0)], [(3, None, 1.0), (4, 2.0, None)], []):
        want = np.array(rows, dtype=float).reshape(-1, 3)
        np.testing.assert_array_equal(_float_rows(rows, 3), want)


def test_the_scan_labels_are_the_scope_reasons():
    """The label codes a scan packs (`readout.LABELS`) name the analysed trials, then exactly
    the reasons `mpreg.analysis.scope` explains."""
    from mpreg.analysis.scope import REASONS

    assert readout.LABELS[0] == readout.ANALYSED and set(readout.LABELS[1:]) == set(REASONS)
