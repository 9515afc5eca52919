"""`mpreg quickstart`: the paper's Fig. 2, then a small preregistered study end to end."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from mpreg.cli.common import DEFAULT_FORMAT, Format, FormatOpt, QuietOpt, emit_output, emit_rows


def quickstart(
    out: Annotated[Path, typer.Option(help="Output directory (its study/ is recreated).")] = (
        Path("out")
    ),
    demos: Annotated[int, typer.Option(min=2, help="Demonstrations to record.")] = 15,
    iterations: Annotated[
        int | None,
        typer.Option(min=1, help="Training iterations per checkpoint (default: preset)."),
    ] = None,
    workers: Annotated[int, typer.Option(help="Sim worker processes (0: one per core).")] = 0,
    protocol: Annotated[
        Path | None, typer.Option(help="Protocol TOML (default: the shipped smoke protocol).")
    ] = None,
    competence: Annotated[
        bool,
        typer.Option(
            help="Step 10: train one `neither` policy with the cpu preset (minutes) and roll it "
            "out on `seen`, so the quickstart shows what a trained policy does."
        ),
    ] = True,
    competence_iterations: Annotated[
        int | None,
        typer.Option(min=1, help="Step 10's training iterations (default: the preset's, 12 000)."),
    ] = None,
    competence_trials: Annotated[
        int, typer.Option(min=1, help="Step 10's rollouts on `seen`.")
    ] = 20,
    quiet: QuietOpt = False,
    fmt: FormatOpt = DEFAULT_FORMAT,
) -> None:
    """Reproduce Fig. 2, then run a small preregistered study end to end in a fresh ledger.

    Steps: the paper's counts -> Fig. 2; sample ledger; demos -> train -> lock -> schedule ->
    run -> check -> report -> verdict; then one `neither` policy trained with the cpu preset
    and rolled out on `seen`; prints where everything is and the ledger head.
    """
    from mpreg.runner.quickstart import QuickstartConfig, print_summary, run_quickstart

    cfg = QuickstartConfig(
        out=out,
        demos=demos,
        iterations=iterations,
        workers=workers,
        progress=not quiet,
        competence=competence,
        competence_iterations=competence_iterations,
        competence_trials=competence_trials,
    )
    if protocol is not None:
        cfg.protocol = protocol
    result = run_quickstart(cfg)
    cols = ["setting", "successes", "trials", "rate", "wilson_low", "wilson_high"]
    # csv: the quickstart study's success per setting (the json has everything)
    rows = result["report"]["settings"]
    emit_output(fmt, result, rows, cols, table=lambda: _tables(result, cols))
    if fmt is not Format.json:
        print_summary(result)  # on stderr


def _tables(result: dict[str, Any], cols: list[str]) -> None:
    """The table layout: the paper's Fig. 2 counts and decomposition, then the study's."""
    fmt = Format.table
    emit_rows(result["paper"]["settings"], fmt, cols, title="Paper (Fig. 2): pooled success")
    f = result["paper"]["factorial"]
    emit_rows([{"effect": k, "estimate_pp": f[k]["estimate"], "low": f[k]["low"],
                "high": f[k]["high"]}
               for k in ("main_effect_jerk", "main_effect_curvature", "interaction")],
              fmt, title="Paper: 2x2 decomposition (percentage points)")  # fmt: skip
    emit_rows(result["report"]["settings"], fmt, cols, title="Quickstart study (smoke preset)")
    emit_rows([{"hypothesis": h.get("name"), "estimate": h.get("estimate"),
                "low": h.get("low"), "high": h.get("high"), "p_value": h.get("p_value")}
               for h in result["verdict"].get("hypotheses", [])],
              fmt, title="Quickstart verdict")  # fmt: skip
    c = result.get("competence")
    if c:
        emit_rows([{k: c[k] for k in ("setting", "preset", "iterations", "condition",
                                      "successes", "trials", "rate", "wilson_low",
                                      "wilson_high")}],
                  fmt, title="A trained policy (outside the ledger)")  # fmt: skip


def register(app: typer.Typer) -> None:
    """Attach `mpreg quickstart` to the root app."""
    app.command("quickstart")(quickstart)
