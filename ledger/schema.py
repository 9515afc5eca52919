"""The ledger's tables (SQLAlchemy Core), its schema version and its append-only triggers.

Timestamps are ISO-8601 UTC text (``2026-12-12T12:00:00.000000Z``) so that a trial's canonical
content, and hence its hash, is byte-identical on SQLite and PostgreSQL.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
)

from mpreg.ledger.vocabulary import METRICS

# 2: corrections carry their own hash chain (prev_hash, hash); 3: 64-bit seeds on PostgreSQL;
# 4: slot_claims (runners claim slots); 5: checkpoints and protocols are hash-chained;
# 6: SQLite refuses an INSERT over an existing row (INSERT OR REPLACE, REPLACE, UPSERT), whose
# conflict resolution deletes the old row without firing the DELETE guard
# 7: training_claims (trainers claim a protocol's trainings, `ledger.training_claims`)
SCHEMA_VERSION = 7

# ------------------------------------------------------------------------------- limits
# What a stored value may be, declared once here and checked in Python (``ledger/records.py``)
# before any write, so that SQLite and PostgreSQL accept exactly the same rows: PostgreSQL's
# INTEGER is 32-bit (SQLite's 64), it enforces VARCHAR(n) lengths (SQLite does not), and its
# text cannot hold NUL (SQLite's can). The lengths of short text columns are their String(n).
INT32_MAX = 2**31 - 1
INT64_MAX = 2**63 - 1
ID_MAX = INT32_MAX  # ids and references to them (INTEGER columns)
SEED_MAX = INT64_MAX  # environment and training seeds are 0..SEED_MAX (BIGINT columns)
TEXT_MAX_CHARS = 1_000_000  # any TEXT column: notes, reasons, run parameters, paths
CSV_FIELD_MAX_CHARS = TEXT_MAX_CHARS  # one field of an imported CSV file (csv.field_size_limit)
FORBIDDEN_CHARS = "\x00"  # NUL: PostgreSQL text cannot hold it (nor lone surrogates: not UTF-8)
# Metrics that are magnitudes: a negative value is a recording error, not a measurement.
NONNEGATIVE_METRICS = (
    "executed_jerk_rms", "peak_contact_force", "mean_contact_force", "duration_s", "path_length",
)  # fmt: skip

metadata = MetaData()

ledger_meta = Table(
    "ledger_meta",
    metadata,
    Column("key", String(64), primary_key=True),
    Column("value", Text, nullable=False),
)

protocols = Table(
    "protocols",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("title", Text, nullable=False),
    Column("version", String(64), nullable=False),
    Column("sha256", String(64), nullable=False, unique=True),
    Column("text", Text, nullable=False),
    Column("settings_json", Text, nullable=False),
    Column("conditions_json", Text, nullable=False),
    Column("locked_at", String(32), nullable=False),
    Column("amends_id", Integer, ForeignKey("protocols.id"), nullable=True),
    Column("amendment_reason", Text, nullable=True),
    # The protocols' chain (version 5); nullable only because older ledgers gain the columns
    # by ALTER TABLE: always written.
    Column("prev_hash", String(64), nullable=True),
    Column("hash", String(64), nullable=True),
)

checkpoints = Table(
    "checkpoints",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("sha256", String(64), nullable=False, unique=True),
    Column("setting", String(64), nullable=False),
    Column("training_seed", BigInteger, nullable=True),
    Column("demos_sha256", String(64), nullable=True),
    Column("weights_json", Text, nullable=True),
    Column("config_json", Text, nullable=True),
    Column("iterations", Integer, nullable=True),
    Column("path", Text, nullable=True),
    Column("software_version", String(64), nullable=True),
    Column("external", Boolean, nullable=False),
    Column("registered_at", String(32), nullable=False),
    # The checkpoints' chain (version 5): binds each sha256 to its id; nullable only because
    # older ledgers gain the columns by ALTER TABLE: always written.
    Column("prev_hash", String(64), nullable=True),
    Column("hash", String(64), nullable=True),
)

slots = Table(
    "slots",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("protocol_id", Integer, ForeignKey("protocols.id"), nullable=False),
    Column("position", Integer, nullable=False),
    Column("block", Integer, nullable=False),
    Column("setting", String(64), nullable=False),
    Column("condition", String(64), nullable=False),
    Column("replicate", Integer, nullable=False),
    Column("training_run", Integer, nullable=False),
    Column("blind_code", String(32), nullable=False),
    Column("trial_seed", Integer, nullable=False),
    UniqueConstraint("protocol_id", "position", name="uq_slot_position"),
)

# A slot's trial has started (written before the rollout): a start with no trial after it
# is an interrupted trial, handled as the protocol's interruption rule says.
slot_starts = Table(
    "slot_starts",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("slot_id", Integer, ForeignKey("slots.id"), nullable=False),
    Column("started_at", String(32), nullable=False),
    Column("host", String(128), nullable=True),
)

Index("ix_slot_starts_slot", slot_starts.c.slot_id)

# Who holds a slot: a runner claims a slot (in one serialised write transaction that checks
# the slot has no trial and no live claim) before it runs it. A claim is live while the
# process that made it is (``ledger.claims``); a dead claimant's slot can be claimed again.
slot_claims = Table(
    "slot_claims",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("slot_id", Integer, ForeignKey("slots.id"), nullable=False),
    Column("claimed_at", String(32), nullable=False),
    Column("host", String(128), nullable=False),
    Column("pid", Integer, nullable=False),
    Column("pid_start", String(32), nullable=True),  # the process's start time, if known
    Column("token", String(64), nullable=False),  # one per runner session
    Column("purpose", String(16), nullable=False),  # run | record (an interruption)
)

Index("ix_slot_claims_slot", slot_claims.c.slot_id)

# Who trains a locked protocol's (setting, training seed): a trainer claims it (one serialised
# write transaction that checks it has no registered checkpoint and no live claim) before
# training it, so N trainers on one ledger train and register each exactly once. Liveness is
# the slots' rule (``ledger.claims``); `ledger.training_claims` holds the SQL.
training_claims = Table(
    "training_claims",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("protocol_id", Integer, ForeignKey("protocols.id"), nullable=False),
    Column("setting", String(64), nullable=False),
    Column("training_seed", BigInteger, nullable=False),
    Column("claimed_at", String(32), nullable=False),
    Column("host", String(128), nullable=False),
    Column("pid", Integer, nullable=False),
    Column("pid_start", String(32), nullable=True),
    Column("token", String(64), nullable=False),
)

Index(
    "ix_training_claims_run",
    training_claims.c.protocol_id, training_claims.c.setting, training_claims.c.training_seed,
)  # fmt: skip

_metric_columns = [Column(name, Float, nullable=True) for name in METRICS]

trials = Table(
    "trials",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("setting", String(64), nullable=False),
    Column("condition", String(64), nullable=False),
    Column("seed", BigInteger, nullable=False),
    Column("checkpoint_id", Integer, ForeignKey("checkpoints.id"), nullable=False),
    Column("runner", String(16), nullable=False),
    Column("operator", String(128), nullable=True),
    Column("started_at", String(32), nullable=True),
    Column("ended_at", String(32), nullable=True),
    Column("success", Boolean, nullable=False),
    Column("aborted", Boolean, nullable=False),
    Column("abort_reason", Text, nullable=True),
    Column("note", Text, nullable=True),
    *_metric_columns,
    Column("phase_reached", String(32), nullable=True),
    # JSON: the success/abort criteria and condition magnitudes this trial ran under.
    Column("run_params", Text, nullable=True),
    Column("software_version", String(64), nullable=False),
    Column("protocol_id", Integer, ForeignKey("protocols.id"), nullable=True),
    Column("slot_id", Integer, ForeignKey("slots.id"), nullable=True, unique=True),
    Column("recorded_at", String(32), nullable=False),
    Column("prev_hash", String(64), nullable=False),
    Column("hash", String(64), nullable=False),
)

Index("ix_trials_setting_condition", trials.c.setting, trials.c.condition)

corrections = Table(
    "corrections",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("trial_id", Integer, ForeignKey("trials.id"), nullable=False),
    Column("action", String(16), nullable=False),
    Column("new_success", Boolean, nullable=True),
    Column("operator", String(128), nullable=False),
    Column("reason", Text, nullable=False),
    Column("created_at", String(32), nullable=False),
    # Nullable only because version-1 ledgers gain them by ALTER TABLE; always written.
    Column("prev_hash", String(64), nullable=True),
    Column("hash", String(64), nullable=True),
)

Index("ix_corrections_trial", corrections.c.trial_id)

# Tables whose rows are final once written: the database refuses UPDATE and DELETE on them.
IMMUTABLE_TABLES = (
    "protocols", "checkpoints", "slots", "slot_starts", "slot_claims", "trials", "corrections",
    "training_claims",
)  # fmt: skip

# Columns of a trial that its hash covers, in canonical order.
HASHED_COLUMNS = tuple(c.name for c in trials.columns if c.name not in ("prev_hash", "hash"))
CORRECTION_HASHED_COLUMNS = tuple(
    c.name for c in corrections.columns if c.name not in ("prev_hash", "hash")
)
# Columns of a checkpoint / a locked protocol that their chains cover, in canonical order
# (pinned: a column added later must not change the hashes of rows already written).
RECORD_HASHED_COLUMNS = {
    "checkpoints": (
        "id", "sha256", "setting", "training_seed", "demos_sha256", "weights_json",
        "config_json", "iterations", "path", "software_version", "external", "registered_at",
    ),
    "protocols": (
        "id", "title", "version", "sha256", "text", "settings_json", "conditions_json",
        "locked_at", "amends_id", "amendment_reason",
    ),
}  # fmt: skip

# Trials as readers should see them: corrections applied, originals untouched.
EFFECTIVE_VIEW = "trials_effective"
EFFECTIVE_VIEW_SQL = f"""
CREATE VIEW {EFFECTIVE_VIEW} AS
SELECT t.*,
  CASE WHEN EXISTS (SELECT 1 FROM corrections c
                    WHERE c.trial_id = t.id AND c.action = 'exclude')
       THEN 1 ELSE 0 END AS excluded,
  COALESCE((SELECT c.new_success FROM corrections c
            WHERE c.trial_id = t.id AND c.action = 'relabel'
            ORDER BY c.id DESC LIMIT 1), t.success) AS effective_success
