"""Record values: the ledger holds what both backends can hold, with the schema's limits
checked in Python, so a bad value is one clear error (never a driver's) and a SQLite ledger
always moves to PostgreSQL."""

from __future__ import annotations

import math

import pytest
from sqlalchemy import text
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.chain import GENESIS, trial_hash
from mpreg.ledger.csvio import export_rows
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.schema import ID_MAX, SCHEMA_VERSION, SEED_MAX, TEXT_MAX_CHARS
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import CONDITIONS, SETTINGS

runner = CliRunner()
BEYOND_64 = 2**70


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"seed": BEYOND_64}, "seed must be between 0 and"),
        ({"seed": str(BEYOND_64)}, "seed must be between 0 and"),
        ({"seed": SEED_MAX + 1}, "seed must be between 0 and"),
        ({"seed": 1e30}, "seed must be between 0 and"),
        ({"seed": -1}, "seed must be between 0 and"),
        ({"seed": "-7"}, "seed must be between 0 and"),
        ({"seed": "١٢"}, "seed must be an integer (ASCII digits"),
        ({"seed": "１２"}, "seed must be an integer (ASCII digits"),
        ({"seed": "1_000"}, "seed must be an integer (ASCII digits"),
        ({"seed": " +12 "}, "seed must be an integer (ASCII digits"),
        ({"seed": "9" * 5000}, "seed must be between 0 and"),
        ({"slot_id": 2**40}, "slot_id must be between 1 and"),
        ({"protocol_id": BEYOND_64}, "protocol_id must be between 1 and"),
        ({"checkpoint": BEYOND_64}, "unknown checkpoint"),
        ({"operator": "o" * 129}, "operator is longer than 128 characters"),
        ({"operator": "ö" * 129}, "operator is longer than 128 characters"),
        ({"software_version": "v" * 65}, "software_version is longer than 64 characters"),
        ({"note": "a\x00b"}, "note contains a NUL character"),
        ({"abort_reason": "cable\x00", "success": False}, "abort_reason contains a NUL"),
        ({"operator": "al\x00ice"}, "operator contains a NUL"),
        ({"note": "bad \udcff bytes"}, "note is not valid Unicode text"),
        ({"note": "n" * (TEXT_MAX_CHARS + 1)}, f"note is longer than {TEXT_MAX_CHARS}"),
        ({"run_params": {"k": "x" * TEXT_MAX_CHARS}}, "run_params is longer than"),
        ({"executed_jerk_rms": math.nan}, "executed_jerk_rms must be a finite number"),
        ({"sc_r2": "nan"}, "sc_r2 must be a finite number"),
        ({"sc_exponent": "NaN"}, "sc_exponent must be a finite number"),
        ({"path_length": math.inf}, "path_length must be a finite number"),
        ({"peak_contact_force": "-inf"}, "peak_contact_force must be a finite number"),
        ({"log_dimensionless_jerk": 10**400}, "must be a finite number"),
        ({"duration_s": -1.0}, "duration_s must not be negative"),
        ({"duration_s": "-0.5"}, "duration_s must not be negative"),
        ({"mean_contact_force": -3}, "mean_contact_force must not be negative"),
        ({"path_length": "١٫٥"}, "path_length must be a number"),
        (
            {"started_at": "2026-01-01T10:00:00Z", "ended_at": "2026-01-01T09:59:59Z"},
            "ended_at is before started_at",
        ),
        ({"started_at": "0001-01-01T00:00:00+01:00"}, "started_at is out of range"),
    ],
)
def test_values_no_backend_can_hold_refused_alike(ledger_url, make_trial, override, message):
    """The same values are refused on SQLite and PostgreSQL, as a LedgerError naming the
    field (before: OverflowError, driver tracebacks on PostgreSQL, or silently stored/NULL)."""
    with Ledger.init(ledger_url) as lg:
        with pytest.raises(LedgerError, match=message.replace("(", r"\(").replace(")", r"\)")):
            lg.append_trial(make_trial(**override))
        assert lg.head() == (0, GENESIS)
        assert lg.verify().ok


