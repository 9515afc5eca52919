"""`mpreg demos`: record scripted demonstrations in the MuJoCo cell and inspect datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    App,
    FormatOpt,
    QuietOpt,
    emit_output,
    note,
    print_fields,
)

demos_app = App(help="Scripted demonstrations in the MuJoCo stand-in cell.")


@demos_app.command("record")
def record(
    out: Annotated[Path, typer.Option("--out", help="Output directory (must be empty).")],
    n: Annotated[int, typer.Option("--n", help="Number of successful demonstrations.")] = 15,
    seed: Annotated[int, typer.Option("--seed", help="Base seed of the episode seeds.")] = 0,
    condition: Annotated[str, typer.Option("--condition", help="Condition class.")] = "seen",
    obs_mode: Annotated[str, typer.Option("--obs-mode", help="state or image.")] = "state",
    image_size: Annotated[int, typer.Option("--image-size", help="Image side (px).")] = 96,
    disturbance: Annotated[
        float | None,
        typer.Option(
            "--disturbance",
            help="Record the recovery demonstrator with DART-style disturbances of the "
            "executed motion at this level (labels stay its commands; docs/sim.md).",
        ),
    ] = None,
    quiet: QuietOpt = False,
    progress: Annotated[  # the old spelling, kept working but not shown
        bool | None, typer.Option("--progress/--no-progress", hidden=True)
    ] = None,
) -> None:
    """Record N successful demonstrations; prints the dataset hash on stdout.

    When mpreg ships a dataset of the same recipe (data/demos/), says on stderr whether this
    recording is bit-identical to it, within tolerance (max abs difference) or different."""
    from mpreg.sim.demos import compare_demos, load_demos, record_demos, shipped_for_recipe

    ds = record_demos(
        out,
        n=n,
        seed=seed,
        condition=condition,
        obs_mode=obs_mode,
        image_size=image_size,
        progress=(not quiet) if progress is None else progress,
        disturbance=disturbance,
    )
    tries = len(ds.attempts)
    note(f"wrote {len(ds)} episodes ({tries} attempts) to {out}")
    shipped = shipped_for_recipe(n, seed, condition, obs_mode, image_size, disturbance)
    if shipped is not None:
        cmp = compare_demos(ds, load_demos(shipped.path))
        note(f"compared with the shipped data/demos/{shipped.name} ({shipped.sha256[:12]}...): "
             f"{cmp.line()}")  # fmt: skip
    typer.echo(ds.sha256)


@demos_app.command("info")
def info(
    directory: Annotated[Path, typer.Argument(help="Dataset directory.")],
    fmt: FormatOpt = DEFAULT_FORMAT,
) -> None:
    """Verify a dataset's hash and print a summary (a table; `--format json` for scripts)."""
    from mpreg.sim.demos import load_demos

    ds = load_demos(directory)
    lengths = [int(e["action"].shape[0]) for e in ds.episodes]
    doc = {
        "path": str(directory),
        "dataset_sha256": ds.sha256,
        "n_episodes": len(ds),
        "obs_mode": ds.meta.get("obs_mode"),
        "condition": ds.meta.get("condition"),
        "policy_hz": ds.meta.get("policy_hz"),
        "state_dim": len(ds.meta.get("state_names", [])),
        "action_dim": len(ds.meta.get("action_names", [])),
        "steps_total": sum(lengths),
        "steps_min": min(lengths),
        "steps_max": max(lengths),
        "attempts": len(ds.attempts),
        "demonstrator": ds.meta.get("demonstrator", "scripted"),
        "disturbance_level": (ds.meta.get("disturbance") or {}).get("level"),
        "software": ds.meta.get("software"),
    }
    emit_output(fmt, doc, [doc], table=lambda: print_fields(doc, title=str(directory)))


def register(app: typer.Typer) -> None:
    """Add the `demos` group to the main app."""
    app.add_typer(demos_app, name="demos")
