"""Entry point of the `mpreg` command: one app, a sub-app or command per room.

Every command is a few lines over the Python API; bad input (MpregError) is printed as one
line on stderr with exit status 2 (see `mpreg.cli.common.App`). Command modules import
nothing heavy at module level, so `mpreg --help` stays instant.
"""

from __future__ import annotations

import typer

from mpreg.cli.common import App, Group


class _Root(Group):
    """The root group: commands in the order a study uses them."""

    ORDER = ("quickstart", "replicate", "demos", "train", "checkpoint", "rehearse", "run",
             "replay", "serve", "ledger", "report")  # fmt: skip


app = App(
    cls=_Root,
    help="mpreg: preregistered, trial-level replication of motion-prior regularization.",
)


def _register() -> None:
    import importlib

    for name in (
        "quickstart_cmd",
        "replicate_cmd",
        "demos_cmd",
        "train_cmd",
        "checkpoint_cmd",
        "rehearse_cmd",
        "run_cmd",
        "replay_cmd",
        "serve_cmd",
        "ledger_cmd",
        "report_cmd",
    ):
        try:
            module = importlib.import_module(f"mpreg.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"mpreg.cli.{name}":
                raise
            continue
        module.register(app)


_register()


def _print_version(value: bool) -> None:
    """``--version``: eager, so it answers before typer asks for a command."""
    if value:
        from mpreg.ledger.version import software_version

        typer.echo(software_version())
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False,
        "--version",
        help="Print the version and exit.",
        callback=_print_version,
        is_eager=True,
        expose_value=False,
    ),
) -> None:
    """mpreg: preregistered, trial-level replication of motion-prior regularization."""


def main() -> None:
    """Console-script entry point; stdout is line-buffered, so that in a log (`make demo >
    log`) each table lands under the step that printed it, not at exit."""
    import sys

    reconfigure = getattr(sys.stdout, "reconfigure", None)
    if reconfigure is not None:
        reconfigure(line_buffering=True)
    _fewer_collections()
    app()


def _fewer_collections() -> None:
    """Run Python's cyclic collector less often than its default (700, 10, 10): a command
    imports scipy, statsmodels and matplotlib (about 10^6 objects), and each full collection
    walks all of them. On study v3's report that was 0.2-0.4 s of about 5 s of CPU, with no
    change in peak memory (bench/bench_report.py --v3). Young cycles are still collected
    every 5 000 allocations."""
    import gc

    gc.set_threshold(5000, 20, 20)
