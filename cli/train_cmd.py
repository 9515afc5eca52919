"""`mpreg train`: train one policy for a setting and seed (torch is imported inside)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import App, note
from mpreg.ledger.defaults import LEDGER_ENV


def train_command(
    demos: Annotated[
        Path | None,
        typer.Option(
            "--demos",
            help="Demonstration dataset directory (with --locked, default: the shipped copy of "
            "the protocol's pinned dataset).",
        ),
    ] = None,
    setting: Annotated[
        str | None,
        typer.Option(
            "--setting", help="Table I setting: full, jerk_only, curvature_only, neither, generic."
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Training seed.")] = None,
    locked: Annotated[
        bool,
        typer.Option(
            "--locked",
            help="Train every setting x training seed of the ledger's locked protocol, with "
            "its weights and preset, and register each (needs --ledger).",
        ),
    ] = False,
    workers: Annotated[
        int, typer.Option("--workers", min=1, help="With --locked: trainings in parallel.")
    ] = 1,
    preset: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="smoke, cpu, cpu-object, cpu-image or paper (docs/policy.md; default cpu; "
            "with --locked, the protocol's).",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Output directory (default runs/<preset>/<setting>/seed<K>); "
            "an interrupted run there is resumed.",
        ),
    ] = None,
    ledger: Annotated[
        str | None,
        typer.Option(
            "--ledger",
            envvar=LEDGER_ENV,
            help="Register the checkpoint in this ledger URL (none given: not registered).",
        ),
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option("--iterations", min=1, help="Override the preset's iteration count."),
    ] = None,
    device: Annotated[
        str | None, typer.Option("--device", help="Override the preset's device (cpu, cuda).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Train a diffusion policy; prints the checkpoint path and its sha256 on stdout."""
    from mpreg.ledger.errors import MpregError, display_url
    from mpreg.policy.config import check_setting
    from mpreg.policy.config import preset as get_preset

    if demos is not None and not demos.exists():
        raise MpregError(f"demonstrations directory not found: {demos}")
    if locked:
        if ledger is None or setting is not None or seed is not None:
            raise MpregError("--locked needs --ledger and takes no --setting/--seed")
        from mpreg.runner.study import train_protocol

        ids = train_protocol(
            ledger,
            demos,
            out or Path("runs") / "locked",
            preset_name=preset,
            iterations=iterations,
            progress=not quiet,
            workers=workers,
        )
        note(f"{len(ids)} checkpoints registered in {display_url(ledger)}")
        sys.stdout.write("".join(f"{i}\n" for i in ids))
        return
    if setting is None or seed is None:
        raise MpregError("give --setting and --seed (or --locked to train a locked protocol)")
    if demos is None:
        raise MpregError("give --demos DIR (a dataset from mpreg demos record)")
    check_setting(setting)
    preset = preset or "cpu"
    overrides: dict[str, object] = {}
    if iterations is not None:
        overrides["iterations"] = iterations
    if device is not None:
        overrides["device"] = device
    cfg = get_preset(preset, **overrides)
    out_dir = out if out is not None else Path("runs") / preset / setting / f"seed{seed}"

    from mpreg.policy.train import train

    result = train(cfg, demos, out_dir, setting, seed, progress=not quiet, ledger_url=ledger)
    if result.resumed_from:
        note(f"resumed at iteration {result.resumed_from}")
    if ledger:
        note(f"registered in {display_url(ledger)}")
    sys.stdout.write(f"{result.checkpoint}\t{result.sha256}\n")


def register(app: App) -> None:
    app.command("train")(train_command)
