"""Verification of a ledger: the file, the hash chains, and the append-only guard.

``verify`` checks, in order: the SQLite file's structure (``PRAGMA integrity_check``); that
the tables are those of the schema version the ledger declares (``structure_problems``: a
forged version number is caught, and a migration refuses to run over it); the trials' chain
from genesis; on PostgreSQL, that no rule or row-level security sits on a record table; the
append-only triggers (their definitions, and, when the ledger is writable, that an UPDATE, a
DELETE and a REPLACE / UPSERT on each immutable table that has rows is refused, inside a
savepoint that is rolled back: verify never changes the file); the trials' quoted head
(``--expect``); the corrections' chain; and the checkpoints' and protocols' chains (which
bind a checkpoint's sha256 to its id, so trials cannot be re-attributed to another policy,
and a locked protocol's text and sha256 to its id), each against its quoted head when one is
given. It reports the first thing that does not hold.

A trial row that reproduces its hash only with a zero metric read as -0.0 is valid
(``chain.signed_zero_match``: SQLite ledgers written before -0.0 was stored as 0.0); the
result lists such trials in ``signed_zero_trials``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy import select
from sqlalchemy.engine import Connection

from mpreg.ledger import schema as S
from mpreg.ledger.chain import (
    GENESIS,
    correction_hash,
    record_hash,
    signed_zero_match,
    trial_hash,
)
from mpreg.ledger.errors import (
    CorruptLedgerError,
    LedgerError,
    UnverifiedLedgerError,
    database_error,
)
from mpreg.ledger.verify_guard import refusal_problems, trigger_problems

if TYPE_CHECKING:
    from mpreg.ledger.store import Ledger

__all__ = [
    "CHAINS", "VerifyResult", "check_at_version", "declared_version", "parse_expect",
    "parse_expected_heads", "refusal_problems", "sqlite_check", "structure_problems",
    "trigger_problems", "verify",
]  # fmt: skip


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of verifying: ok, trial count, head hash, and what failed first.

    ``kind`` names the check that failed: ``file``, ``schema``, ``trials``, ``triggers``,
    ``expect``, ``corrections``, ``checkpoints`` or ``protocols`` (None when ok).
    """

    ok: bool
    count: int
    head: str
    first_bad_id: int | None = None
    message: str = "chain valid"
    kind: str | None = None
    # trials whose hash holds only with a zero metric read as -0.0 (``chain.signed_zero_match``:
    # written to SQLite before -0.0 was stored as 0.0); valid, listed so a reader can see them
    signed_zero_trials: tuple[int, ...] = ()


class _Failed(Exception):
    def __init__(self, kind: str, message: str, first_bad_id: int | None = None) -> None:
        super().__init__(message)
        self.kind, self.message, self.first_bad_id = kind, message, first_bad_id


def sqlite_check(conn: Connection, quick: bool = False, max_errors: int = 5) -> list[str]:
    """SQLite's structural check of the whole file: [] when it passes, else its findings."""
    pragma = "quick_check" if quick else "integrity_check"
    rows = conn.exec_driver_sql(f"PRAGMA {pragma}({int(max_errors)})").fetchall()
    found = [str(r[0]) for r in rows]
    if found == ["ok"]:
        return []
    # one finding per line, without SQLite's "*** in database main ***" headers
    lines = (ln.strip() for f in found for ln in f.splitlines())
    return [ln for ln in lines if ln and not ln.startswith("***")] or found


CHAINS = ("trials", "corrections", "checkpoints", "protocols")
_NOUN = {"trials": "trial", "corrections": "correction", "checkpoints": "checkpoint",
         "protocols": "protocol"}  # fmt: skip
_HEX = re.compile(r"[0-9a-f]{64}")
_EXPECT_FORMS = (
    "COUNT:HASH, COUNT:HASH+COUNT:HASH (trials, then corrections) or KIND COUNT:HASH "
    f"(KIND one of {', '.join(CHAINS)})"
)


def _pair(text: str) -> tuple[int, str]:
    count_s, hash_s = text.split(":", 1)
    count_s, hash_s = count_s.strip(), hash_s.strip().lower()
    if not (count_s.isascii() and count_s.isdigit()) or not _HEX.fullmatch(hash_s):
        raise ValueError
    return int(count_s), hash_s


