"""One --format option on every command that prints data: table, csv and json, alike.

The commands share ``cli.common.FormatOpt`` and ``emit_output``: JSON is the whole result,
CSV the command's main table (the same rows the JSON carries), table the command's layout.
"""

from __future__ import annotations

import csv
import enum
import io
import json
import sys
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent / "replicate"))

from replicate_synth import Study  # noqa: E402

from mpreg.cli.main import app  # noqa: E402

# Commands whose output is data (a head line, a path or a sha256 alone is not a table).
DATA_COMMANDS = {
    "ledger trials", "ledger corrections", "ledger summary",
    "replicate init", "replicate schedule", "replicate check", "replicate verdict",
    "replicate power", "report", "run", "demos info", "quickstart",
}  # fmt: skip
# `ledger export` writes the import columns to a file: its --format picks the file type.
FILE_FORMATS = {"ledger export": {"csv", "json", "parquet"}}


def _commands() -> dict[str, Any]:
    out: dict[str, Any] = {}

    def walk(cmd: Any, prefix: list[str]) -> None:
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            path = [*prefix, name]
            if getattr(sub, "commands", None):  # a group (typer vendors its own click)
                walk(sub, path)
            else:
                out[" ".join(path)] = sub

    walk(typer.main.get_command(app), [])
    return out


def _format_choices(cmd: Any) -> set[str] | None:
    for p in cmd.params:
        if "--format" in getattr(p, "opts", []):
            desc = getattr(p, "type_descriptor", None)  # typer >= 0.2x keeps the annotation
            kind = desc.annotation if desc is not None else None
            if isinstance(kind, type) and issubclass(kind, enum.Enum):
                return {m.value for m in kind}
            return set(p.type.choices)
    return None


def test_every_data_command_offers_table_csv_json():
    cmds = _commands()
    assert DATA_COMMANDS <= set(cmds)
    for name in sorted(DATA_COMMANDS):
        choices = _format_choices(cmds[name])
        assert choices is not None, f"{name} has no --format"
        assert {"table", "csv", "json"} <= choices, f"{name}: {sorted(choices)}"
    for name, choices in FILE_FORMATS.items():
        assert _format_choices(cmds[name]) == choices
    for name, cmd in cmds.items():  # any other command's --format is the same option
        choices = _format_choices(cmd)
        if choices is not None and name not in FILE_FORMATS:
            assert {"table", "csv", "json"} <= choices, f"{name}: {sorted(choices)}"


def _invoke(*args: str):
    res = CliRunner().invoke(app, list(args))
    return res


def _csv(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


@pytest.fixture
def study(tmp_path):
    st = Study(tmp_path)
    recs = st.records()
    st.append(recs[:-1] + [dict(recs[0], slot_id=None, seed=1)])  # missing + extra
    yield st
    st.ledger.close()


def test_check_csv_rows_are_the_json_deviations(study):
    js = _invoke("replicate", "check", "--ledger", study.url, "--format", "json")
    cs = _invoke("replicate", "check", "--ledger", study.url, "--format", "csv")
    assert js.exit_code == cs.exit_code == 1  # violations: exit 1 in every format
    devs = json.loads(js.stdout)["deviations"]
    rows = _csv(cs.stdout)
    assert list(rows[0]) == ["severity", "kind", "trials", "message"]
    assert [(r["kind"], r["message"]) for r in rows] == [(d["kind"], d["message"]) for d in devs]
    extra = next(r for r in rows if r["kind"] == "outside_schedule")
    assert extra["trials"] == "80"


def test_schedule_init_power_csv_match_json(study, tmp_path):
    js = json.loads(_invoke("replicate", "schedule", "--ledger", study.url, "-f", "json").stdout)
    rows = _csv(_invoke("replicate", "schedule", "--ledger", study.url, "-f", "csv").stdout)
    assert len(rows) == len(js["slots"]) == 80
    assert [int(r["trial_seed"]) for r in rows] == [s["trial_seed"] for s in js["slots"]]

    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    proto = tmp_path / "p.toml"
    proto.write_text(study.locked.text)
    res = _invoke("replicate", "init", str(proto), "--ledger", url, "--format", "csv")
    assert res.exit_code == 0, res.output
    (row,) = _csv(res.stdout)
    assert row["sha256"] == study.locked.sha256 and row["id"] == "1"

    args = ("replicate", "power", "--p0", "0.5", "--p1", "0.6", "--n", "100", "--independent",
            "--ledger", url)  # fmt: skip
    effects = json.loads(_invoke(*args, "--format", "json").stdout)["effects"]
    rows = _csv(_invoke(*args, "--format", "csv").stdout)
    assert len(rows) == len(effects) > 0
    assert [float(r["p1"]) for r in rows] == pytest.approx([e["p1"] for e in effects])


def test_verdict_csv_has_one_row_per_hypothesis(study):
    args = ("replicate", "verdict", "--ledger", study.url, "--allow-deviations")
    js = json.loads(_invoke(*args, "--format", "json").stdout)
    rows = _csv(_invoke(*args, "--format", "csv").stdout)
    assert [r["name"] for r in rows] == [h["name"] for h in js["hypotheses"]]
    refused = _invoke("replicate", "verdict", "--ledger", study.url, "--format", "csv")
    assert refused.exit_code == 1
    assert {r["severity"] for r in _csv(refused.stdout)} == {"violation"}


def test_run_with_nothing_to_run_prints_in_every_format(tmp_path):
    st = Study(tmp_path)
    st.append(st.records())
    head = st.ledger.quoted_head()
    st.ledger.close()
    js = _invoke("run", "--ledger", st.url, "--format", "json")
    assert js.exit_code == 0, js.output
    assert json.loads(js.stdout)["logged"] == 0 and json.loads(js.stdout)["head"] == head
    cs = _invoke("run", "--ledger", st.url, "--format", "csv")
    assert cs.exit_code == 0, cs.output
    (row,) = _csv(cs.stdout)
    assert row["logged"] == "0" and row["head"] == head
    tb = _invoke("run", "--ledger", st.url)  # the default, as every command's: a table
    assert tb.exit_code == 0, tb.output
    assert tb.stdout == f"logged 0 trials; head {head}\n"  # data only: the notes are on stderr
    assert "nothing to run" in tb.stderr


@pytest.mark.parametrize("columns", ["200", "60"])
def test_one_record_prints_as_fields_with_every_value_whole(monkeypatch, capsys, columns):
    """`demos info`'s table: a field / value table where it fits, else one `field  value` line
    each; a hash or path is never split and numbers in a list read as in any cell."""
    from mpreg.cli.common import print_fields

    monkeypatch.setenv("COLUMNS", columns)
    sha = "ab" * 32
    print_fields({"dataset_sha256": sha, "n_episodes": 15, "key_dir": [0.123456789, -1.0],
                  "missing": None}, title="data/demos/x")  # fmt: skip
    out = capsys.readouterr().out.splitlines()
    assert out[0].strip() == "data/demos/x" and sum(sha in ln for ln in out) == 1
    assert any("[0.123457, -1]" in ln for ln in out)
    if columns == "200":
        assert any("field" in ln and "value" in ln for ln in out[1:4])
    else:
        assert out[1:] == [f"dataset_sha256  {sha}", "n_episodes      15",
                           "key_dir         [0.123457, -1]", "missing"]  # fmt: skip
