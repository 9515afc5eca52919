"""CSV import keeps every field as written: exports import back field for field, and a file
that is not valid CSV is refused with the line where the trouble starts, never altered."""

from __future__ import annotations

import tempfile
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mpreg.analysis.counts import read_counts_csv
from mpreg.cli.main import app
from mpreg.ledger.csvio import EXPORT_COLUMNS, export_rows, import_csv, write_export
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.schema import CSV_FIELD_MAX_CHARS, NONNEGATIVE_METRICS
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import CONDITIONS, METRICS, PHASES, SETTINGS

CK = "ab" * 32
HEADER = "setting,condition,seed,checkpoint,success,abort,note,duration_s"
runner = CliRunner()


def _write(path: Path, text: str) -> Path:
    path.write_bytes(text.encode("utf-8"))
    return path


def _export_import(rows_in: list[dict], where: Path) -> tuple[list[dict], list[dict]]:
    """Append ``rows_in`` to a fresh ledger, export it as CSV, import that file into another
    fresh ledger; the two ledgers' exports."""
    with Ledger.init(f"sqlite:///{where / 'a.db'}") as a:
        a.append_trials(rows_in)
        first = export_rows(a)
    out = where / "export.csv"
    write_export(first, "csv", path=out)
    with Ledger.init(f"sqlite:///{where / 'b.db'}") as b:
        import_csv(b, out)
        second = export_rows(b)
    return first, second


# Text a user may put in a note or a reason: newlines of every kind, quotes, commas, tabs,
# non-ASCII (accents, CJK, emoji, RTL digits, line/paragraph separators); no NUL, no lone
# surrogates (refused by the ledger, tested in test_records.py).
_chars = st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00")
_tricky = st.sampled_from(['"', ",", "\n", "\r", "\r\n", "\t", " ", "é", "漢", "😀", "١٢",
                           "\u2028", "\x0b", "#", '""', "'"])  # fmt: skip
_short = st.lists(st.one_of(_tricky, st.text(_chars, max_size=8)), max_size=12).map("".join)
_long = st.builds(lambda piece, n: (piece * n)[:CSV_FIELD_MAX_CHARS], _short.filter(str.strip),
                  st.integers(10_000, 200_000))  # fmt: skip
# (a text of only whitespace is refused, not stored: test_value_grammar.py)
_note = st.one_of(st.none(), _short.filter(str.strip), _long)
_metric = st.one_of(st.none(), st.floats(allow_nan=False, allow_infinity=False))
_when = st.datetimes(
    min_value=datetime(1000, 1, 1), max_value=datetime(9998, 1, 1), timezones=st.just(UTC)
)


@st.composite
def _trial(draw) -> dict:
    success = draw(st.booleans())
    start = draw(st.one_of(st.none(), _when))
    end = None
    if start is not None and draw(st.booleans()):
        end = start + timedelta(microseconds=draw(st.integers(0, 10**12)))
    rec = {
        "setting": draw(st.sampled_from(list(SETTINGS))),
        "condition": draw(st.sampled_from(CONDITIONS)),
        "seed": draw(st.integers(0, 2**63 - 1)),
        "checkpoint": CK,  # replaced by the setting's own checkpoint
        "success": success,
        "abort": False if success else draw(st.booleans()),
        "abort_reason": draw(_note),
        "runner": draw(st.sampled_from(["sim", "real", "import"])),
        "operator": draw(
            st.one_of(st.none(), st.text(_chars, min_size=1, max_size=128).filter(str.strip))
        ),
        "started_at": start,
        "ended_at": end,
        "note": draw(_note),
        "phase_reached": draw(st.one_of(st.none(), st.sampled_from(PHASES))),
    }
    for m in METRICS:
        v = draw(_metric)
        rec[m] = abs(v) if v is not None and m in NONNEGATIVE_METRICS else v
    return rec


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_trial(), min_size=1, max_size=3))
def test_export_imports_back_identical_field_by_field(records):
    # one checkpoint sha256 per setting (a checkpoint belongs to one setting)
    sha = {s: f"{i:02x}" * 32 for i, s in enumerate(SETTINGS)}
    for r in records:
        r["checkpoint"] = sha[r["setting"]]
    with tempfile.TemporaryDirectory() as tmp:
        first, second = _export_import(records, Path(tmp))
    assert len(first) == len(second) == len(records)
    for a, b in zip(first, second, strict=True):
        for col in EXPORT_COLUMNS:
            assert a[col] == b[col], (col, a[col], b[col])
            assert type(a[col]) is type(b[col]), col