def parse_expect(expect: str) -> tuple[int, str, tuple[int, str] | None]:
    """``COUNT:HASH`` or ``COUNT:HASH+CCOUNT:CHASH`` (trials, then corrections)."""
    parts = expect.strip().split("+")
    try:
        if len(parts) > 2:
            raise ValueError
        pairs = [_pair(part) for part in parts]
    except ValueError:
        raise LedgerError(
            f"--expect must be COUNT:HASH or COUNT:HASH+COUNT:HASH, got {expect!r}"
        ) from None
    return pairs[0][0], pairs[0][1], (pairs[1] if len(pairs) == 2 else None)


def parse_expected_heads(expect: str | Sequence[str] | None) -> dict[str, tuple[int, str]]:
    """Quoted heads by chain, from one or more texts that ``quoted_head`` or ``head_lines``
    printed: ``COUNT:HASH[+COUNT:HASH]`` (trials[, corrections]) or ``KIND COUNT:HASH`` (also
    ``KIND=COUNT:HASH``). Blank texts are skipped; one chain quoted twice must agree."""
    texts = [expect] if isinstance(expect, str) else list(expect or ())
    out: dict[str, tuple[int, str]] = {}
    for text in texts:
        text = text.strip()
        if not text:
            continue
        kind, sep, rest = text.replace("=", " ", 1).partition(" ")
        found: list[tuple[str, tuple[int, str]]]
        if sep and kind.lower() in CHAINS:
            try:
                found = [(kind.lower(), _pair(rest))]
            except ValueError:
                raise LedgerError(f"--expect must be {_EXPECT_FORMS}, got {text!r}") from None
        elif sep:
            raise LedgerError(f"--expect must be {_EXPECT_FORMS}, got {text!r}")
        else:
            n, h, corr = parse_expect(text)
            found = [("trials", (n, h))] + ([("corrections", corr)] if corr else [])
        for k, pair in found:
            if out.setdefault(k, pair) != pair:
                raise LedgerError(f"--expect quotes two different {k} heads")
    return out


def verify(
    ledger: Ledger, expect: str | Sequence[str] | None = None, batch: int = 20_000
) -> VerifyResult:
    """Verify the ledger (see the module docstring); the first failure, or ok with the head.

    ``expect`` is what ``quoted_head`` printed, ``COUNT:HASH`` (trials) optionally followed
    by ``+COUNT:HASH`` (corrections), or a list of such texts and of ``KIND COUNT:HASH``
    lines as ``head_lines`` prints them (any of trials, corrections, checkpoints,
    protocols). A quoted head is a prefix: the ledger may have grown since, but a chain
    shorter than COUNT, or whose record at COUNT does not carry HASH, has been truncated or
    rewritten (which a rewrite that recomputed every later hash cannot hide).
    """
    exp = parse_expected_heads(expect)
    exp_trials = exp.get("trials")
    state: dict[str, Any] = {"count": 0, "head": GENESIS, "signed_zero": []}
    try:
        with ledger.engine.connect() as conn:
            version = declared_version(conn)
            seen_at_expected = _check_file_and_trials(
                conn, ledger.dialect, version, state, exp_trials[0] if exp_trials else None, batch
            )
        if not ledger.read_only:
            bad = refusal_problems(ledger)
            if bad:
                raise _Failed("triggers", f"append-only triggers do not hold ({bad[0]}): "
                              "records may have been edited")  # fmt: skip
        if exp_trials is not None:
            _check_expected(state["count"], exp_trials[0], exp_trials[1], seen_at_expected)
        with ledger.engine.connect() as conn:
            _check_other_chains(conn, version, exp)
    except _Failed as f:
        return VerifyResult(False, state["count"], state["head"], f.first_bad_id, f.message, f.kind)
    except LedgerError:
        raise
    except Exception as exc:
        err = database_error(exc, ledger.url)
        if isinstance(err, CorruptLedgerError):
            return VerifyResult(
                False, state["count"], state["head"], None,
                f"the database file is damaged: {_cause(exc)}", "file",
            )  # fmt: skip
        if err is None:
            raise
        raise err from exc
    return VerifyResult(
        True, state["count"], state["head"], signed_zero_trials=tuple(state["signed_zero"])
    )


def declared_version(conn: Connection) -> int:
    """The schema version the ledger's metadata declares (``_Failed`` if it has none)."""
    row = conn.execute(
        select(S.ledger_meta.c.value).where(S.ledger_meta.c.key == "schema_version")
    ).first()
    try:
        return int(str(row[0]).strip()) if row else -1
    except ValueError:
        raise _Failed("schema", f"unknown schema version {row[0]!r}") from None


