"""The README's CLI reference is the commands' own `--help` (regenerate it if this fails)."""

from __future__ import annotations

from pathlib import Path

from mpreg.cli.reference import END, START, render, splice

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_cli_reference_in_sync():
    text = README.read_text()
    assert START in text and END in text
    assert splice(text, render()) == text, (
        "README CLI reference is stale: run `python -m mpreg.cli.reference README.md`"
    )


def test_every_command_documented():
    block = README.read_text().split(START, 1)[1].split(END, 1)[0]
    for cmd in (
        "mpreg ledger import",
        "mpreg report",
        "mpreg replicate verdict",
        "mpreg run",
        "mpreg train",
        "mpreg demos record",
        "mpreg quickstart",
    ):
        assert f"#### `{cmd}`" in block, cmd