@pytest.mark.parametrize(
    "override",
    [
        {"seed": SEED_MAX},
        {"seed": 2**40},
        {"seed": str(2**33)},
        {"seed": 0},
        {"operator": "ö" * 128},
        {"software_version": "v" * 64},
        {"note": "漢字 and a long note " * 20_000},
        {"note": "x" * TEXT_MAX_CHARS},
        {"log_dimensionless_jerk": -12.5, "sc_exponent": -0.33, "sc_r2": -0.25},
        {"duration_s": 0.0, "path_length": -0.0},  # stored as 0.0 (SQLite cannot hold -0.0)
        {"executed_jerk_rms": 5e-324, "peak_contact_force": 1.7e308},
    ],
)
def test_edge_values_held_alike(ledger_url, make_trial, override):
    """Values at the limits are stored, and read back, unchanged on both backends."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial(**override))
        (row,) = lg.trials()
        for k, v in override.items():
            want = int(v) if k == "seed" else v
            assert row[k] == want, k
        assert lg.verify().ok


def test_training_seed_and_iterations_limits(ledger_url):
    with Ledger.init(ledger_url) as lg:
        lg.register_checkpoint("d" * 64, "full", training_seed=SEED_MAX, iterations=ID_MAX)
        assert lg.checkpoint("d" * 64)["training_seed"] == SEED_MAX
        for kwargs, message in [
            ({"training_seed": SEED_MAX + 1}, "training_seed must be between"),
            ({"training_seed": -1}, "training_seed must be between"),
            ({"iterations": ID_MAX + 1}, "iterations must be between"),
            ({"path": "/tmp/a\x00b"}, "path contains a NUL"),
            ({"software_version": "v" * 65}, "software_version is longer than 64"),
        ]:
            with pytest.raises(LedgerError, match=message):
                lg.register_checkpoint("e" * 64, "full", **kwargs)
        assert [c["sha256"] for c in lg.checkpoints()] == ["d" * 64]


def test_correction_values_and_double_exclusion(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        lg.append_trials([make_trial(seed=1), make_trial(seed=2)])
        for tid in (BEYOND_64, SEED_MAX, ID_MAX + 1, 0, -5):
            with pytest.raises(LedgerError, match="no trial with id"):
                lg.correct(tid, "exclude", "why", "who")
        with pytest.raises(LedgerError, match="operator is longer than 128"):
            lg.correct(1, "exclude", "why", "w" * 129)
        with pytest.raises(LedgerError, match="reason contains a NUL"):
            lg.correct(1, "exclude", "wh\x00y", "who")
        first = lg.correct(1, "exclude", "camera unplugged", "alice")
        with pytest.raises(LedgerError, match=f"trial 1 is already excluded \\(correction {first}"):
            lg.correct(1, "exclude", "again", "bob")
        # a relabel may follow, and relabels may be revised; only the exclusion is once
        lg.correct(1, "relabel", "evaluator misread", "bob", new_success=False)
        lg.correct(2, "exclude", "other trial", "bob")
        assert [c["trial_id"] for c in lg.corrections()] == [1, 1, 2]
        assert lg.verify().ok


def test_cli_refuses_out_of_range_values_in_one_line(tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    assert runner.invoke(app, ["ledger", "init", "--ledger", url]).exit_code == 0
    csv_path = tmp_path / "t.csv"
    head = "setting,condition,seed,checkpoint,success,abort,note\n"
    for row, message in [
        (f"full,seen,{BEYOND_64},{'a' * 64},true,false,\n", "line 2: seed must be between"),
        (f"full,seen,١٢,{'a' * 64},true,false,\n", "line 2: seed must be an integer"),
        (f"full,seen,1,{'a' * 64},true,false,\x00\n", "line 2: note contains a NUL"),
    ]:
        csv_path.write_text(head + row, encoding="utf-8")
        res = runner.invoke(app, ["ledger", "import", str(csv_path), "--ledger", url])
        assert res.exit_code == 2, res.output
        assert message in res.stderr and res.stderr.count("\n") == 1, res.stderr
    args = ["ledger", "correct", str(BEYOND_64), "--exclude", "--reason", "r", "--operator", "o"]
    res = runner.invoke(app, [*args, "--ledger", url])
    assert res.exit_code == 2 and "no trial with id" in res.stderr, res.output
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.output


EDGE_ROWS = [
    {"seed": SEED_MAX, "operator": "Zoë Ångström-" + "x" * 115, "note": 'a "quoted",\nnote\t漢'},
    {"seed": 2**40, "success": False, "abort": True, "abort_reason": "force\r\nlimit, 😀",
     "started_at": "2026-12-12T12:00:00+05:30", "ended_at": "2026-12-12T07:00:00.5Z"},
    {"seed": 0, "note": "long " * 100_000, "log_dimensionless_jerk": -1e-300,
     "executed_jerk_rms": 1.7976931348623157e308, "phase_reached": "insert"},
    {"seed": 2**31, "setting": "neither", "checkpoint": "cd" * 32, "runner": "real",
     "note": "# not a comment", "sc_r2": -3.5, "duration_s": 0.0},
]  # fmt: skip


def test_sqlite_export_imports_into_any_backend(tmp_path, ledger_url, make_trial):
    """A SQLite ledger with edge-case rows, exported and imported into PostgreSQL (and
    SQLite), arrives field for field (before: PostgreSQL refused it with driver tracebacks)."""
    src = f"sqlite:///{tmp_path / 'src.db'}"
    with Ledger.init(src) as lg:
        lg.append_trials([make_trial(**r) for r in EDGE_ROWS])
        want = export_rows(lg)
    out = tmp_path / "export.csv"
    res = runner.invoke(app, ["ledger", "export", "--out", str(out), "--ledger", src])
    assert res.exit_code == 0, res.output
    assert runner.invoke(app, ["ledger", "init", "--ledger", ledger_url]).exit_code == 0
    res = runner.invoke(app, ["ledger", "import", str(out), "--ledger", ledger_url])
    assert res.exit_code == 0, res.output
    with Ledger.open(ledger_url) as lg:
        assert export_rows(lg) == want
        assert lg.verify().ok


def test_seed_columns_widened_by_migration(ledger_url, make_trial, make_version):
    """A version-2 ledger (32-bit seeds on PostgreSQL) is upgraded: hashes unchanged, and a
    64-bit seed is then held."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial(seed=7))
        head = lg.head()
        make_version(lg, 2)
    Ledger.upgrade(ledger_url)
    with Ledger.open(ledger_url) as lg:
        assert lg.meta()["schema_version"] == str(SCHEMA_VERSION)
        assert lg.head() == head and lg.verify().ok
        if lg.dialect == "postgresql":
            with lg.engine.connect() as conn:
                types = dict(conn.execute(text(
                    "SELECT table_name, data_type FROM information_schema.columns "
                    "WHERE column_name IN ('seed', 'training_seed') "
                    "AND table_name IN ('trials', 'checkpoints') "
                    "AND table_schema = current_schema()"
                )).fetchall())  # fmt: skip
            assert types == {"trials": "bigint", "checkpoints": "bigint"}
        lg.append_trial(make_trial(seed=SEED_MAX))
        assert lg.trials()[-1]["seed"] == SEED_MAX and lg.verify().ok