def _check_file_and_trials(
    conn: Connection, dialect: str, version: int, state: dict, exp_count: int | None, batch: int
) -> str | None:
    """The file, the structure against the declared version, the trials' chain and the
    guard's definitions (triggers; rules and row security on PostgreSQL)."""
    if dialect == "sqlite":
        problems = sqlite_check(conn)
        if problems:
            raise _Failed(
                "file", f"the database file is damaged: {problems[0]} (PRAGMA integrity_check)"
            )
    bad = structure_problems(conn, dialect, version)
    if bad:
        raise _Failed("schema", bad[0])
    seen = _verify_trials(conn, state, exp_count, batch)
    bad = trigger_problems(conn, dialect, version)
    if bad:
        raise _Failed("triggers", f"append-only triggers altered ({bad[0]}): records "
                      "may have been edited")  # fmt: skip
    return seen


def _check_other_chains(
    conn: Connection, version: int, exp: dict[str, tuple[int, str]] | None = None
) -> None:
    """The chains a ledger of ``version`` has besides the trials' (corrections from 2,
    checkpoints and protocols from 5), each against its quoted head when given."""
    exp = exp or {}
    if version >= 2:
        _verify_corrections(conn, exp.get("corrections"))
    if version >= 5:
        for table in (S.checkpoints, S.protocols):
            _verify_records(conn, table, exp.get(table.name))


def check_at_version(conn: Connection, version: int, when: str) -> None:
    """Verify, on ``conn``, a ledger as a ledger of schema ``version`` (what it declares):
    what a migration needs of its input and its output; ``UnverifiedLedgerError`` if not."""
    state: dict[str, Any] = {"count": 0, "head": GENESIS, "signed_zero": []}
    try:
        _check_file_and_trials(conn, conn.dialect.name, version, state, None, 20_000)
        _check_other_chains(conn, version)
    except _Failed as f:
        raise UnverifiedLedgerError(
            f"the ledger does not verify as schema version {version} {when}: {f.message}; "
            "nothing was migrated (compare it with a backup, an export or a quoted head)"
        ) from None


# ------------------------------------------------------------------- structure vs version
def structure_problems(conn: Connection, dialect: str, version: int) -> list[str]:
    """Where the tables disagree with the declared schema ``version`` ([] when they match):
    each version that added a table or column is told apart by it (2: the corrections'
    chain columns; 3, PostgreSQL only: 64-bit seeds; 4: slot_claims; 5: the checkpoints'
    and protocols' chain columns; 6, SQLite only: the INSERT guards; 7: training_claims)."""
    from sqlalchemy import BigInteger, inspect

    insp = inspect(conn)
    tables = set(insp.get_table_names())
    missing = [t for t in ("ledger_meta", *S.tables_at(version)) if t not in tables]
    if missing:
        return [f"table {missing[0]} is missing"]

    def cols(name: str) -> dict[str, Any]:
        return {c["name"]: c for c in insp.get_columns(name)} if name in tables else {}

    features = {
        2: "hash" in cols("corrections"),
        4: "slot_claims" in tables,
        5: "hash" in cols("checkpoints") or "hash" in cols("protocols"),
        7: "training_claims" in tables,
    }
    if dialect == "postgresql":
        features[3] = isinstance(cols("trials")["seed"]["type"], BigInteger)
    else:
        features[6] = any(
            str(r[0]).endswith("_no_replace")
            for r in conn.exec_driver_sql(
                "SELECT name FROM sqlite_master WHERE type = 'trigger'"
            )
        )  # fmt: skip
    if version < 1 or version > S.SCHEMA_VERSION:
        return [f"unknown schema version {version}"]
    for v in sorted(features):
        if features[v] != (version >= v):
            built = f"version {v} or later" if features[v] else f"a version before {v}"
            return [
                f"the ledger declares schema version {version} but its tables are those of "
                f"{built}: its version number was altered"
            ]
    return []


