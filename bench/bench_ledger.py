"""Ledger throughput against raw sqlite3 on the same machine, in one run.

Durable single-trial appends through the ledger API vs. raw single-row commits with the
same pragmas (WAL, synchronous=FULL); bulk CSV import vs. raw executemany of the same rows.
Prints rates and ratios (targets: appends >= 0.5x raw, import >= 0.25x raw).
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


def _raw_ledger_table(path: Path) -> sqlite3.Connection:
    """A raw sqlite3 connection to an identical, freshly initialised ledger file."""
    Ledger.init(f"sqlite:///{path}").close()
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=FULL")
    con.execute(
        "INSERT INTO checkpoints (id, sha256, setting, external, registered_at) "
        "VALUES (1, ?, 'full', 1, 'now')",
        ("c" * 64,),
    )
    return con


RAW_COLS = (
    "id, setting, condition, seed, checkpoint_id, runner, success, aborted, "
    "executed_jerk_rms, duration_s, software_version, recorded_at, prev_hash, hash"
)


def _raw_row(i: int) -> tuple:
    return (
        i + 1,
        "full",
        "seen",
        i,
        1,
        "import",
        i % 2,
        0,
        1.5,
        12.0,
        "0.1.0",
        "now",
        "0" * 64,
        "0" * 64,
    )


def bench_appends(d: Path, n: int, rounds: int = 10) -> tuple[float, float]:
    """Interleave rounds of raw and API appends so machine noise hits both alike."""
    con = _raw_ledger_table(d / "raw_append.db")
    sql = f"INSERT INTO trials ({RAW_COLS}) VALUES ({', '.join('?' * 14)})"
    per = max(1, n // rounds)
    t_raw = t_api = 0.0
    i_raw = 0
    with Ledger.init(f"sqlite:///{d / 'api_append.db'}") as lg:
        for r in range(rounds):
            t0 = time.perf_counter()
            for _ in range(per):
                con.execute("BEGIN IMMEDIATE")
                con.execute(sql, _raw_row(i_raw))
                con.execute("COMMIT")
                i_raw += 1
            t_raw += time.perf_counter() - t0
            t0 = time.perf_counter()
            for i in range(per):
                lg.append_trial(
                    {
                        "setting": "full",
                        "condition": "seen",
                        "seed": r * per + i,
                        "checkpoint": "c" * 64,
                        "success": i % 2 == 0,
                        "abort": False,
                        "executed_jerk_rms": 1.5,
                        "duration_s": 12.0,
                    }
                )
            t_api += time.perf_counter() - t0
    con.close()
    return per * rounds / t_api, per * rounds / t_raw


def bench_import(d: Path, n: int) -> tuple[float, float]:
    path = d / "trials.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "setting",
                "condition",
                "seed",
                "checkpoint",
                "success",
                "abort",
                "executed_jerk_rms",
                "duration_s",
            ]
        )
        for i in range(n):
            w.writerow(
                ["full", "seen", i, "c" * 64, "true" if i % 2 else "false", "false", 1.5, 12.0]
            )
    # raw baseline: executemany of the same rows into an identical ledger table
    con = _raw_ledger_table(d / "raw_import.db")
    rows = [_raw_row(i) for i in range(n)]
    t0 = time.perf_counter()
    con.execute("BEGIN IMMEDIATE")
    con.executemany(f"INSERT INTO trials ({RAW_COLS}) VALUES ({', '.join('?' * 14)})", rows)
    con.execute("COMMIT")
    raw = n / (time.perf_counter() - t0)
    con.close()
    with Ledger.init(f"sqlite:///{d / 'api_import.db'}") as lg:
        t0 = time.perf_counter()
        import_csv(lg, path)
        api = n / (time.perf_counter() - t0)
        assert lg.verify().ok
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
        f"bulk CSV import: ledger {api_i:,.0f} rows/s  "
        f"raw executemany (same table) {raw_i:,.0f} rows/s  "
        f"ratio {api_i / raw_i:.2f} (target >= 0.25)"
    )


if __name__ == "__main__":
    main()
