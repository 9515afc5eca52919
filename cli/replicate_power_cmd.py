"""`mpreg replicate power`: the command and its tables; what it computes, with its defaults
and rules, is ``analysis.power_plan.plan`` (registered by ``cli/replicate_cmd.py``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    FormatOpt,
    LedgerOpt,
    emit_output,
    emit_rows,
)


def power(
    protocol: Annotated[
        Path | None,
        typer.Option(
            "--protocol",
            help="Protocol TOML or a shipped protocol's name (default: the ledger's locked one).",
        ),
    ] = None,
    p0: Annotated[float | None, typer.Option("--p0", help="Control success rate.")] = None,
    p1: Annotated[float | None, typer.Option("--p1", help="Treatment success rate.")] = None,
    alpha: Annotated[
        float | None,
        typer.Option("--alpha", help="Significance level (default: protocol's, else 0.05)."),
    ] = None,
    n: Annotated[
        int | None, typer.Option("--n", help="Trials per arm (default: protocol's, else 80).")
    ] = None,
    icc: Annotated[
        float | None,
        typer.Option("--icc", help="Between-training-run intraclass correlation of success."),
    ] = None,
    between_run_variance: Annotated[
        float | None,
        typer.Option(
            "--between-run-variance",
            help="Variance of the training runs' success probabilities (ICC = it / p(1-p) at "
            "the mean of p0 and p1).",
        ),
    ] = None,
    icc_from_ledger: Annotated[
        bool,
        typer.Option(
            "--icc-from-ledger",
            help="Estimate the ICC from the ledger's training runs (the report's trials).",
        ),
    ] = False,
    runs: Annotated[
        int | None,
        typer.Option("--runs", help="Training runs per setting (default: protocol's, else 1)."),
    ] = None,
    grid_runs: Annotated[
        str | None,
        typer.Option("--grid-runs", help="Runs per setting for the grid, e.g. 2,3,4,6,8,12."),
    ] = None,
    grid_trials: Annotated[
        str | None,
        typer.Option("--grid-trials", help="Trials per run for the grid, e.g. 10,20,40,80,160."),
    ] = None,
    independent: Annotated[
        bool,
        typer.Option(
            "--independent",
            help="Every trial independent, although the protocol declares training runs "
            "(optimistic; by default such a protocol's power is shown by between-run ICC).",
        ),
    ] = False,
    simulate: Annotated[
        int,
        typer.Option(
            "--simulate",
            help="With a between-run term: also simulate this many beta-binomial studies at the "
            "ICC for the run-level t-test's power and runs needed (0: closed form only).",
        ),
    ] = 0,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Sample size per arm and power of the primary hypothesis, over a range of effects;
    with --icc, --between-run-variance or --icc-from-ledger, with the design effect of
    training runs and a grid of runs per setting x trials per run."""
    from mpreg.analysis.power_plan import plan

    res = plan(
        _protocol(protocol, ledger), p0=p0, p1=p1, alpha=alpha, n=n, icc=icc,
        between_run_variance=between_run_variance,
        icc_from_ledger=ledger if icc_from_ledger else None, runs=runs, grid_runs=grid_runs,
        grid_trials=grid_trials, independent=independent, simulate=simulate,
    )  # fmt: skip
    if "clustering_by_icc" in res:
        rows = _by_icc_rows(res["clustering_by_icc"])
        emit_output(fmt, res, rows, table=lambda: _print_by_icc(res, rows))
    elif "clustering" in res:
        emit_output(fmt, res, res["clustering"]["grid"], table=lambda: _print_power(res))
    else:
        emit_output(fmt, res, res["effects"], table=lambda: _print_power(res))


def _protocol(protocol: Path | None, ledger: str) -> Any:
    """The protocol to plan: the one named, else the ledger's locked one, else None (no
    ledger yet, or none locked: the defaults; a damaged ledger is an error)."""
    from mpreg.ledger.errors import NotFoundError
    from mpreg.ledger.protocol import load_protocol, locked_protocol

    if protocol is not None:
        from mpreg.data import resolve_protocol

        return load_protocol(resolve_protocol(protocol))
    from mpreg.cli.replicate_cmd import _open

    try:
        with _open(ledger, reading=True) as lg:
            if lg.protocols():
                return locked_protocol(lg).protocol
    except NotFoundError:
        pass
    return None


