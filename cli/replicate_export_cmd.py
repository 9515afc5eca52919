"""`mpreg replicate export`: the locked protocol as an OSF-ready preregistration document."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import DEFAULT_LEDGER, LedgerOpt, note


def export(
    protocol_id: Annotated[
        int | None, typer.Option("--protocol-id", help="Default: the protocol in force.")
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", "-o", help="Markdown file to write (default: stdout).", dir_okay=False
        ),
    ] = None,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Render the locked protocol (canonical text, sha256, UTC lock time) as Markdown under
    OSF's preregistration headings, its `[identity] registration` URL or DOI first."""
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.protocol_export import export_markdown
    from mpreg.ledger.store import Ledger

    with Ledger.open_for_reading(ledger, verify=True) as lg:
        locked = locked_protocol(lg, protocol_id)
        doc = export_markdown(locked)
    if out is None:
        sys.stdout.write(doc)
        return
    tmp = out.with_name(f".{out.name}.partial")
    tmp.write_text(doc, encoding="utf-8")
    tmp.replace(out)  # whole or not at all
    registered = locked.protocol.identity.registration or "no registration stated yet"
    note(f"wrote {out}: protocol {locked.id}, sha256 {locked.sha256[:12]}, {registered}")
