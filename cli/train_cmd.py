"""`mpreg train`: train one policy for a setting and seed (torch is imported inside)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import App, note


def train_command(
    setting: Annotated[
        str,
        typer.Option(
            "--setting", help="Table I setting: full, jerk_only, curvature_only, neither, generic."
        ),
    ],
    seed: Annotated[int, typer.Option("--seed", help="Training seed.")],
    demos: Annotated[Path, typer.Option("--demos", help="Demonstration dataset directory.")],
    preset: Annotated[str, typer.Option("--preset", help="smoke, cpu or paper.")] = "cpu",
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Output directory (default runs/<preset>/<setting>/seed<K>); "
            "an interrupted run there is resumed.",
        ),
    ] = None,
    ledger: Annotated[
        str | None, typer.Option("--ledger", help="Register the checkpoint in this ledger URL.")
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
    from mpreg.ledger.errors import MpregError
    from mpreg.policy.config import check_setting
    from mpreg.policy.config import preset as get_preset

    check_setting(setting)
    overrides: dict[str, object] = {}
    if iterations is not None:
        overrides["iterations"] = iterations
    if device is not None:
        overrides["device"] = device
    cfg = get_preset(preset, **overrides)
    if not demos.exists():
        raise MpregError(f"demonstrations directory not found: {demos}")
    out_dir = out if out is not None else Path("runs") / preset / setting / f"seed{seed}"

    from mpreg.policy.train import train

    result = train(cfg, demos, out_dir, setting, seed, progress=not quiet, ledger_url=ledger)
    if result.resumed_from:
        note(f"resumed at iteration {result.resumed_from}")
    if ledger:
        note(f"registered in {ledger}")
    sys.stdout.write(f"{result.checkpoint}\t{result.sha256}\n")


def register(app: App) -> None:
    app.command("train")(train_command)