def _by_icc_rows(cs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per planning ICC: design effect, effective trials, power both sidednesses."""
    rows = []
    for c in cs:
        power = {f["sidedness"]: f["value"] for f in c["figures"]}
        rows.append(
            {"icc": c["icc"], "runs_per_setting": c["runs_per_setting"],
             "trials_per_run": c["trials_per_run"], "design_effect": c["design_effect"],
             "effective_trials_per_arm": c["effective_trials_per_arm"],
             "power_one_sided": power["one-sided"], "power_two_sided": power["two-sided"]}
        )  # fmt: skip
    return rows


def _print_by_icc(res: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    c = res["clustering_by_icc"][0]
    typer.echo(
        f"power: p0 {res['p0']:.4g} -> p1 {res['p1']:.4g}, alpha {res['alpha']:g}; the "
        f"protocol's {c['runs_per_setting']} training runs x {c['trials_per_run']:g} trials per "
        f"arm, by between-run ICC (none given: --icc V, --icc-from-ledger, or --independent "
        f"for the unclustered figures); source: {res['source']}"
    )
    table = [
        {"icc": f"{r['icc']:g}", "design_effect": f"{r['design_effect']:.3f}",
         "effective_trials": f"{r['effective_trials_per_arm']:.1f}",
         "one-sided": f"{r['power_one_sided']:.3f}",
         "two-sided": f"{r['power_two_sided']:.3f}"}
        for r in rows
    ]  # fmt: skip
    emit_rows(table, "table", list(table[0]), title="power per arm by between-run ICC")
    typer.echo(f"method: {c['method']}")


def _print_power(res: dict[str, Any]) -> None:
    from mpreg.cli.replicate_cmd import _pct

    head = (
        f"power: p0 {res['p0']:.4g} -> p1 {res['p1']:.4g} (h = {res['effect_size_h']:.4f}), "
        f"alpha {res['alpha']:g}, {res['trials_per_arm']} trials per arm; primary hypothesis "
        f"is {res['primary_sidedness']}; source: {res['source']}"
    )
    rows = [
        {"figure": f["figure"], "sidedness": f["sidedness"],
         "value": f"{f['value']:.3f}" if f["value"] < 1.5 else f"{f['value']:.1f} "
         f"(round up: {f['rounded_up']})"}
        for f in res["figures"]
    ]  # fmt: skip
    emit_rows(rows, "table", ["figure", "sidedness", "value"], title=head)
    grid = [
        {"p0": f"{g['p0']:.4g}", "p1": f"{g['p1']:.4g}",
         "difference_pp": _pct(g["difference"], True),
         "h": f"{g['h']:.4f}", "power_one_sided": f"{g['power_one_sided']:.3f}",
         "power_two_sided": f"{g['power_two_sided']:.3f}",
         f"n_{res['target_power']:.0%}_one_sided": g["n_one_sided"],
         f"n_{res['target_power']:.0%}_two_sided": g["n_two_sided"]}
        for g in res["effects"]
    ]  # fmt: skip
    if grid:
        title = f"power at {res['trials_per_arm']} per arm over a range of effects"
        emit_rows(grid, "table", list(grid[0]), title=title)
    typer.echo(f"method: {res['method']}")
    if res.get("clustering"):
        _print_clustering(res)
    sys.stdout.flush()


def _print_clustering(res: dict[str, Any]) -> None:
    c = res["clustering"]
    head = (
        f"training runs: ICC {c['icc']:.4g} ({c['icc_source']}); {c['runs_per_setting']} runs "
        f"x {c['trials_per_run']:g} trials per arm: design effect {c['design_effect']:.3f}, "
        f"effective trials per arm {c['effective_trials_per_arm']:.1f} of {c['trials_per_arm']:g}"
    )
    if c["icc_used"] != c["icc"]:
        head += " (a negative ICC estimate is planned as 0)"
    rows = [
        {"figure": f["figure"], "sidedness": f["sidedness"], "power": f"{f['value']:.3f}",
         "without_clustering": "" if f["without_clustering"] is None
         else f"{f['without_clustering']:.3f}"}
        for f in c["figures"]
    ]  # fmt: skip
    emit_rows(rows, "table", ["figure", "sidedness", "power", "without_clustering"], title=head)
    m = c["trials_per_run"]
    need = [
        {"sidedness": q["sidedness"],
         "effective_trials": f"{q['effective_trials_per_arm']:.1f}",
         f"runs_at_{m:g}_per_run": q["runs_needed_at_trials_per_run"],
         f"trials_per_run_at_{c['runs_per_setting']}_runs":
             "unreachable (max effective "
             f"{q['max_effective_trials_at_runs']:.1f})"
             if q["trials_per_run_needed_at_runs"] is None
             else q["trials_per_run_needed_at_runs"]}
        for q in c["required"]
    ]  # fmt: skip
    emit_rows(need, "table", list(need[0]),
              title=f"for {c['target_power']:.0%} power (per arm)")  # fmt: skip
    runs_list = list(dict.fromkeys(g["runs_per_setting"] for g in c["grid"]))
    trials_list = list(dict.fromkeys(g["trials_per_run"] for g in c["grid"]))
    by = {(g["runs_per_setting"], g["trials_per_run"]): g for g in c["grid"]}
    grid = [
        {"runs_per_setting": r,
         **{f"{m2} per run": f"{by[(r, m2)]['power']:.3f}" for m2 in trials_list}}
        for r in runs_list
    ]  # fmt: skip
    emit_rows(
        grid,
        "table",
        list(grid[0]),
        title=f"{c['grid_sidedness']} power: training runs per setting x trials per run",
    )
    typer.echo(f"method: {c['method']}")
    rl = c.get("run_level")
    if rl:
        sim = ("" if rl["power_simulated"] is None else
               f"{rl['power_simulated']:.3f} (MC SE {rl['power_simulated_se']:.3f})")  # fmt: skip
        row = {"unit": "training run", "sidedness": rl["sidedness"], "df": rl["df"],
               "power_closed_form": "" if rl["power_closed_form"] is None
               else f"{rl['power_closed_form']:.3f}",
               "power_simulated": sim,
               "runs_needed_closed_form": rl["runs_needed_closed_form"] or "> 1000",
               "runs_needed_simulated": "" if not rl["simulations"]
               else (rl["runs_needed_simulated"] or "> 1000")}  # fmt: skip
        emit_rows([row], "table", list(row),
                  title=f"run-level t-test on run rates ({rl['runs_per_arm']} runs per arm, "
                  f"{rl['simulations']} simulated studies)")  # fmt: skip
        typer.echo(f"method: {rl['method']}; {rl['note']}")