def test_valid_record_normalises_and_hashes_as_before():
    """Moving validation into ledger.records changed nothing for a valid record: the values
    and the trial hash are the ones the code before the move produced (pinned). (Padded
    names, a padded seed and a whitespace-only reason, once trimmed, are refused since
    issue 22's one value grammar: test_value_grammar.py.)"""
    from mpreg.ledger.records import Vocabulary, validate_trial

    rec = {
        "setting": "full", "condition": "pose", "seed": "42", "checkpoint": "A" * 64,
        "success": "1", "abort": "false", "runner": "real", "operator": "  Zoë Ångström ",
        "started_at": "2026-03-01T12:00:00+02:00", "ended_at": "2026-03-01 10:00:30.25",
        "note": 'line one\nline "two", tab\there', "abort_reason": "",
        "phase_reached": "insert", "run_params": {"b": [1, 2.5], "a": "x"},
        "software_version": "9.9.9", "protocol_id": "3", "slot_id": 7.0,
        "executed_jerk_rms": "1.5e-3", "log_dimensionless_jerk": -7.25, "sc_exponent": None,
        "sc_r2": "", "peak_contact_force": 12, "mean_contact_force": 3.0, "duration_s": "30.25",
        "path_length": 0.0,
    }  # fmt: skip
    out = validate_trial(rec, Vocabulary(tuple(SETTINGS), CONDITIONS), "0.0.0")
    assert out == {
        "setting": "full", "condition": "pose", "seed": 42, "runner": "real",
        "operator": "  Zoë Ångström ", "started_at": "2026-03-01T10:00:00.000000Z",
        "ended_at": "2026-03-01T10:00:30.250000Z", "success": True, "aborted": False,
        "abort_reason": None, "note": 'line one\nline "two", tab\there',
        "phase_reached": "insert", "run_params": '{"a":"x","b":[1,2.5]}',
        "software_version": "9.9.9", "protocol_id": 3, "slot_id": 7,
        "executed_jerk_rms": 0.0015, "log_dimensionless_jerk": -7.25, "sc_exponent": None,
        "sc_r2": None, "peak_contact_force": 12.0, "mean_contact_force": 3.0,
        "duration_s": 30.25, "path_length": 0.0, "_checkpoint_ref": "A" * 64,
    }  # fmt: skip
    row = {k: v for k, v in out.items() if k != "_checkpoint_ref"}
    row.update(id=1, checkpoint_id=1, recorded_at="2026-03-02T00:00:00.000000Z")
    assert trial_hash(GENESIS, row) == (
        "990827a4fb89277b642183750851901c7cd730da10983a8461e2c1ef36dfdf31"
    )


