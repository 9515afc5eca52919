"""`mpreg serve`: Datasette over the ledger, immutable, every table and column described, canned
queries that agree with the report, blinded while a locked study runs."""

from __future__ import annotations

import asyncio
import hashlib
import json
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.analysis.browse import HIDDEN_WHILE_BLINDED, datasette_app, prepare
from mpreg.cli.main import app

runner = CliRunner()


def _file(url: str) -> Path:
    return Path(url.removeprefix("sqlite:///"))


def _get(served, *paths: str) -> list:
    """GET each path from the served Datasette (its own ASGI client, no socket)."""
    ds = datasette_app(served)

    async def go():
        await ds.invoke_startup()
        return [await ds.client.get(p) for p in paths]

    return asyncio.run(go())


def test_every_table_and_column_is_described(finished_study, tmp_path):
    served = prepare(finished_study, tmp_path / "w", build_report=False)
    assert served.undocumented == [] and served.notes == []
    con = sqlite3.connect(_file(finished_study))
    names = [r[0] for r in con.execute(
        "SELECT name FROM sqlite_master WHERE type IN ('table','view') "
        "AND name NOT LIKE 'sqlite_%'")]  # fmt: skip
    tables = served.metadata["databases"]["finished"]["tables"]
    assert set(tables) == set(names) and "trials_effective" in names
    for n in names:
        cols = [r[1] for r in con.execute(f'PRAGMA table_info("{n}")')]
        assert tables[n]["description"].strip(), n
        assert set(tables[n]["columns"]) == set(cols), n
        assert all(d.strip() for d in tables[n]["columns"].values()), n
    con.close()


def test_served_read_only_with_queries_that_match_the_report(finished_study, tmp_path):
    before = hashlib.sha256(_file(finished_study).read_bytes()).hexdigest()
    pages = tmp_path / "pages"  # the real report is built and opened in test_browser.py
    pages.mkdir()
    (pages / "report.html").write_text("<html><body><svg></svg></body></html>")
    served = prepare(finished_study, tmp_path / "w", report_dir=pages)
    assert not served.blinded and served.db_path == _file(finished_study)
    dbs, rates, runs, eff, page, pages, write = _get(
        served,
        "/-/databases.json",
        "/finished/per_setting_rates.json?_shape=array",
        "/finished/per_run_rates.json?_shape=array",
        "/finished/effective_trials.json?_shape=array&_size=max",
        "/finished/trials",
        "/report/report.html",
        "/finished.json?sql=" + "DELETE FROM trials",
    )
    assert [d["is_mutable"] for d in dbs.json()] == [False]  # immutable
    assert write.status_code == 400  # Datasette runs read-only SQL only
    report = runner.invoke(app, ["report", "--format", "json", "--ledger", finished_study])
    want = {
        s["setting"]: (s["successes"], s["trials"]) for s in json.loads(report.stdout)["settings"]
    }
    got = {r["setting"]: (r["successes"], r["trials"]) for r in rates.json()}
    assert got == want and sum(n for _s, n in got.values()) == 40
    assert sum(r["trials"] for r in runs.json()) == 40 and len(runs.json()) == 5
    assert len(eff.json()) == 40
    assert page.status_code == 200 and "Every trial as logged" in page.text
    assert pages.status_code == 200 and "<svg" in pages.text
    assert hashlib.sha256(_file(finished_study).read_bytes()).hexdigest() == before


def test_running_blinded_study_serves_no_outcome(running_study, tmp_path):
    served = prepare(running_study, tmp_path / "w")
    assert served.blinded and served.report_dir is None
    assert served.db_path != _file(running_study)
    con = sqlite3.connect(served.db_path)
    for table, hidden in HIDDEN_WHILE_BLINDED.items():
        cols = {r[1] for r in con.execute(f'PRAGMA table_info("{table}")')}
        assert cols and not cols & hidden, table
    views = con.execute("SELECT name FROM sqlite_master WHERE type = 'view'").fetchall()
    assert views == [] and con.execute("SELECT COUNT(*) FROM trials").fetchone() == (20,)
    con.close()
    q, rates, report = _get(
        served,
        "/running.json?sql=" + "SELECT success FROM trials",
        "/running/per_setting_rates.json",
        "/report/report.html",
    )
    assert q.status_code == 400 and "no such column" in q.text
    assert rates.status_code == 404 and report.status_code == 404
    with pytest.raises(Exception, match="would unblind"):
        prepare(running_study, tmp_path / "w2", report_dir=tmp_path)
    opened = prepare(running_study, tmp_path / "w3", unblind=True, build_report=False)
    assert not opened.blinded and opened.db_path == _file(running_study)
    assert "queries" in opened.metadata["databases"]["running"]


