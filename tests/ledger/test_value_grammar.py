"""One value grammar on every path (issue 22, cause 4): an integer or number given as text is
read only if it is exactly digits (no '+', no surrounding whitespace, no '_', no other
scripts' digits), a text is stored exactly as given and a whitespace-only text is refused; the
same on the Python API, a CSV import and the CLI's integer options."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.records import to_float, to_int, to_text
from mpreg.ledger.store import Ledger

_INT = re.compile(r"-?[0-9]+")
_FLOAT = re.compile(r"-?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")
# what int() and float() accept beyond the grammar: signs, spaces, '_', other digits, words
_pieces = st.sampled_from(["0", "1", "5", "9", "-", "+", " ", "\t", "\n", "_", ".", "e", "E",
                           "١", "１", "nan", "inf", "x"])  # fmt: skip
_numberish = st.lists(_pieces, max_size=8).map("".join)


@settings(max_examples=400, deadline=None)
@given(_numberish)
def test_integers_follow_the_grammar(text):
    if _INT.fullmatch(text):
        assert to_int(text, "seed") == int(text)
    else:
        with pytest.raises(LedgerError, match="seed must be an integer"):
            to_int(text, "seed")


@settings(max_examples=400, deadline=None)
@given(_numberish)
def test_numbers_follow_the_grammar(text):
    if text == "":
        assert to_float(text, "duration_s") is None
    elif _FLOAT.fullmatch(text) and math.isfinite(float(text)):
        assert to_float(text, "duration_s") == float(text)
    else:
        with pytest.raises(LedgerError, match="duration_s must be a"):
            to_float(text, "duration_s")


@settings(max_examples=300, deadline=None)
@given(st.text(st.sampled_from(" \t\n\r\x0bab\u2028é"), max_size=6))
def test_text_is_kept_exactly_or_refused_when_blank(text):
    if text == "":
        assert to_text(text, "note") is None
    elif text.strip() == "":
        with pytest.raises(LedgerError, match="note is only whitespace"):
            to_text(text, "note")
    else:
        assert to_text(text, "note") == text


@pytest.mark.parametrize(
    ("field", "value"),
    [("seed", "+5"), ("seed", " 5"), ("seed", "5 "), ("seed", "1_0"),
     ("duration_s", "1_0"), ("duration_s", " 1.5"), ("duration_s", "+1.5"),
     ("note", "   "), ("operator", "\t"), ("setting", " full"), ("success", " true")],
)  # fmt: skip
def test_api_and_csv_refuse_alike(sqlite_url, make_trial, tmp_path, field, value):
    """The examples of the hostile pass, on the Python API and in a CSV: refused naming the
    field (the CSV: its line), nothing stored."""
    with Ledger.init(sqlite_url) as lg:
        with pytest.raises(LedgerError, match=field):
            lg.append_trial(make_trial(**{field: value}))
        assert lg.count() == 0
    row = make_trial(**{field: value})
    cols = ["setting", "condition", "seed", "checkpoint", "success", "abort", "runner",
            "duration_s", "note", "operator"]  # fmt: skip
    cell = {k: str(row.get(k, "")) for k in cols}
    cell["success"], cell["abort"] = str(row["success"]).lower(), "false"
    csv = tmp_path / "t.csv"
    csv.write_text(",".join(cols) + "\n" + ",".join(f'"{cell[k]}"' for k in cols) + "\n")
    res = CliRunner().invoke(app, ["ledger", "import", str(csv), "--ledger", sqlite_url])
    assert res.exit_code == 2 and "line 2" in res.stderr and field in res.stderr, res.output
    assert "nothing imported" in res.stderr


def test_a_blank_line_in_a_csv_is_no_record(sqlite_url, tmp_path):
    """Cause 10 (blank CSV line): an empty line between rows is not a trial missing its
    setting; the rows around it are imported."""
    Ledger.init(sqlite_url).close()
    csv = tmp_path / "t.csv"
    csv.write_text("setting,condition,seed,checkpoint,success,abort\n"
                   f"full,seen,1,{'a' * 64},true,false\n\n"
                   f"full,seen,2,{'a' * 64},false,false\n\n")  # fmt: skip
    res = CliRunner().invoke(app, ["ledger", "import", str(csv), "--ledger", sqlite_url])
    assert res.exit_code == 0 and "imported 2 trials" in res.stderr, res.output


@pytest.mark.parametrize("args", [
    ["ledger", "trials", "--limit", " 5"], ["ledger", "trials", "--limit", "+5"],
    ["ledger", "trials", "--limit", "1_0"], ["ledger", "trials", "--limit", "-5"],
    ["ledger", "correct", "+1", "--exclude", "--reason", "r", "--operator", "o"],
    ["ledger", "correct", " 1", "--exclude", "--reason", "r", "--operator", "o"],
])  # fmt: skip
def test_cli_integer_options_follow_the_grammar(sqlite_url, make_trial, args):
    with Ledger.init(sqlite_url) as lg:
        lg.append_trial(make_trial())
    res = CliRunner().invoke(app, [*args, "--ledger", sqlite_url])
    assert res.exit_code == 2 and res.stderr.count("\n") == 1, res.output
    assert "limit must be" in res.stderr or "trial id must be" in res.stderr, res.stderr
    with Ledger.open(sqlite_url, read_only=True) as lg:
        assert lg.corrections() == []


def test_a_negative_run_limit_is_refused(sqlite_url):
    """Cause 10 (``run --limit -5`` ran 15 of 20 pending slots: Python slicing): the plan
    refuses a negative limit in one line, before anything runs."""
    from mpreg.ledger.errors import MpregError
    from mpreg.runner.plan import plan_schedule

    with Ledger.init(sqlite_url) as lg:
        for limit in (-5, -1, True, 2.5):
            with pytest.raises(MpregError, match="--limit must be a whole number"):
                plan_schedule(lg, limit=limit)


def test_run_limit_negative_on_the_command_line(sqlite_url):
    Ledger.init(sqlite_url).close()
    res = CliRunner().invoke(app, ["run", "--limit", "-5", "--ledger", sqlite_url])
    assert res.exit_code == 2 and "--limit must be a whole number" in res.stderr, res.output
    assert res.stderr.count("\n") == 1
    with Ledger.open(sqlite_url, read_only=True) as lg:
        assert lg.count() == 0
