"""Ledger throughput against raw sqlite3 on the same machine, in one run.

Both baselines write exactly the rows the ledger wrote (every column, hashes included) into an
identical, freshly initialised ledger file through plain ``sqlite3`` with the same pragmas
(WAL, ``synchronous=FULL``): durable single-row commits for appends, one ``executemany`` for
the bulk import. The ledger's figures include everything it does per trial: validation,
checkpoint resolution, the hash chain, the insert and the commit. Rounds of the two are
interleaved so that the machine's noise (fsync latency varies a lot on shared disks) hits both.
Targets: appends >= 0.5x raw, import >= 0.25x raw.
"""

from __future__ import annotations

import argparse
import csv
import sqlite3
import tempfile
import time
from pathlib import Path

from mpreg.ledger.csvio import import_csv
from mpreg.ledger.store import Ledger

HEADER = ["setting", "condition", "seed", "checkpoint", "success", "abort", "executed_jerk_rms",
          "duration_s"]  # fmt: skip


def _record(i: int) -> dict:
    return {"setting": "full", "condition": "seen", "seed": i, "checkpoint": "c" * 64,
            "success": i % 2 == 0, "abort": False, "executed_jerk_rms": 1.5,
            "duration_s": 12.0}  # fmt: skip


def _raw_twin(path: Path, source: Path) -> tuple[sqlite3.Connection, str, list[tuple]]:
    """An empty ledger file like ``source``, a raw connection to it, and source's trial rows."""
    Ledger.init(f"sqlite:///{path}").close()
    src = sqlite3.connect(source)
    cols = [r[1] for r in src.execute("PRAGMA table_info(trials)")]
    rows = src.execute("SELECT * FROM trials ORDER BY id").fetchall()
    ckpts = src.execute("SELECT * FROM checkpoints").fetchall()
    src.close()
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=FULL")
    marks = ", ".join("?" * len(ckpts[0]))
    con.executemany(f"INSERT INTO checkpoints VALUES ({marks})", ckpts)
    sql = f"INSERT INTO trials ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
    return con, sql, rows


def bench_appends(d: Path, n: int, rounds: int = 10) -> tuple[float, float]:
    """Durable appends: ledger API first (its rows are the baseline's), interleaved rounds."""
    per = max(1, n // rounds)
    api_db = d / "api_append.db"
    t_api = t_raw = 0.0
    with Ledger.init(f"sqlite:///{api_db}") as lg:
        lg.append_trial(_record(0))  # registers the checkpoint outside the timing
        con = None
        for r in range(rounds):
            t0 = time.perf_counter()
            for i in range(per):
                lg.append_trial(_record(r * per + i))
            t_api += time.perf_counter() - t0
            if con is None:
                con, sql, _ = _raw_twin(d / "raw_append.db", api_db)
            rows = (
                sqlite3.connect(api_db)
                .execute("SELECT * FROM trials WHERE id > ? ORDER BY id", (1 + r * per,))
                .fetchall()[:per]
            )
            t0 = time.perf_counter()
            for row in rows:
                con.execute("BEGIN IMMEDIATE")
                con.execute(sql, row)
                con.execute("COMMIT")
            t_raw += time.perf_counter() - t0
        con.close()
    return per * rounds / t_api, per * rounds / t_raw


def bench_import(d: Path, n: int) -> tuple[float, float]:
    """Bulk CSV import (validate all, chain, one transaction) vs raw executemany of its rows."""
    path = d / "trials.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for i in range(n):
            w.writerow(["full", "seen", i, "c" * 64, "true" if i % 2 else "false", "false",
                        1.5, 12.0])  # fmt: skip
    api_db = d / "api_import.db"
    with Ledger.init(f"sqlite:///{api_db}") as lg:
        t0 = time.perf_counter()
        import_csv(lg, path)
        api = n / (time.perf_counter() - t0)
        assert lg.verify().ok
    con, sql, rows = _raw_twin(d / "raw_import.db", api_db)
    t0 = time.perf_counter()
    con.execute("BEGIN IMMEDIATE")
    con.executemany(sql, rows)
    con.execute("COMMIT")
    raw = n / (time.perf_counter() - t0)
    con.close()
    return api, raw


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--appends", type=int, default=500)
    ap.add_argument("--rows", type=int, default=100_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        api_a, raw_a = bench_appends(d, args.appends)
        api_i, raw_i = bench_import(d, args.rows)
    print(
        f"durable appends: ledger {api_a:,.0f}/s  raw sqlite3 {raw_a:,.0f}/s  "
        f"ratio {api_a / raw_a:.2f} (target >= 0.50)"
    )
    print(
        f"bulk CSV import: ledger {api_i:,.0f} rows/s  raw executemany {raw_i:,.0f} rows/s  "
        f"ratio {api_i / raw_i:.2f} (target >= 0.25)"
    )


if __name__ == "__main__":
    main()