def test_times_before_year_1000_read_back(ledger_url, make_trial):
    """The canonical time text has a 4-digit year, so it reads back as ISO-8601."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial(started_at="0999-05-01T00:00:00Z"))
        assert lg.trials()[0]["started_at"] == "0999-05-01T00:00:00.000000Z"


def test_protocol_fields_and_names_limited(ledger_url):
    """A protocol is refused before locking if a backend could not store it (a TOML string
    may spell NUL as \\u0000) or if its names could never be logged with a trial."""
    args = {"text_": "x", "sha256": "b" * 64, "title": "t", "version": "1",
            "settings": ["full"], "conditions": ["seen"]}  # fmt: skip
    with Ledger.init(ledger_url) as lg:
        for change, message in [
            ({"title": "a\x00b"}, "title contains a NUL"),
            ({"version": "9" * 65}, "version is longer than 64"),
            ({"settings": ["s" * 65]}, "setting name .* is longer than 64"),
            ({"conditions": ["dim\x00"]}, "condition name .* contains a NUL"),
        ]:
            with pytest.raises(LedgerError, match=message):
                lg.lock_protocol(**{**args, **change})
        assert lg.protocols() == []
        lg.lock_protocol(**{**args, "settings": ["s" * 64]})
        assert len(lg.protocols()) == 1


def test_listing_limit_beyond_64_bits_is_one_line(tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    assert runner.invoke(app, ["ledger", "init", "--ledger", url]).exit_code == 0
    for limit, message in [(str(BEYOND_64), "limit must be between 0 and"),
                           ("-1", "limit must be between 0 and")]:  # fmt: skip
        res = runner.invoke(app, ["ledger", "trials", "--limit", limit, "--ledger", url])
        assert res.exit_code == 2, res.output
        assert message in res.stderr and res.stderr.count("\n") == 1, res.output
