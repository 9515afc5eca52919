"""Every command's `--help` reads at 80 columns: each option has help, its names are shown
whole, no flag shows a type, progress has one spelling, the root lists a study's order."""

from __future__ import annotations

from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from mpreg.cli.main import app

ENV = {"COLUMNS": "80", "NO_COLOR": "1", "TERM": "dumb", "_TYPER_FORCE_DISABLE_TERMINAL": "1"}


def _commands() -> dict[str, Any]:
    out: dict[str, Any] = {}

    def walk(cmd: Any, prefix: list[str]) -> None:
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            path = [*prefix, name]
            out[" ".join(path)] = sub
            if getattr(sub, "commands", None):
                walk(sub, path)

    walk(typer.main.get_command(app), [])
    return out


COMMANDS = _commands()


def _help(path: str) -> str:
    res = CliRunner().invoke(app, [*path.split(), "--help"], env=ENV, prog_name="mpreg")
    assert res.exit_code == 0, res.output
    return res.stdout


def _options(cmd: Any) -> list[Any]:
    return [p for p in cmd.params if p.param_type_name == "option" and not p.hidden]


@pytest.mark.parametrize("path", sorted(COMMANDS))
def test_every_option_has_help_and_reads_at_80_columns(path):
    cmd = COMMANDS[path]
    text = _help(path)
    assert "<bool>" not in text, path
    for line in text.splitlines():
        assert len(line) <= 80, f"{path}: {line!r}"
    for p in _options(cmd):
        assert p.help and p.help.strip(), f"`mpreg {path}` option {p.opts} has no help"
        for name in [*p.opts, *p.secondary_opts]:
            assert name in text, f"`mpreg {path} --help` does not show {name} whole"
    for p in cmd.params:
        if p.param_type_name == "argument":
            assert getattr(p, "help", None), f"`mpreg {path}` argument {p.name} has no help"


def test_progress_has_one_spelling():
    shown = {}
    for path, cmd in COMMANDS.items():
        for p in _options(cmd):
            shown.setdefault(path, set()).update(p.opts + p.secondary_opts)
    assert not [path for path, names in shown.items() if "--progress" in names], shown
    for path in ("run", "train", "quickstart", "demos record", "report"):
        assert {"--quiet", "-q"} <= shown[path], path


def test_old_progress_flag_still_works(tmp_path):
    """`demos record --no-progress` (the old spelling, hidden) is still accepted."""
    res = CliRunner().invoke(
        app, ["demos", "record", "--out", str(tmp_path / "d"), "--n", "0", "--no-progress"]
    )
    assert "No such option" not in res.output
    assert "n must be >= 1" in res.output


def test_root_help_lists_commands_in_workflow_order():
    text = _help("").split("Commands:", 1)[1]
    firsts = [ln.split()[0] for ln in text.splitlines() if ln.startswith("  ") and ln[2] != " "]
    assert firsts == [
        "quickstart", "replicate", "demos", "train", "checkpoint", "rehearse", "run", "replay",
        "serve", "ledger", "report"
    ]  # fmt: skip
    assert "Reproduce Fig. 2, then run" in text  # whole first sentences, not cut at "Fig."
