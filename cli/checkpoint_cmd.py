"""`mpreg checkpoint loss`: a training's loss curve from its checkpoint's loss history."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    App,
    FormatOpt,
    LedgerOpt,
    emit_output,
    fail,
    note,
)

checkpoint_app = App(help="Policy checkpoints: what a training left behind.")


def _checkpoint_file(ref: str, ledger: str) -> Path:
    """A file path as given; else a ledger checkpoint (id or sha256), its file checked."""
    path = Path(ref)
    if path.is_file():
        return path
    if "/" in ref or path.suffix:
        raise fail(f"checkpoint file not found: {ref}")
    from mpreg.ledger.store import Ledger
    from mpreg.policy.checkpoint import checkpoint_sha256

    with Ledger.open_for_reading(ledger) as lg:
        ck = lg.checkpoint(ref)
    if ck is None:
        raise fail(f"no checkpoint file {ref} and no checkpoint {ref!r} in the ledger")
    if not ck.get("path") or not Path(ck["path"]).is_file():
        raise fail(f"checkpoint {ck['sha256'][:12]}'s file is missing: {ck.get('path')}")
    actual = checkpoint_sha256(ck["path"])
    if actual != ck["sha256"]:
        raise fail(f"checkpoint {ck['path']} has sha256 {actual[:12]}, the ledger expects "
                   f"{ck['sha256'][:12]}")  # fmt: skip
    return Path(ck["path"])


@checkpoint_app.command("loss")
def loss(
    checkpoint: Annotated[
        str, typer.Argument(help="A checkpoint file, or a ledger checkpoint id or sha256.")
    ],
    out: Annotated[
        str | None, typer.Option("--out", help="Write the loss curve here (.png, .svg, .pdf).")
    ] = None,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Print a training's loss history (each term per logging window), and plot it with --out.

    Read from the checkpoint's `loss_history` with the safe reader (tensors and plain data
    only: a file that asks to run code is refused)."""
    from mpreg.policy.loss_curve import loss_history, plot_loss, terms_of

    path = _checkpoint_file(checkpoint, ledger)
    about, rows = loss_history(path)
    columns = ["iteration", *terms_of(rows)]
    emit_output(fmt, {**about, "loss_history": rows}, rows, columns,
                title=f"loss history of {about['setting']} seed {about['training_seed']} "
                      f"({about['sha256'][:12]})")  # fmt: skip
    if out is not None:
        note(f"loss curve: {plot_loss(about, rows, out)}")


def register(app: typer.Typer) -> None:
    """Attach `mpreg checkpoint` to the root app."""
    app.add_typer(checkpoint_app, name="checkpoint")
