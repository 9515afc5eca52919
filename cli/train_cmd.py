"""`mpreg train`: train one policy for a setting and seed (torch is imported inside)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import App, ledger_url, note
from mpreg.ledger.defaults import LEDGER_ENV

DemosOpt = Annotated[
    Path | None,
    typer.Option(
        "--demos",
        help="Demonstration dataset directory (with --locked, default: the shipped copy of "
        "the protocol's pinned dataset).",
    ),
]
SettingOpt = Annotated[
    str | None,
    typer.Option(
        "--setting", help="Table I setting: full, jerk_only, curvature_only, neither, generic."
    ),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Training seed.")]
LockedOpt = Annotated[
    bool,
    typer.Option(
        "--locked",
        help="Train every setting x training seed of the ledger's locked protocol, with "
        "its weights and preset, and register each (needs --ledger).",
    ),
]
WorkersOpt = Annotated[
    int, typer.Option("--workers", min=1, help="With --locked: trainings in parallel.")
]
EnsembleOpt = Annotated[
    int | None,
    typer.Option(
        "--ensemble",
        min=1,
        help="With --locked: train up to K runs with the same loss terms as one batched "
        "computation (each still its own run; recorded as ensemble K in each checkpoint). "
        "Default: the protocol's design.training_mode; another needs --deviation.",
    ),
]
ExecutorOpt = Annotated[
    str,
    typer.Option(
        "--executor",
        help="With --locked: where trainings run: process (a pool of --workers), serial, "
        "or ray (Ray tasks; local Ray unless --ray-address).",
    ),
]
RayAddressOpt = Annotated[
    str | None,
    typer.Option("--ray-address", help="With --executor ray: the cluster to join."),
]
NumCpusOpt = Annotated[
    float,
    typer.Option("--num-cpus", min=0.01, help="With --executor ray: CPUs per training task."),
]
NumGpusOpt = Annotated[
    float,
    typer.Option("--num-gpus", min=0, help="With --executor ray: GPUs per training task."),
]
ReclaimOpt = Annotated[
    bool,
    typer.Option(
        "--reclaim",
        help="With --locked: claim trainings held by trainers on other hosts (they are gone).",
    ),
]
DeviationOpt = Annotated[
    str | None,
    typer.Option(
        "--deviation",
        help="With --locked: the reason for training otherwise than the protocol says "
        "(--iterations, --preset or --ensemble); recorded in each checkpoint.",
    ),
]
PresetOpt = Annotated[
    str | None,
    typer.Option(
        "--preset",
        help="smoke, cpu, cpu-object, cpu-image or paper (docs/policy.md; default cpu; "
        "with --locked, the protocol's).",
    ),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="Output directory (default runs/<preset>/<setting>/seed<K>); "
        "an interrupted run there is resumed.",
    ),
]
RegisterLedgerOpt = Annotated[
    str | None,
    typer.Option(
        "--ledger",
        envvar=LEDGER_ENV,
        help="Register the checkpoint in this ledger URL or SQLite file (none given: not "
        "registered).",
        callback=ledger_url,
    ),
]
IterationsOpt = Annotated[
    int | None,
    typer.Option("--iterations", min=1, help="Override the preset's iteration count."),
]
DeviceOpt = Annotated[
    str | None,
    typer.Option(
        "--device",
        help="Override the preset's device (cpu, cuda); with --locked, recorded in each "
        "checkpoint as a deviation.",
    ),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]


def train_command(
    demos: DemosOpt = None,
    setting: SettingOpt = None,
    seed: SeedOpt = None,
    locked: LockedOpt = False,
    workers: WorkersOpt = 1,
    ensemble: EnsembleOpt = None,
    executor: ExecutorOpt = "process",
    ray_address: RayAddressOpt = None,
    num_cpus: NumCpusOpt = 1.0,
    num_gpus: NumGpusOpt = 0.0,
    reclaim: ReclaimOpt = False,
    deviation: DeviationOpt = None,
    preset: PresetOpt = None,
    out: OutOpt = None,
    ledger: RegisterLedgerOpt = None,
    iterations: IterationsOpt = None,
    device: DeviceOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train a diffusion policy; prints the checkpoint path and its sha256 on stdout."""
    from mpreg.ledger.errors import MpregError

    if demos is not None and not demos.exists():
        raise MpregError(f"demonstrations directory not found: {demos}")
    if locked:
        if ledger is None or setting is not None or seed is not None:
            raise MpregError("--locked needs --ledger and takes no --setting/--seed")
        if executor not in ("process", "serial", "ray"):
            raise MpregError(f"unknown --executor {executor!r} (process, serial, ray)")
        from mpreg.runner.study import train_protocol, training_progress

        ids = train_protocol(
            ledger,
            demos,
            out or Path("runs") / "locked",
            preset_name=preset,
            iterations=iterations,
            progress=not quiet,
            workers=workers,
            ensemble=ensemble,
            executor=executor,
            ray_address=ray_address,
            num_cpus=num_cpus,
            num_gpus=num_gpus,
            device=device,
            deviation=deviation,
            reclaim=reclaim,
        )
        note(training_progress(ledger, len(ids)))
        sys.stdout.write("".join(f"{i}\n" for i in ids))
        return
    locked_only = {"--ensemble": ensemble not in (None, 1), "--executor": executor != "process",
                   "--ray-address": ray_address is not None, "--reclaim": reclaim,
                   "--deviation": deviation is not None, "--workers": workers != 1}  # fmt: skip
    given = [name for name, on in locked_only.items() if on]
    if given:
        raise MpregError(f"{', '.join(given)} only apply with --locked")
    _train_one(demos, setting, seed, preset, out, ledger, iterations, device, quiet)


def _train_one(
    demos: Path | None,
    setting: str | None,
    seed: int | None,
    preset: str | None,
    out: Path | None,
    ledger: str | None,
    iterations: int | None,
    device: str | None,
    quiet: bool,
) -> None:
    """`mpreg train --setting S --seed K`: one solo training, registered when a ledger is given."""
    from mpreg.ledger.errors import MpregError, display_url
    from mpreg.policy.config import check_setting
    from mpreg.policy.config import preset as get_preset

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
    """Attach `mpreg train` to the root app."""
    app.command("train")(train_command)
