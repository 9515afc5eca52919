"""The Ledger API: open by URL, append trials durably, correct them, verify the chain.

Every write is one transaction committed before the call returns. Writers serialise on the
chain head (SQLite: ``BEGIN IMMEDIATE``; PostgreSQL: a transaction-scoped advisory lock), so
any number of processes may append at once and the chain stays a single valid sequence.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from operator import itemgetter
from typing import Any

from sqlalchemy import inspect, select, text
from sqlalchemy.engine import Connection, Engine

from mpreg.ledger import checkpoint_records, readout, writes
from mpreg.ledger import schema as S
from mpreg.ledger import slot_claims as _slots
from mpreg.ledger.chain import GENESIS, correction_hash, trial_hash
from mpreg.ledger.clock import utcnow  # one place: ledger.clock (re-exported)
from mpreg.ledger.engine import WRITE_OPTION, make_engine
from mpreg.ledger.errors import (
    CorruptLedgerError,
    LedgerError,
    NotFoundError,
    OutdatedLedgerError,
    ReadOnlyLedgerError,
    database_error,
    display_url,
)
from mpreg.ledger.records import (  # noqa: F401  (normalise_time: re-exported)
    InvalidRecordError,
    Vocabulary,
    check_row,
    normalise_time,
    to_int,
    validate_correction,
    validate_protocol,
    validate_trial,
)
from mpreg.ledger.url import LedgerURL
from mpreg.ledger.verify import VerifyResult
from mpreg.ledger.version import software_version  # one place: ledger.version
from mpreg.ledger.vocabulary import CONDITIONS, SETTINGS

_PG_LOCK_KEY = 0x6D70726567  # "mpreg"
REHEARSAL_META = "rehearsal_ledger"  # ledger_meta key of a rehearsal's scratch ledger
REHEARSAL_RUNNER = readout.REHEARSAL_RUNNER
CORRECTION_ACTIONS = ("exclude", "relabel")
_TRIAL_COLUMNS = tuple(c.name for c in S.trials.columns)
_STATE_SQL = (
    "SELECT (SELECT id FROM trials ORDER BY id DESC LIMIT 1), "
    "(SELECT hash FROM trials ORDER BY id DESC LIMIT 1), "
    "(SELECT settings_json FROM protocols ORDER BY id DESC LIMIT 1), "
    "(SELECT conditions_json FROM protocols ORDER BY id DESC LIMIT 1), "
    f"(SELECT value FROM ledger_meta WHERE key = '{REHEARSAL_META}')"
)


class Ledger:
    """An open ledger. Use ``Ledger.open(url)`` (or ``Ledger.init(url)`` to create one)."""

    def __init__(self, engine: Engine, url: str, read_only: bool = False) -> None:
        self.engine = engine
        self.url = url
        self.location = LedgerURL(url, engine.url)  # `open` sets the value it parsed
        self.dialect = engine.dialect.name
        self.read_only = read_only
        self._checked_for_writes = False
        self.upgraded_from: int | None = None
        # Checkpoints are immutable once registered, so (ref, setting) -> id is safe to cache.
        self._ckpt_ids: dict[tuple[str, str], int] = {}

    # ------------------------------------------------------------------ opening
    @classmethod
    def init(cls, url: str | None = None, rehearsal: bool = False) -> Ledger:
        """Create a new ledger at ``url`` (or open it if it already is a current ledger).

        ``rehearsal``: a scratch ledger for ``mpreg rehearse`` (its metadata says so), the only
        kind whose slots a ``runner = "rehearsal"`` trial may occupy."""
        lg = cls.open(url, create=True)
        # only an empty ledger becomes a scratch ledger (a study's is never relabelled)
        if rehearsal and not lg.is_rehearsal_ledger() and not lg.count() and not lg.protocols():
            with lg._write() as conn:
                conn.execute(S.ledger_meta.insert().values(key=REHEARSAL_META, value="true"))
        return lg

    def is_rehearsal_ledger(self) -> bool:
        """Whether this is a rehearsal's scratch ledger (``init(rehearsal=True)``)."""
        return self.meta().get(REHEARSAL_META) == "true"

    @classmethod
    def open_for_reading(cls, url: str | None = None, verify: bool = False) -> Ledger:
        """Open for a read command: read-only, so a ledger on a read-only medium can be read.
        ``verify``: writable where the ledger can be written (``verify`` then also tries the
        append-only guard), else read-only."""
        if not verify:
            return cls.open(url, read_only=True)
        try:
            return cls.open(url)
        except (ReadOnlyLedgerError, OutdatedLedgerError):
            return cls.open(url, read_only=True)

    @classmethod
    def upgrade(cls, url: str | None = None) -> tuple[int, int]:
        """Migrate an older ledger to this mpreg's schema version, explicitly: its input must
        verify at the version it declares, its output at the new one, all in one serialised
        transaction (``migrations.migrate``); returns (version found, version now)."""
        with cls.open(url, _upgrade=True) as lg:
            return lg.upgraded_from, int(lg.meta()["schema_version"])

    @classmethod
    def open(
        cls, url: str | None = None, create: bool = False, read_only: bool = False,
        _upgrade: bool = False,
    ) -> Ledger:  # fmt: skip
        """Open a ledger, checking its schema version; opening never migrates the file.

        ``read_only`` (for read commands) never writes, so a ledger on a read-only medium can
        be read and verified; an older SQLite ledger opened so is read through a migrated
        in-memory copy (its input verified first), leaving the file as it is. An older ledger
        opened for writing is refused (``OutdatedLedgerError``): ``Ledger.upgrade`` first.
        """
        loc = LedgerURL.of(url)  # resolved and parsed once for this open
        url, path = loc.raw, loc.path
        if path is not None:
            if not path.exists() and not create:
                raise NotFoundError(f"no ledger at {path} (create one with `mpreg ledger init`)")
            if create and not path.parent.exists():
                raise NotFoundError(f"cannot create ledger at {path}: directory does not exist")
        read_only = read_only and not create and not _upgrade
        if path is not None and not read_only and path.exists():
            unwritable = _unwritable(path)
            if unwritable:
                raise ReadOnlyLedgerError(
                    f"ledger {path} {unwritable}: writing needs write access to the file and "
                    "its folder (read commands work without it)"
                )
        engine = make_engine(loc, read_only=read_only)
        ledger = cls(engine, url, read_only=read_only)
        ledger.location = loc
        try:
            ledger._check_schema(create, _upgrade)
        except LedgerError:
            ledger.engine.dispose()
            raise
        except Exception as exc:
            ledger.engine.dispose()
            err = database_error(exc, url, opening=True)
            if err is None:
                raise
            raise err from exc
        return ledger

    @staticmethod
    def now() -> str:
        """The ledger's clock (``ledger.clock.utcnow``, through this module's name, so one
        patch pins every write's time): what each write stamps its rows with."""
        return utcnow()

    @property
    def shown_url(self) -> str:
        """The ledger's URL as messages and reports show it (any password masked)."""
        return self.location.display

    def close(self) -> None:
        """Release the engine's connections."""
        self.engine.dispose()

    def __enter__(self) -> Ledger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_schema(self, create: bool, upgrade: bool = False) -> None:
        names = set(inspect(self.engine).get_table_names())
        if "ledger_meta" not in names:
            if names:
                raise LedgerError(f"{display_url(self.url)} is a database but not an mpreg ledger")
            if not create:
                raise LedgerError(
                    f"{display_url(self.url)} is not an mpreg ledger (run `mpreg ledger init`)"
                )
            self._create()
            return
        with self.engine.connect() as conn:
            row = conn.execute(
                select(S.ledger_meta.c.value).where(S.ledger_meta.c.key == "schema_version")
            ).first()
        try:
            found = int(row[0]) if row else None
        except ValueError:
            found = None
        if found is None:
            raise LedgerError(f"{display_url(self.url)}: ledger has an unknown schema version")
        if found > S.SCHEMA_VERSION:
            raise LedgerError(
                f"{display_url(self.url)}: ledger schema version {found} is newer than this "
                f"mpreg supports ({S.SCHEMA_VERSION}); upgrade mpreg"
            )
        self.upgraded_from = found
        if found < S.SCHEMA_VERSION:
            from mpreg.ledger.migrations import migrated_copy
            from mpreg.ledger.migrations import upgrade as upgrade_engine

            if self.read_only:
                self.engine = migrated_copy(self.engine, self.url, found)
            elif upgrade:
                self.upgraded_from = upgrade_engine(self.engine, found)[0]
            else:
                raise OutdatedLedgerError(
                    f"{display_url(self.url)}: ledger schema version {found} is older than this "
                    f"mpreg writes ({S.SCHEMA_VERSION}): run `mpreg ledger upgrade --ledger "
                    f"{display_url(self.url)}` first (it verifies the ledger, then migrates it; "
                    "read commands work without it)"
                )

    def _create(self) -> None:
        self.upgraded_from = S.SCHEMA_VERSION
        with self.engine.begin() as conn:
            S.metadata.create_all(conn)
            conn.exec_driver_sql(S.EFFECTIVE_VIEW_SQL)
            triggers = (
                S.sqlite_trigger_sql() if self.dialect == "sqlite" else S.postgres_trigger_sql()
            )
            for sql in triggers:
                # psycopg reads '%' as a placeholder even without parameters
                conn.exec_driver_sql(sql.replace("%", "%%") if self.dialect != "sqlite" else sql)
            conn.execute(
                S.ledger_meta.insert(),
                [
                    {"key": "schema_version", "value": str(S.SCHEMA_VERSION)},
                    {"key": "created_at", "value": utcnow()},
                    {"key": "created_by", "value": software_version()},
                ],
            )

    @contextmanager
    def _write(self) -> Iterator[Connection]:
        """One serialised write transaction, committed on exit (or rolled back whole).

        Refused on a read-only ledger, and on a SQLite file that fails ``PRAGMA quick_check``
        (checked before this ledger's first write); driver errors become typed ledger errors.
        """
        if self.read_only:
            raise ReadOnlyLedgerError(f"ledger {display_url(self.url)} was opened read-only")
        try:
            if not self._checked_for_writes:
                self._check_before_writes()
            with (
                self.engine.connect() as conn,
                conn.execution_options(**{WRITE_OPTION: True}).begin(),
            ):
                if self.dialect == "postgresql":
                    conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
                yield conn
        except LedgerError:
            raise
        except Exception as exc:
            err = database_error(exc, self.url)
            if err is None:
                raise
            raise err from exc

    def _check_before_writes(self) -> None:
        """Refuse to write into a SQLite file that fails its structural check."""
        if self.dialect == "sqlite":
            from mpreg.ledger.verify import sqlite_check

            with self.engine.connect() as conn:
                problems = sqlite_check(conn, quick=True)
            if problems:
                raise CorruptLedgerError(
                    f"ledger {display_url(self.url)}: the database file is damaged "
                    f"({problems[0]}); writes are refused: restore it from a backup and run "
                    "`mpreg ledger verify`"
                )
        self._checked_for_writes = True

    _next_id = staticmethod(writes.next_id)

    # ------------------------------------------------------------- vocabulary
    def vocabulary(self, conn: Connection | None = None) -> Vocabulary:
        """Valid names: the latest locked protocol's, else the canonical ones."""
        stmt = (
            select(S.protocols.c.settings_json, S.protocols.c.conditions_json)
            .order_by(S.protocols.c.id.desc())
            .limit(1)
        )
        if conn is not None:
            row = conn.execute(stmt).first()
        else:
            with self.engine.connect() as c:
                row = c.execute(stmt).first()
        return self._vocab_from(*row) if row is not None else self._vocab_from(None, None)

    @staticmethod
    @functools.lru_cache(maxsize=32)
    def _vocab_from(settings_json: str | None, conditions_json: str | None) -> Vocabulary:
        """The vocabulary of a protocol's stored name lists (canonical names without one)."""
        if settings_json is None:
            return Vocabulary(tuple(SETTINGS), CONDITIONS)
        return Vocabulary(tuple(json.loads(settings_json)), tuple(json.loads(conditions_json)))

    # ------------------------------------------------------------ checkpoints
    register_checkpoint = checkpoint_records.register_checkpoint
    _register_checkpoint = checkpoint_records.register_row
    checkpoint = checkpoint_records.checkpoint
    _find_checkpoint = staticmethod(checkpoint_records.find_checkpoint)
    checkpoints = checkpoint_records.checkpoints
    _resolve_checkpoint = checkpoint_records.resolve_checkpoint

    # ----------------------------------------------------------------- trials
    def validate_trial(self, record: Mapping[str, Any], vocab: Vocabulary) -> dict[str, Any]:
        """Check and normalise one trial record (``records.validate_trial``, which holds the
        rules and the schema's limits); raises LedgerError naming the bad field."""
        return validate_trial(record, vocab, software_version())

    def append_trial(self, record: Mapping[str, Any]) -> dict[str, Any]:
        """Validate and append one trial in its own durable transaction; returns id and hash."""
        return self.append_trials([record])[0]

    def append_trials(self, records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
        """Validate all records, then append them in one transaction: all or none."""
        with self._write() as conn:
            # one round trip for the chain head and the names in force
            cur = conn.connection.driver_connection.cursor()
            cur.execute(_STATE_SQL)
            head_id, head_hash, settings_json, conditions_json, scratch = cur.fetchone()
            vocab = self._vocab_from(settings_json, conditions_json)
            version = software_version()
            clean = []
            for i, r in enumerate(records):
                try:
                    clean.append(validate_trial(r, vocab, version))
                    if (clean[-1]["runner"] == REHEARSAL_RUNNER and clean[-1]["slot_id"]
                            is not None and scratch != "true"):  # fmt: skip
                        raise LedgerError(
                            "a rehearsal trial cannot take a study slot (runner rehearsal, "
                            f"slot {clean[-1]['slot_id']}): rehearse with `mpreg rehearse`, which "
                            "logs into a scratch ledger"
                        )
                except LedgerError as exc:
                    where = f"row {i + 1}: " if len(records) > 1 else ""
                    raise InvalidRecordError(f"{where}{exc}", row=i + 1) from None
            head = (int(head_id), head_hash) if head_id is not None else None
            added, resolved = self._insert_trials(conn, clean, head)
        # cache checkpoint ids only once the transaction that may have registered them commits
        self._ckpt_ids.update(resolved)
        return added

    def _insert_trials(
        self, conn: Connection, clean: list[dict[str, Any]], head: tuple[int, str] | None = ...
    ) -> tuple[list[dict[str, Any]], dict[tuple[str, str], int]]:
        """Chain and insert validated records after ``head`` (read now if not given); returns
        them and the checkpoint ids resolved."""
        resolved: dict[tuple[str, str], int] = {}
        if head is ...:
            head = conn.execute(
                select(S.trials.c.id, S.trials.c.hash).order_by(S.trials.c.id.desc()).limit(1)
            ).first()
        next_id, prev = (int(head[0]) + 1, head[1]) if head else (1, GENESIS)
        rows = []
        first: tuple[int, str] | None = None
        now = utcnow()
        hashed = itemgetter(*S.HASHED_COLUMNS)
        for rec in clean:
            key = (rec.pop("_checkpoint_ref"), rec["setting"])
            cached = self._ckpt_ids.get(key) or resolved.get(key)
            if cached is None:
                rec["_checkpoint_ref"] = key[0]
                cached = resolved[key] = self._resolve_checkpoint(conn, rec)
            rec["checkpoint_id"] = cached
            rec["id"] = next_id
            if first is None:
                first = (next_id, prev)
            rec["recorded_at"] = now
            values = hashed(rec)
            rec["prev_hash"] = prev
            rec["hash"] = h = trial_hash(prev, values)
            rows.append((*values, prev, h))
            prev = h
            next_id += 1
        if rows:
            mark = "?" if self.engine.dialect.paramstyle == "qmark" else "%s"
            sql = (
                f"INSERT INTO trials ({', '.join(_TRIAL_COLUMNS)}) "
                f"VALUES ({', '.join([mark] * len(_TRIAL_COLUMNS))})"
            )
            # straight to the driver: this is the hot path of every logged trial
            conn.connection.driver_connection.cursor().executemany(sql, rows)
            writes.confirm_trials(conn, first, [r[-1] for r in rows], self.url)
        added = [{"id": r["id"], "hash": r["hash"], "slot_id": r["slot_id"]} for r in clean]
        return added, resolved

    # ------------------------------------------------ reads (``ledger.readout``)
    def trials(
        self,
        setting: str | None = None,
        condition: str | None = None,
        runner: str | None = None,
        protocol_id: int | None = None,
        include_excluded: bool = True,
        limit: int | None = None,
    ) -> list[dict[str, Any]]:
        """Trials with corrections applied (``excluded``, ``effective_success``), by id."""
        return readout.trials(
            self, setting, condition, runner, protocol_id, include_excluded, limit
        )

    def summary(self) -> list[dict[str, Any]]:
        """Per-setting counts (corrections applied), aggregated in SQL, Table I order."""
        return readout.summary(self)

    def summary_mix(self) -> dict[str, int]:
        """What ``summary`` counts that is not study evidence: rehearsal trials, trials in no
        slot (off-schedule), and trials in a slot (scheduled)."""
        return readout.summary_mix(self)

    def count(self) -> int:
        """Number of trials recorded (corrections do not change it)."""
        return readout.count(self)

    # ------------------------------------------------------------ corrections
    def correct(
        self,
        trial_id: int,
        action: str,
        reason: str,
        operator: str,
        new_success: bool | None = None,
    ) -> int:
        """Append a correction (exclude, or relabel the outcome) naming who and why; a trial
        already excluded cannot be excluded again."""
        fields = validate_correction(
            trial_id, action, reason, operator, new_success, CORRECTION_ACTIONS
        )
        trial_id, new_success = fields["trial_id"], fields["new_success"]
        with self._write() as conn:
            trial = conn.execute(
                select(S.trials.c.id, S.trials.c.aborted, S.trials.c.hash)
                .where(S.trials.c.id == trial_id)
            ).first()  # fmt: skip
            if trial is None:
                raise LedgerError(f"no trial with id {trial_id}")
            if action == "relabel" and new_success and trial[1]:
                raise LedgerError(f"trial {trial_id} aborted; an aborted trial cannot succeed")
            if action == "exclude":
                done = conn.execute(
                    select(S.corrections.c.id).where(S.corrections.c.trial_id == trial_id)
                    .where(S.corrections.c.action == "exclude").limit(1)
                ).first()  # fmt: skip
                if done is not None:
                    raise LedgerError(
                        f"trial {trial_id} is already excluded (correction {done[0]})"
                    )
            new_id = self._next_id(conn, S.corrections)
            last = conn.execute(
                select(S.corrections.c.hash).order_by(S.corrections.c.id.desc()).limit(1)
            ).first()
            prev = last[0] if last is not None and last[0] else GENESIS
            row = {
                "id": new_id, "trial_id": trial_id, "action": action,
                "new_success": new_success, "operator": fields["operator"],
                "reason": fields["reason"], "created_at": utcnow(),
            }  # fmt: skip
            h = correction_hash(prev, row, trial[2])
            conn.execute(S.corrections.insert().values(**row, prev_hash=prev, hash=h))
            writes.confirm(conn, S.corrections, new_id, [h], self.url)
        return new_id

    def corrections(self) -> list[dict[str, Any]]:
        """All corrections, oldest first."""
        return readout.corrections(self)

    # -------------------------------------------------------------- integrity
    head = readout.head
    corrections_head = readout.corrections_head
    quoted_head = readout.quoted_head
    heads = readout.heads
    head_lines = readout.head_lines

    def verify(
        self, expect: str | Sequence[str] | None = None, batch: int = 20_000
    ) -> VerifyResult:
        """Verify the file, every hash chain and the append-only guard (``ledger.verify``);
        ``expect``: quoted heads (what ``quoted_head`` or ``head_lines`` printed: one text or
        several), each a prefix the chain must still carry (truncation, rewrites)."""
        from mpreg.ledger.verify import verify

        return verify(self, expect=expect, batch=batch)

    # ---------------------------------------------------- protocols and slots
    def lock_protocol(
        self,
        text_: str,
        sha256: str,
        title: str,
        version: str,
        settings: Sequence[str],
        conditions: Sequence[str],
        amends_id: int | None = None,
        amendment_reason: str | None = None,
    ) -> int:
        """Store a protocol's canonical text and hash with the UTC lock time; immutable."""
        validate_protocol(title, version, sha256, text_, settings, conditions, amendment_reason)
        with self._write() as conn:
            dup = conn.execute(
                select(S.protocols.c.id).where(S.protocols.c.sha256 == sha256)
            ).first()
            if dup is not None:
                raise LedgerError(f"protocol {sha256[:12]} is already locked (id {dup[0]})")
            new_id = self._next_id(conn, S.protocols)
            row = {
                "id": new_id, "title": title, "version": version, "sha256": sha256,
                "text": text_, "settings_json": json.dumps(list(settings)),
                "conditions_json": json.dumps(list(conditions)), "locked_at": utcnow(),
                "amends_id": amends_id, "amendment_reason": amendment_reason,
            }  # fmt: skip
            chained = writes.chained(conn, S.protocols, row)
            conn.execute(S.protocols.insert().values(**row, **chained))
            writes.confirm(conn, S.protocols, new_id, [chained["hash"]], self.url)
        return new_id

    def protocols(self) -> list[dict[str, Any]]:
        """Locked protocols, oldest first."""
        with self.engine.connect() as conn:
            rows = conn.execute(select(S.protocols).order_by(S.protocols.c.id)).fetchall()
        return [dict(r._mapping) for r in rows]

    def latest_protocol(self) -> dict[str, Any] | None:
        """The most recently locked protocol (the one in force), or None."""
        ps = self.protocols()
        return ps[-1] if ps else None

    # the schedule and its slot claims (``ledger.slot_claims``)
    add_slots = _slots.add_slots
    slots = _slots.slots
    pending_slots = _slots.pending_slots
    mark_started = _slots.mark_started
    claim_slot = _slots.claim_slot
    slot_trial = _slots.slot_trial
    slot_claims = _slots.slot_claims
    _open_claims = _slots.open_claims
    held_slots = _slots.held_slots
    interrupted_slots = _slots.interrupted_slots
    slot_start_counts = _slots.slot_start_counts

    def meta(self) -> dict[str, str]:
        """The ledger's own metadata (schema version, creation time)."""
        with self.engine.connect() as conn:
            return {k: v for k, v in conn.execute(select(S.ledger_meta)).fetchall()}


def _unwritable(path: Any) -> str | None:
    """Why a SQLite ledger's file cannot be written here (None if it can): a read-only file
    system (mount, medium), or a file this user may not write. (SQLite would open
    such a file read-only, or fail to make its -shm, and report 'cannot open'.)"""
    import os

    folder = path.resolve().parent
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "is on a read-only file system (a read-only mount or medium)"
    except OSError:
        return None  # let the open report it
    if not os.access(path, os.W_OK):
        return "is read-only to this user (the file is not writable)"
    return None
