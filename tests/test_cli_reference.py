"""docs/cli.md is the commands' own `--help` (regenerate it if this fails)."""

from __future__ import annotations

from pathlib import Path

from mpreg.cli.reference import END, START, render, splice

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs" / "cli.md"
README = ROOT / "README.md"


def test_cli_reference_in_sync():
    text = REFERENCE.read_text()
    assert START in text and END in text
    assert splice(text, render()) == text, (
        "docs/cli.md is stale: run `python -m mpreg.cli.reference docs/cli.md`"
    )


def test_every_command_documented():
    block = REFERENCE.read_text().split(START, 1)[1].split(END, 1)[0]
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


def test_readme_is_short_and_points_at_the_docs():
    """The README stays a newcomer's page (<= 400 lines); the references live in docs/."""
    text = README.read_text()
    assert len(text.splitlines()) <= 400
    assert START not in text
    for doc in ("docs/README.md", "docs/cli.md", "docs/ledger.md", "docs/architecture.md"):
        assert doc in text, doc
        assert (ROOT / doc).is_file(), doc