FROM trials t
"""


# The columns of each immutable table that a new row must not share with a stored one (its
# primary key and unique constraints): what an INSERT OR REPLACE would delete the old row by.
UNIQUE_KEYS = {
    "protocols": (("id",), ("sha256",)),
    "checkpoints": (("id",), ("sha256",)),
    "slots": (("id",), ("protocol_id", "position")),
    "trials": (("id",), ("slot_id",)),
}


def tables_at(version: int) -> tuple[str, ...]:
    """The immutable tables a ledger of schema ``version`` has (slot_claims came in 4,
    training_claims in 7)."""
    since = {"slot_claims": 4, "training_claims": 7}
    return tuple(t for t in IMMUTABLE_TABLES if version >= since.get(t, 1))


def sqlite_trigger_sql(version: int = SCHEMA_VERSION) -> list[str]:
    """Triggers that make the immutable tables append-only on SQLite (as of ``version``).

    From version 6 a BEFORE INSERT guard refuses a row that shares a key with a stored one:
    SQLite's REPLACE conflict resolution deletes the old row without firing the DELETE
    trigger (unless ``recursive_triggers`` is on, which a hostile connection need not set).
    """
    out = []
    for table in tables_at(version):
        for op in ("UPDATE", "DELETE"):
            out.append(
                f"CREATE TRIGGER {table}_no_{op.lower()} BEFORE {op} ON {table} "
                f"BEGIN SELECT RAISE(ABORT, 'mpreg ledger is append-only: {op} on {table} "
                f"refused'); END"
            )
        if version >= 6:
            keys = UNIQUE_KEYS.get(table, (("id",),))
            match = " OR ".join(
                "(" + " AND ".join(f"o.{c} = NEW.{c}" for c in key) + ")" for key in keys
            )
            out.append(
                f"CREATE TRIGGER {table}_no_replace BEFORE INSERT ON {table} "
                f"WHEN EXISTS (SELECT 1 FROM {table} o WHERE {match}) "
                f"BEGIN SELECT RAISE(ABORT, 'mpreg ledger is append-only: INSERT over a "
                f"stored row of {table} refused'); END"
            )
    return out


def postgres_trigger_sql() -> list[str]:
    """Triggers that make the immutable tables append-only on PostgreSQL."""
    out = [
        "CREATE OR REPLACE FUNCTION mpreg_append_only() RETURNS trigger AS $$ BEGIN "
        "RAISE EXCEPTION 'mpreg ledger is append-only: % on % refused', TG_OP, TG_TABLE_NAME; "
        "END; $$ LANGUAGE plpgsql"
    ]
    for table in IMMUTABLE_TABLES:
        out.append(
            f"CREATE TRIGGER {table}_append_only BEFORE UPDATE OR DELETE ON {table} "
            f"FOR EACH ROW EXECUTE FUNCTION mpreg_append_only()"
        )
        out.append(
            f"CREATE TRIGGER {table}_no_truncate BEFORE TRUNCATE ON {table} "
            f"FOR EACH STATEMENT EXECUTE FUNCTION mpreg_append_only()"
        )
    return out


def expected_trigger_count(dialect: str) -> int:
    """How many append-only triggers a healthy ledger has (checked by verify)."""
    return len(IMMUTABLE_TABLES) * (3 if dialect == "sqlite" else 2)
