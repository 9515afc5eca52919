"""`mpreg replay TRIAL_ID`: re-simulate a logged sim trial, write its video and trajectory."""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    FormatOpt,
    LedgerOpt,
    cell_text,
    emit_output,
    emit_rows,
    note,
)


class Camera(str, Enum):
    scene = "scene"
    wrist = "wrist"
    both = "both"


def replay(
    trial_id: Annotated[int, typer.Argument(help="The trial's id in the ledger.")],
    out: Annotated[str, typer.Option("--out", help="Directory for the video and trajectory.")],
    camera: Annotated[
        Camera,
        typer.Option(help="scene (the cell's overview camera), wrist (eye-in-hand) or both."),
    ] = Camera.both,
    video: Annotated[bool, typer.Option(help="Write the video (--no-video: only the CSV).")] = (
        True
    ),
    unblind: Annotated[
        bool,
        typer.Option("--unblind", help="Replay a trial of a blinded study that is still running."),
    ] = False,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Re-simulate a logged sim trial: write its video and trajectory, check its outcome.

    The trial's seed, checkpoint (file checked against the ledger's sha256 before loading) and
    run parameters come from the ledger. Exit 1 when the replay does not reproduce the logged
    success, abort reason, phase reached, drawn condition and metrics (relative tolerance
    1e-6); refused (exit 2): real-robot and rehearsal trials, a missing or changed
    checkpoint file. The video is MP4 (imageio-ffmpeg) or else an animated GIF; the
    trajectory is a CSV, one row per policy step."""
    from mpreg.ledger.store import Ledger
    from mpreg.runner.replay import replay_trial

    with Ledger.open_for_reading(ledger) as lg:
        result = replay_trial(lg, trial_id, out, camera=camera.value if video else None,
                              unblind=unblind)  # fmt: skip
    doc = result.to_dict()
    row = {"trial_id": result.trial_id, "reproduced": result.reproduced,
           "success": result.replayed["success"], "abort_reason": result.replayed["abort_reason"],
           "phase_reached": result.replayed["phase_reached"],
           "video": doc["video"]["path"] if doc["video"] else None,
           "trajectory": doc["trajectory"]}  # fmt: skip
    emit_output(fmt, doc, [row], table=lambda: _table(doc))
    if result.video is not None:
        note(f"video: {result.video.path} ({result.video.format}, {result.video.frames} frames "
             f"at {result.video.fps} fps)")  # fmt: skip
    if not result.reproduced:
        note(f"mpreg: error: trial {trial_id} was NOT reproduced: " + "; ".join(result.differences))
        raise typer.Exit(1)
    note(f"trial {trial_id} reproduced: same outcome, drawn condition and metrics (rel. tol. "
         f"{doc['tolerance']['metrics_rtol']:g})")  # fmt: skip


def _table(doc: dict[str, Any]) -> None:
    """The replay as a table: each compared field as logged and as replayed (``differs``
    marks where they part), then the files it wrote."""
    logged, replayed = doc["logged"], doc["replayed"]
    differing = {d.split(":", 1)[0] for d in doc["differences"]}
    pairs = [(k, logged[k], replayed[k]) for k in ("success", "abort", "abort_reason",
                                                    "phase_reached")]  # fmt: skip
    pairs += [(k, v, (replayed.get("metrics") or {}).get(k)) for k, v in logged["metrics"].items()]
    drawn = replayed.get("realised") or {}
    pairs += [(f"drawn {k}", v, drawn.get(k)) for k, v in (logged.get("realised") or {}).items()]
    rows = [{"field": k, "logged": cell_text(a), "replayed": cell_text(b),
             "differs": "yes" if k in differing else ""} for k, a, b in pairs]  # fmt: skip
    verdict = "reproduced" if doc["reproduced"] else "NOT reproduced"
    emit_rows(rows, "table", ["field", "logged", "replayed", "differs"],
              title=f"trial {doc['trial_id']}: {verdict}")  # fmt: skip
    if doc["video"] is not None:
        typer.echo(f"video: {doc['video']['path']}")
    if doc["trajectory"] is not None:
        typer.echo(f"trajectory: {doc['trajectory']}")


def register(app: typer.Typer) -> None:
    """Attach `mpreg replay` to the root app."""
    app.command("replay")(replay)