def test_roundtrip_edge_cases_spelled_out(tmp_path):
    """The cases the property covers, one trial each, so a failure names them plainly."""
    notes = [
        "first line\nsecond line", "crlf\r\ninside", "a lone\rreturn", 'she said "no", twice',
        "tab\tseparated,\tcomma", "Zoë, 漢字, 😀, ١٢٣", "# not a comment\n# nor this",
        "x" * CSV_FIELD_MAX_CHARS, '"', "\u2028line separator\u2029", " padded ",
    ]  # fmt: skip
    recs = [
        {"setting": "full", "condition": "seen", "seed": i, "checkpoint": CK, "success": True,
         "abort": False, "note": n, "operator": n[:128]}
        for i, n in enumerate(notes)
    ]  # fmt: skip
    first, second = _export_import(recs, tmp_path)
    assert [r["note"] for r in second] == notes
    assert first == second


def _import(tmp_path, text: str):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    Ledger.init(url).close()
    res = runner.invoke(app, ["ledger", "import", str(_write(tmp_path / "in.csv", text)),
                              "--ledger", url])  # fmt: skip
    with Ledger.open(url) as lg:
        return res, lg.trials()


def test_quoted_newline_in_a_note_is_kept(tmp_path):
    res, rows = _import(tmp_path, f'{HEADER}\nfull,seen,1,{CK},true,false,"two\nlines",3.5\n')
    assert res.exit_code == 0, res.output
    (t,) = rows
    assert t["note"] == "two\nlines" and t["duration_s"] == 3.5


@pytest.mark.parametrize(
    ("body", "message"),
    [
        # an unclosed quote used to swallow the rest of the file and store metrics as NULL
        (f'full,seen,1,{CK},true,false,"unclosed,4.0\nfull,seen,2,{CK},true,false,ok,5.0\n',
         "line 2: a quoted field opens here and is never closed"),
        # named by the line where the open quote is, not where its record starts
        (f'full,seen,1,{CK},true,false,"two\nlines","1.0\nfull,seen,2,{CK},true,false,,5.0\n',
         "line 3: a quoted field opens here and is never closed"),
        (f'full,seen,1,{CK},true,false,ok,1.0\nfull,seen,2,{CK},true,false,"a"b,5.0\n',
         "line 3: text after a closing quote"),
        (f"full,seen,1,{CK},true,false,{'n' * (CSV_FIELD_MAX_CHARS + 1)},1.0\n",
         f"line 2: a field is longer than {CSV_FIELD_MAX_CHARS} characters"),
        # line numbers count physical lines: the bad row starts on line 5, after a 3-line note
        (f'full,seen,1,{CK},true,false,"a\nb\nc",1.0\nfast,seen,2,{CK},true,false,,1.0\n',
         "line 5: unknown setting 'fast'"),
        (f"full,seen,1,{CK},true,false,,1.0\nfull,seen,2,{CK},true,false,,1.0,9\n",
         "line 3: more fields than columns"),
    ],
)  # fmt: skip
def test_malformed_csv_refused_with_its_line(tmp_path, body, message):
    res, rows = _import(tmp_path, f"{HEADER}\n{body}")
    assert res.exit_code == 2
    assert message in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert "Traceback" not in res.output
    assert rows == []


def test_not_utf8_refused(tmp_path):
    p = tmp_path / "latin1.csv"
    p.write_bytes(f"{HEADER}\nfull,seen,1,{CK},true,false,caf\xe9,1.0\n".encode("latin-1"))
    with Ledger.init(f"sqlite:///{tmp_path / 'l.db'}") as lg:
        with pytest.raises(LedgerError, match="is not a UTF-8 CSV file"):
            import_csv(lg, p)


def test_bom_and_crlf_files_read(tmp_path):
    text = f'\ufeff{HEADER}\r\nfull,seen,1,{CK},true,false,"in\r\nside",1.0\r\n'
    res, rows = _import(tmp_path, text)
    assert res.exit_code == 0, res.output
    assert rows[0]["note"] == "in\r\nside" and rows[0]["duration_s"] == 1.0


def test_counts_comments_skip_only_whole_lines(tmp_path):
    """``#`` lines are comments, but not inside a quoted field; lines keep their numbers."""
    p = _write(
        tmp_path / "counts.csv",
        '# a comment\nsetting,successes,trials,source\n\nfull,3,10,"paper\n# Fig. 2"\n'
        "# another\nneither,1,10,x\n",
    )
    rows = read_counts_csv(p)
    assert [r["source"] for r in rows] == ["paper\n# Fig. 2", "x"]
    assert [r["_where"] for r in rows] == ["counts.csv line 4", "counts.csv line 7"]
    # a quote inside an unquoted field is text (as the csv module reads it), not an opening
    q = _write(tmp_path / "q.csv", 'setting,successes,trials,source\nfull,3,10,5" screen\n'
               '# a comment\nneither,1,10,"a ""quoted"" word"\n# end\n')  # fmt: skip
    rows = read_counts_csv(q)
    assert [r["source"] for r in rows] == ['5" screen', 'a "quoted" word']
    assert [r["_where"] for r in rows] == ["q.csv line 2", "q.csv line 4"]
