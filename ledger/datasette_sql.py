"""The SQL that `mpreg serve` (`mpreg.analysis.browse`) needs from a SQLite ledger file, in the
ledger room: the tables and views with their columns, a copy without chosen columns (the
blinded copy), and the canned queries Datasette offers over ``trials_effective``.

Every read opens the file read-only and immutable (no locks, no journal, nothing written).
"""

from __future__ import annotations

import sqlite3
from collections.abc import Container, Mapping
from pathlib import Path

from mpreg.ledger.errors import MpregError


def _ro(path: Path) -> sqlite3.Connection:
    """The ledger file, read-only and immutable (no locks, no journal, nothing written)."""
    return sqlite3.connect(f"file:{path.resolve()}?mode=ro&immutable=1", uri=True)


def copy_without(
    src: Path, dest: Path, known: Container[str], hidden: Mapping[str, set[str]]
) -> list[str]:
    """Write ``dest``: every table of ``src`` named in ``known``, without its ``hidden``
    columns and without views (a table not in ``known`` might hold outcomes: left out).
    Returns what was left out (``table.column``, or a whole table)."""
    if dest.exists():
        raise MpregError(f"{dest} exists")
    left_out: list[str] = []
    con = sqlite3.connect(dest)
    try:
        con.execute(f"ATTACH DATABASE 'file:{src.resolve()}?mode=ro&immutable=1' AS src")
        tables = [r[0] for r in con.execute(
            "SELECT name FROM src.sqlite_master WHERE type = 'table' AND name NOT LIKE "
            "'sqlite_%' ORDER BY name")]  # fmt: skip
        for t in tables:
            cols = [r[1] for r in con.execute(f'PRAGMA src.table_info("{t}")')]
            if t not in known:  # a newer schema's table: it might hold outcomes
                left_out.append(f"{t} (whole table)")
                continue
            hide = hidden.get(t, set())
            keep = [c for c in cols if c not in hide]
            left_out += [f"{t}.{c}" for c in cols if c in hide]
            sel = ", ".join(f'"{c}"' for c in keep)
            con.execute(f'CREATE TABLE main."{t}" AS SELECT {sel} FROM src."{t}"')
        con.commit()
        con.execute("DETACH DATABASE src")
    finally:
        con.close()
    return left_out


def tables(path: Path) -> dict[str, list[str]]:
    """Tables and views of a SQLite file with their columns."""
    con = _ro(path)
    try:
        names = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type IN ('table', 'view') AND name NOT LIKE "
            "'sqlite_%' ORDER BY name")]  # fmt: skip
        return {n: [r[1] for r in con.execute(f'PRAGMA table_info("{n}")')] for n in names}
    finally:
        con.close()


def canned_queries(where: str) -> dict[str, dict[str, str]]:
    """Datasette canned queries: the analysed effective trials and their rates (``where``:
    `mpreg.ledger.readout.scope_where`, the analysis scope's predicate)."""
    base = f"SELECT * FROM trials_effective\n  WHERE excluded = 0\n  AND ({where})"
    rate = ("COUNT(*) AS trials, SUM(effective_success) AS successes,\n"
            "  ROUND(1.0 * SUM(effective_success) / COUNT(*), 4) AS success_rate")  # fmt: skip
    return {
        "effective_trials": {
            "title": "Analysed trials, corrections applied",
            "description": "The trials the report analyses (the locked protocol's scope, "
            "rehearsals never), excluded ones left out, relabels applied.",
            "sql": f"SELECT id, setting, condition, seed, checkpoint_id, runner, success,\n"
            f"  effective_success, aborted, abort_reason, phase_reached, protocol_id, slot_id,\n"
            f"  recorded_at\nFROM ({base})\nORDER BY id",
        },
        "per_setting_rates": {
            "title": "Success rate per setting",
            "description": "Successes / trials per setting over the analysed trials (the "
            "report's per-setting counts; intervals are in the report).",
            "sql": f"SELECT setting, {rate}\nFROM ({base})\nGROUP BY setting ORDER BY setting",
        },
        "per_setting_condition_rates": {
            "title": "Success rate per setting and condition",
            "description": "Successes / trials per setting x condition cell.",
            "sql": f"SELECT setting, condition, {rate}\nFROM ({base})\n"
            "GROUP BY setting, condition ORDER BY setting, condition",
        },
        "per_run_rates": {
            "title": "Success rate per training run",
            "description": "Successes / trials per checkpoint (setting x training seed): the "
            "unit of the between-run question.",
            "sql": f"SELECT t.setting, c.training_seed, c.id AS checkpoint_id,\n"
            f"  substr(c.sha256, 1, 12) AS checkpoint, COUNT(*) AS trials,\n"
            f"  SUM(t.effective_success) AS successes,\n"
            f"  ROUND(1.0 * SUM(t.effective_success) / COUNT(*), 4) AS success_rate\n"
            f"FROM ({base}) AS t\nJOIN checkpoints AS c ON c.id = t.checkpoint_id\n"
            f"GROUP BY t.setting, c.training_seed, c.id ORDER BY t.setting, c.training_seed",
        },
    }