def test_bad_ledgers_are_refused_in_one_line(tmp_path):
    junk = tmp_path / "junk.db"
    sqlite3.connect(junk).execute("CREATE TABLE x (a)").connection.commit()
    for url, msg in (
        ("postgresql+psycopg://u:secret@127.0.0.1:5/db", "takes a SQLite ledger or a ledger"),
        (f"sqlite:///{tmp_path / 'absent.db'}", "not found"),
        (f"sqlite:///{junk}", ""),
    ):
        res = runner.invoke(app, ["serve", "--no-report", "--ledger", url])
        assert res.exit_code == 2, res.output
        assert msg in res.stderr and "secret" not in res.output and "Traceback" not in res.output
        assert len(res.stderr.strip().splitlines()) == 1
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        for port, msg in ((70000, "within 1..65535"), (taken, "cannot listen")):
            res = runner.invoke(app, ["serve", "--port", str(port), "--ledger", url])
            assert res.exit_code == 2 and msg in res.stderr, res.output


def test_a_ledger_archive_is_served_from_its_checked_copy(finished_study, tmp_path):
    from mpreg.ledger.archive import export_archive, opened_archive

    arc = tmp_path / "study.mpreg-archive"
    export_archive(finished_study, arc)
    before = arc.read_bytes()
    with opened_archive(arc) as opened:
        served = prepare(opened.url, tmp_path / "w", build_report=False, label="archive x")
        assert served.metadata["title"].startswith("mpreg ledger archive x")
        (rates,) = _get(served, f"/{served.db_name}/per_setting_rates.json?_shape=array")
        assert sum(r["trials"] for r in rates.json()) == 40
    assert arc.read_bytes() == before
    bad = bytearray(before)
    bad[-100] ^= 0xFF
    arc.write_bytes(bytes(bad))
    res = runner.invoke(app, ["serve", "--no-report", "--archive", str(arc)])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1, res.output
    assert "Traceback" not in res.output


def test_a_newer_schemas_table_is_marked_and_left_out_while_blinded(running_study, tmp_path):
    con = sqlite3.connect(_file(running_study))
    con.execute("CREATE TABLE future_outcomes (trial_id INTEGER, success INTEGER)")
    con.execute("INSERT INTO future_outcomes VALUES (1, 1)")
    con.commit()
    con.close()
    opened = prepare(running_study, tmp_path / "u", unblind=True, build_report=False)
    assert opened.undocumented == ["future_outcomes"] and "future_outcomes" in opened.notes[-1]
    blind = prepare(running_study, tmp_path / "b")
    assert "future_outcomes" not in blind.metadata["databases"]["running"]["tables"]
    tables = sqlite3.connect(blind.db_path).execute(
        "SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()  # fmt: skip
    assert ("future_outcomes",) not in tables and ("trials",) in tables


def test_serve_says_where_it_serves_in_the_one_format(finished_study):
    """`mpreg serve` prints where it serves as every command prints data: a table by default
    (`--format json` for a script), the notes on stderr; then it serves until stopped."""
    import socket
    import subprocess
    import sys
    import time
    import urllib.error
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "mpreg.cli", "serve", "--no-report", "--port", str(port),
           "--ledger", finished_study]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.3)
        bad_requests = {  # a user's bad SQL, a table that is not there (page and JSON)
            "/finished?sql=selec+1": 400,
            "/finished/no_such_table": 404,
            "/finished/no_such_table.json": 404,
        }
        for path, code in bad_requests.items():
            with pytest.raises(urllib.error.HTTPError) as bad:
                urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10)
            assert bad.value.code == code, path
            body = bad.value.read().decode()
            assert ("Table not found" in body) == ("no_such_table" in path), body[:500]
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    url = f"http://127.0.0.1:{port}/"
    assert out.splitlines()[0] == "serving" and not out.lstrip().startswith("{"), out
    # each bad request is one line on stderr (Datasette's default prints a traceback with its
    # locals for every one): nothing of it on stdout, no traceback anywhere
    assert "Traceback" not in out + err and "mpreg serve:" not in out, err
    said = [ln for ln in err.splitlines() if ln.startswith("mpreg serve: ")]
    assert [ln.split(": ")[1].split(" ") for ln in said] == [
        ["400", "GET", "/finished"], ["404", "GET", "/finished/no_such_table"],
        ["404", "GET", "/finished/no_such_table.json"],
    ], err  # fmt: skip
    assert said[1].endswith(": Table not found"), said
    rows = {ln.split("│")[1].strip(): ln.split("│")[2].strip()
            for ln in out.splitlines() if ln.count("│") == 3}  # fmt: skip
    assert rows == {"url": url, "database": "finished", "blinded": "False", "report": ""}, out
    assert f"serving finished at {url}" in err