def _cause(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc
    text = str(orig).strip().splitlines()
    return text[0] if text else type(orig).__name__


def _rows(conn: Connection, table: Any, batch: int) -> Iterator[Any]:
    last = None
    while True:
        stmt = select(table).order_by(table.c.id).limit(batch)
        if last is not None:
            stmt = stmt.where(table.c.id > last)
        rows = conn.execute(stmt).fetchall()
        if not rows:
            return
        yield from rows
        last = rows[-1]._mapping["id"]


def _verify_trials(conn: Connection, state: dict, exp_count: int | None, batch: int) -> str | None:
    """Recompute the trials' chain; returns the hash found at ``exp_count`` (if reached)."""
    prev, n, expected_id = GENESIS, 0, 1
    at_expected = GENESIS if exp_count == 0 else None
    for r in _rows(conn, S.trials, batch):
        m = r._mapping
        rid = int(m["id"])
        if rid != expected_id:
            raise _Failed(
                "trials", f"trial {expected_id} is missing (next id is {rid})", expected_id
            )
        if m["prev_hash"] != prev:
            raise _Failed("trials", f"trial {rid}: previous-hash link broken", rid)
        h = trial_hash(prev, m)
        if h != m["hash"]:
            if not signed_zero_match(prev, m, m["hash"]):
                raise _Failed("trials", f"trial {rid}: content does not match its hash", rid)
            h = m["hash"]
            state["signed_zero"].append(rid)
        prev, n, expected_id = h, n + 1, rid + 1
        state["count"], state["head"] = n, prev
        if exp_count is not None and n == exp_count:
            at_expected = h
    return at_expected


def _check_expected(
    n: int, exp_count: int, exp_hash: str, seen: str | None, kind: str = "trials"
) -> None:
    """The chain of ``kind`` (``n`` records, hash ``seen`` at record ``exp_count``) against a
    quoted head: it must reach ``exp_count`` and carry ``exp_hash`` there."""
    bad_id = kind == "trials"
    if n < exp_count:
        raise _Failed(
            "expect", f"ledger has {n} {kind}, expected at least {exp_count}: truncated",
            n + 1 if bad_id else None,
        )  # fmt: skip
    if seen != exp_hash:
        where = f"{_NOUN[kind]} {exp_count}" if exp_count else f"the empty {kind} chain"
        raise _Failed(
            "expect", f"{where} does not carry the expected head hash",
            exp_count if bad_id and exp_count else None,
        )  # fmt: skip


def _verify_corrections(conn: Connection, expect: tuple[int, str] | None) -> None:
    """Recompute the corrections' chain (each link also covers its trial's hash)."""
    c, t = S.corrections, S.trials
    rows = conn.execute(
        select(c, t.c.hash.label("trial_hash"))
        .select_from(c.outerjoin(t, t.c.id == c.c.trial_id))
        .order_by(c.c.id)
    ).fetchall()  # fmt: skip
    prev = GENESIS
    at_expected = GENESIS if expect is not None and expect[0] == 0 else None
    for i, r in enumerate(rows, start=1):
        m = r._mapping
        cid = int(m["id"])
        if cid != i:
            raise _Failed("corrections", f"correction {i} is missing (next id is {cid})")
        if m["prev_hash"] != prev:
            raise _Failed("corrections", f"correction {cid}: previous-hash link broken")
        if m["trial_hash"] is None:
            raise _Failed(
                "corrections",
                f"correction {cid}: the trial it corrects ({m['trial_id']}) is missing",
            )
        h = correction_hash(prev, m, m["trial_hash"])
        if h != m["hash"]:
            raise _Failed("corrections", f"correction {cid}: content does not match its hash")
        prev = h
        if expect is not None and i == expect[0]:
            at_expected = h
    if expect is not None:
        _check_expected(len(rows), expect[0], expect[1], at_expected, "corrections")


def _verify_records(conn: Connection, table: Any, expect: tuple[int, str] | None = None) -> None:
    """Recompute a checkpoints' or protocols' chain (id, identity and content of each row),
    then hold it against its quoted head (``expect``: count and hash), if one is given."""
    kind = table.name
    name = _NOUN[kind]
    prev, n = GENESIS, 0
    at_expected = GENESIS if expect is not None and expect[0] == 0 else None
    for i, r in enumerate(_rows(conn, table, 5_000), start=1):
        m = r._mapping
        rid = int(m["id"])
        if rid != i:
            raise _Failed(kind, f"{name} {i} is missing (next id is {rid})")
        if m["prev_hash"] != prev:
            raise _Failed(kind, f"{name} {rid}: previous-hash link broken")
        h = record_hash(kind, prev, m)
        if h != m["hash"]:
            raise _Failed(
                kind, f"{name} {rid}: content (sha256 {m['sha256'][:12]}) does not match its hash"
            )
        prev, n = h, i
        if expect is not None and i == expect[0]:
            at_expected = h
    if expect is not None:
        _check_expected(n, expect[0], expect[1], at_expected, kind)
