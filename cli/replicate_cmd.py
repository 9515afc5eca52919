"""`mpreg replicate ...`: lock a preregistered protocol, schedule it, check it, judge it.

Every command takes ``--format table|csv|json`` (``cli.common.FormatOpt``: JSON carries the
whole result, unrounded; CSV the command's main table) and ``--ledger URL``. Heavy imports
(statsmodels, scipy) happen inside commands.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_LEDGER,
    App,
    Format,
    FormatOpt,
    LedgerOpt,
    emit_output,
    emit_rows,
    fail,
    note,
)

app = App(help="Preregistered replication: lock a protocol, schedule, check, verdict, power.")


ArchiveOpt = Annotated[
    Path | None,
    typer.Option(
        "--archive", dir_okay=False, help="Read a ledger archive (`ledger export --archive`)."
    ),
]


def _open(url: str, create: bool = False, reading: bool = False, archive: Path | None = None):
    """Open the ledger; ``reading``: for a command that only reads and verifies it (works
    on a read-only medium); ``archive``: a private copy of an archive's ledger instead."""
    from mpreg.ledger.store import Ledger

    if archive is not None:
        from mpreg.ledger.archive import archive_ledger

        return archive_ledger(archive)

    if reading:
        return Ledger.open_for_reading(url, verify=True)
    return Ledger.init(url) if create else Ledger.open(url)


def _ranges(ids: list[int]) -> str:
    """[1, 2, 3, 7] -> '1-3, 7'."""
    ids = sorted(set(ids))
    out, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ", ".join(out)


def _pct(x: float | None, signed: bool = False) -> str:
    if x is None:
        return ""
    return f"{100 * x:+.2f}" if signed else f"{100 * x:.2f}"


def _p(x: float | None) -> str:
    return "" if x is None else (f"{x:.4f}" if x >= 1e-4 else f"{x:.2e}")


# ----------------------------------------------------------------------------- init
@app.command("init")
def init(
    protocol: Annotated[
        Path,
        typer.Argument(
            help="Protocol TOML file (docs/protocol.md), or the name of a shipped protocol "
            "(`mpreg replicate protocols`)."
        ),
    ],
    amends: Annotated[
        int | None, typer.Option("--amends", help="Id of the locked protocol this amends.")
    ] = None,
    reason: Annotated[str | None, typer.Option("--reason", help="Why (amendments).")] = None,
    fmt: FormatOpt = Format.table,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Validate a protocol and lock it in the ledger: canonical text, sha256, UTC time."""
    from mpreg.data import resolve_protocol
    from mpreg.ledger.protocol import load_protocol, lock

    proto = load_protocol(resolve_protocol(protocol))
    with _open(ledger, create=True) as lg:
        lp = lock(lg, proto, amends_id=amends, reason=reason)
    info = {
        "id": lp.id, "sha256": lp.sha256, "locked_at": lp.locked_at, "title": proto.title,
        "version": proto.version, "amends_id": lp.amends_id,
        "amendment_reason": lp.amendment_reason,
    }  # fmt: skip

    def table() -> None:
        what = f", amending protocol {amends}" if amends is not None else ""
        note(f"locked protocol {lp.id}{what}: {proto.title} v{proto.version} at {lp.locked_at}")
        typer.echo(lp.sha256)

    emit_output(fmt, info, [info], table=table)


# ----------------------------------------------------------------------------- protocols
PROTOCOL_COLUMNS = ["name", "version", "preset", "observation", "slots", "demos"]


@app.command("protocols")
def protocols(fmt: FormatOpt = Format.table) -> None:
    """The protocols mpreg ships: `replicate init NAME` and `power --protocol NAME` take a name."""
    from mpreg.data import shipped_protocols
    from mpreg.ledger.protocol import load_protocol

    rows = []
    for name, path in shipped_protocols().items():
        p = load_protocol(path)
        d = p.design
        rows.append({
            "name": name, "title": p.title, "version": p.version, "preset": d.policy_preset,
            "observation": d.observation,
            "slots": d.trials_per_cell * len(p.settings) * len(p.conditions),
            "demos": d.demos_sha256[:8], "demos_sha256": d.demos_sha256,
            "path": str(path),
        })  # fmt: skip
    emit_rows(rows, fmt, PROTOCOL_COLUMNS if fmt in (Format.table, "table") else None)


# ----------------------------------------------------------------------------- schedule
@app.command("schedule")
def schedule(
    unblind: Annotated[
        bool, typer.Option("--unblind", help="Show setting names (not for the evaluator).")
    ] = False,
    all_slots: Annotated[
        bool,
        typer.Option(
            "--all",
            help="Table: every slot (default: slots per condition and code); csv and "
            "json always carry every slot.",
        ),
    ] = False,
    fmt: FormatOpt = Format.table,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Build and store the trial slots of the locked protocol (shows the stored one if any)."""
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.schedule import store_schedule

    with _open(ledger) as lg:
        lp = locked_protocol(lg)
        slots = lg.slots(lp.id)
        if slots:
            note(f"protocol {lp.id} already has a schedule ({len(slots)} slots)")
        else:
            slots = store_schedule(lg, lp.id, lp.protocol)
            note(f"stored the schedule of protocol {lp.id}: {len(slots)} slots")
    cols = ["id", "position", "block", "condition", "blind_code", "replicate", "training_run",
            "trial_seed"]  # fmt: skip
    if unblind:
        cols.insert(4, "setting")
    rows = [{c: s[c] for c in cols} for s in slots]
    doc = {"protocol_id": lp.id, "sha256": lp.sha256, "blinded": not unblind, "slots": rows}
    title = f"schedule of protocol {lp.id} ({len(rows)} slots)"
    if fmt is Format.table and not all_slots:
        arm = "setting" if unblind else "blind_code"
        blocks = len({r["block"] for r in rows})
        emit_rows(_slot_summary(rows, arm), "table", title=f"{title[:-1]} in {blocks} blocks; "
                  "--all lists them)")  # fmt: skip
        return
    emit_output(fmt, doc, rows, cols, title=title)


def _slot_summary(rows: list[dict[str, Any]], arm: str) -> list[dict[str, Any]]:
    """Slots per condition and arm (code or setting): how many, over how many training runs,
    first and last position, in schedule order."""
    groups: dict[tuple[Any, Any], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["condition"], r[arm]), []).append(r)
    return [
        {"condition": c, arm: a, "slots": len(g),
         "runs": len({x["training_run"] for x in g}),
         "first": min(x["position"] for x in g), "last": max(x["position"] for x in g)}
        for (c, a), g in groups.items()
    ]  # fmt: skip


# ----------------------------------------------------------------------------- check
DEVIATION_COLUMNS = ["severity", "kind", "trials", "message"]


def _deviation_rows(devs: list[Any]) -> list[dict[str, Any]]:
    return [
        {"severity": d["severity"], "kind": d["kind"], "trials": _ranges(d["trials"]),
         "message": d["message"]}
        for d in devs
    ]  # fmt: skip


@app.command("check")
def check(
    protocol_id: Annotated[
        int | None, typer.Option("--protocol-id", help="Default: the protocol in force.")
    ] = None,
    fmt: FormatOpt = Format.table,
    ledger: LedgerOpt = DEFAULT_LEDGER,
    archive: ArchiveOpt = None,
) -> None:
    """List every deviation from the locked protocol; exit 1 on any violation."""
    from mpreg.analysis.conformance import check as run_check
    from mpreg.analysis.conformance import summary
    from mpreg.ledger.errors import MpregError
    from mpreg.ledger.protocol import locked_protocol

    with _open(ledger, reading=True, archive=archive) as lg:
        devs = run_check(lg, protocol_id)
        try:
            lp = locked_protocol(lg, protocol_id)
            pid, sha = lp.id, lp.sha256
        except MpregError:  # a tampered, unparsable protocol: still report
            row = lg.protocols()[-1]
            pid, sha = row["id"], row["sha256"]
    counts = summary(devs)
    dicts = [d.to_dict() for d in devs]
    title = f"protocol {pid}: {counts['violations']} violation(s), {counts['warnings']} warning(s)"

    def table() -> None:
        if dicts:
            emit_rows(_deviation_rows(dicts), "table", DEVIATION_COLUMNS, title=title)
        else:
            typer.echo(f"{title}: the ledger conforms to the protocol")

    doc = {"protocol_id": pid, "sha256": sha, **counts, "deviations": dicts}
    emit_output(fmt, doc, _deviation_rows(dicts), DEVIATION_COLUMNS, table=table)
    if counts["violations"]:
        raise typer.Exit(1)


# ----------------------------------------------------------------------------- status
STATUS_COLUMNS = ["setting", "training_run", "training_seed", "checkpoint_id", "sha256",
                  "registered_at"]  # fmt: skip


@app.command("status")
def status(fmt: FormatOpt = Format.table, ledger: LedgerOpt = DEFAULT_LEDGER) -> None:
    """How far the locked study has got: trainings registered, schedule, slots with a trial
    (never an outcome: safe to run during the study)."""
    from mpreg.runner.study import study_status

    with _open(ledger, reading=True) as lg:
        doc = study_status(lg)
    rows = [{**r, "sha256": (r["sha256"] or "")[:12] or None} for r in doc["trainings"]["runs"]]
    p, tr = doc["protocol"], doc["trainings"]

    def table() -> None:
        emit_rows(rows, "table", STATUS_COLUMNS,
                  title=f"protocol {p['id']} v{p['version']} ({p['sha256'][:12]}, locked "
                        f"{p['locked_at']}): {tr['registered']} of {tr['expected']} trainings "
                        "registered")  # fmt: skip
        sc, t = doc["schedule"], doc["trials"]
        typer.echo(f"schedule: {sc['slots']} of {sc['expected']} slots stored; trials: "
                   f"{t['logged']} logged, {t['pending']} pending")  # fmt: skip
        typer.echo(f"next: {doc['next']}")

    # csv: one table, so the study's progress rides on each training run's row (it carried
    # the trainings alone: no schedule, no logged or pending trials)
    sc, t = doc["schedule"], doc["trials"]
    progress = {"protocol_id": p["id"], "trainings_registered": tr["registered"],
                "trainings_expected": tr["expected"], "slots_stored": sc["slots"],
                "slots_expected": sc["expected"], "trials_logged": t["logged"],
                "trials_pending": t["pending"], "next": doc["next"]}  # fmt: skip
    csv_rows = [{**r, **progress} for r in doc["trainings"]["runs"]] or [progress]
    if Format(fmt) is Format.csv:
        emit_output(fmt, doc, csv_rows, [*STATUS_COLUMNS, *progress])
        return
    emit_output(fmt, doc, doc["trainings"]["runs"], STATUS_COLUMNS, table=table)


# ----------------------------------------------------------------------------- verdict
@app.command("verdict")
def verdict(
    allow_deviations: Annotated[
        bool,
        typer.Option("--allow-deviations", help="Run the analysis despite violations."),
    ] = False,
    protocol_id: Annotated[
        int | None, typer.Option("--protocol-id", help="Default: the protocol in force.")
    ] = None,
    fmt: FormatOpt = Format.table,
    ledger: LedgerOpt = DEFAULT_LEDGER,
    archive: ArchiveOpt = None,
) -> None:
    """The preregistered primary and secondary analyses, compared with the original study."""
    from mpreg.analysis.verdict import VerdictRefused
    from mpreg.analysis.verdict import verdict as run_verdict

    with _open(ledger, reading=True, archive=archive) as lg:
        try:
            result = run_verdict(lg, protocol_id, allow_deviations=allow_deviations)
        except VerdictRefused as exc:
            dicts = [d.to_dict() for d in exc.deviations]
            bad = _deviation_rows([d for d in dicts if d["severity"] == "violation"])
            doc = {"refused": True, "reason": str(exc), "deviations": dicts}
            emit_output(fmt, doc, bad, DEVIATION_COLUMNS, title="violations")
            raise fail(str(exc), code=1) from None
    rows = [{k: v for k, v in h.items() if not isinstance(v, dict | list)}
            for h in result["hypotheses"]]  # fmt: skip
    emit_output(fmt, result, rows, table=lambda: _print_verdict(result))


def _print_run_level(r: dict[str, Any]) -> None:
    """The verdict's run-level reading (training run as the unit) and the primary's TOST/BF."""
    from mpreg.analysis.report_readings import primary_table, run_inference_table

    doc = {"run_level": r.get("run_level"), "replication": r.get("replication")}
    for title, table in (
        ("run level (unit: training run)", run_inference_table(doc)),
        ("primary against the original's effect", primary_table(doc)),
    ):
        if table is not None:
            cols, rows = table
            emit_rows(
                [dict(zip(cols, row, strict=True)) for row in rows], "table", cols, title=title
            )
    if r.get("replication"):
        typer.echo(f"rule: {r['replication']['rule']}")


def _print_verdict(r: dict[str, Any]) -> None:
    pr = r["protocol"]
    if r["deviations"]:  # first, so that no reader misses it (the list is at the end)
        line = f"deviations: {r['violations']} violation(s), {r['warnings']} warning(s)"
        if r["allowed_deviations"]:
            line += " -- analysis run with --allow-deviations"
        typer.echo(f"{line} (listed at the end)")
    est, orig = [], []
    for h in r["hypotheses"]:
        o, c = h["original"], h["consistency"]
        ci = "" if h["low"] is None else f" [{_pct(h['low'], True)}, {_pct(h['high'], True)}]"
        p = _p(h["p_value"]) + (f" (adj {_p(h['p_adjusted'])})" if h["adjustment"] else "")
        est.append(
            {
                "hypothesis": f"{h['name']} ({h['role']})",
                "comparison": f"{h['treatment']} - {h['control']}, {h['alternative']}",
                "counts": f"{h['treatment_successes']}/{h['treatment_trials']} vs "
                f"{h['control_successes']}/{h['control_trials']}",
                f"estimate_pp [{h['confidence']:.0%}]": _pct(h["estimate"], True) + ci,
                "bound_pp": "" if h["bound"] is None
                else f"{h['bound_side']} {_pct(h['bound'], True)}",
                "p": p,
                "significant": h["significant"],
            }
        )  # fmt: skip
        orig.append(
            {
                "hypothesis": h["name"],
                "original_pp": "" if o is None else f"{_pct(o['estimate'], True)} "
                f"[{_pct(o['low'], True)}, {_pct(o['high'], True)}]",
                "original_p": "" if o is None else _p(o["p_value"]),
                "original_in_interval": "" if c is None else c["original_in_interval"],
                "between_studies_p": "" if c is None else _p(c["between_studies"]["p_value"]),
                "reading_trial": (h.get("readings") or {}).get("trial") or "",
                "reading_run": (h.get("readings") or {}).get("run") or "",
            }
        )  # fmt: skip
    title = (
        f"verdict: {pr['title']} v{pr['version']} (protocol {pr['id']}, {pr['sha256'][:12]}); "
        "percentage points"
    )
    emit_rows(est, "table", list(est[0]) if est else [], title=title)
    emit_rows(
        orig,
        "table",
        list(orig[0]) if orig else [],
        title=f"compared with the original (declared unit: {r.get('unit', 'trial')})",
    )
    _print_run_level(r)
    for h in r["hypotheses"]:
        typer.echo(f"{h['name']}: {h['conclusion']}  [test: {h['test']}; interval: "
                   f"{h['interval_method']}]")  # fmt: skip
    srows = [
        {"setting": s["setting"], "successes": s["successes"], "trials": s["trials"],
         "excluded": s["excluded"], "rate_%": _pct(s["rate"]),
         "wilson_95%": "" if s["wilson_low"] is None
         else f"[{_pct(s['wilson_low'])}, {_pct(s['wilson_high'])}]",
         "original": "" if s["original_trials"] is None
         else f"{s['original_successes']}/{s['original_trials']} ({_pct(s['original_rate'])}%)"}
        for s in r["settings"]
    ]  # fmt: skip
    emit_rows(srows, "table", list(srows[0]), title="success per setting (corrections applied)")
    if r["deviations"]:
        title = f"deviations: {r['violations']} violation(s), {r['warnings']} warning(s)"
        if r["allowed_deviations"]:
            title += " -- analysis run with --allow-deviations"
        emit_rows(_deviation_rows(r["deviations"]), "table", DEVIATION_COLUMNS, title=title)
    for n in r["notes"]:
        typer.echo(f"note: {n}")


# ----------------------------------------------------------------------------- power
@app.command("power")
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
    fmt: FormatOpt = Format.table,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Sample size per arm and power of the primary hypothesis, over a range of effects;
    with --icc, --between-run-variance or --icc-from-ledger, with the design effect of
    training runs and a grid of runs per setting x trials per run."""
    from mpreg.analysis import power as P
    from mpreg.ledger.errors import MpregError, NotFoundError
    from mpreg.ledger.protocol import load_protocol, locked_protocol

    proto = None
    if protocol is not None:
        from mpreg.data import resolve_protocol

        proto = load_protocol(resolve_protocol(protocol))
    else:
        try:
            with _open(ledger, reading=True) as lg:
                if lg.protocols():
                    proto = locked_protocol(lg).protocol
        except NotFoundError:  # no ledger yet: the defaults; a damaged one is an error
            proto = None
    if proto is not None:
        res = P.protocol_analysis(proto, p0=p0, p1=p1, alpha=alpha)
        if n is not None:
            res = P.analysis(res["p0"], res["p1"], res["alpha"], n, res["target_power"],
                             res["primary_sidedness"], source=res["source"])  # fmt: skip
    else:
        res = P.analysis(
            p0=P.DEFAULT_P0 if p0 is None else p0,
            p1=P.DEFAULT_P1 if p1 is None else p1,
            alpha=0.05 if alpha is None else alpha,
            n=80 if n is None else n,
            source="defaults (the original's 82.5% -> 87.5%)"
            if p0 is None and p1 is None
            else "given on the command line",
        )
    for name, value in (("--p0", p0), ("--p1", p1), ("--alpha", alpha), ("--icc", icc),
                        ("--between-run-variance", between_run_variance)):  # fmt: skip
        if value is not None and not math.isfinite(value):  # nan read as 0, NaN in the JSON
            raise MpregError(f"{name} must be a finite number, got {value!r}")
    given = [x is not None for x in (icc, between_run_variance)] + [icc_from_ledger]
    if sum(given) > 1:
        raise MpregError("give one of --icc, --between-run-variance, --icc-from-ledger")
    if not any(given):
        if runs is not None or grid_runs is not None or grid_trials is not None:
            raise MpregError(
                "--runs and the grids need a between-run term: --icc, --between-run-variance "
                "or --icc-from-ledger"
            )
        k = proto.design.training_runs_per_setting if proto else 1
        if k > 1 and not independent and k <= res["trials_per_arm"]:
            # the protocol's trials come from k runs: no figure without a between-run term
            res["clustering_by_icc"] = [
                P.clustered(res["p0"], res["p1"], res["alpha"], k, res["trials_per_arm"] / k,
                            x, res["target_power"], res["primary_sidedness"],
                            "a planning value (no ICC given)")
                for x in PLANNING_ICCS
            ]  # fmt: skip
            rows = _by_icc_rows(res["clustering_by_icc"])
            emit_output(fmt, res, rows, table=lambda: _print_by_icc(res, rows))
            return
        emit_output(fmt, res, res["effects"], table=lambda: _print_power(res))
        return
    k = runs if runs is not None else (proto.design.training_runs_per_setting if proto else 1)
    if k < 1:
        raise MpregError(f"--runs must be at least 1, got {k}")
    if k > res["trials_per_arm"]:
        raise MpregError(
            f"{k} training runs per setting for {res['trials_per_arm']} trials per arm: each "
            "run needs at least one trial (raise --n or lower --runs)"
        )
    interval, source = None, "given on the command line (--icc)"
    if between_run_variance is not None:
        pbar = (res["p0"] + res["p1"]) / 2
        icc = P.icc_from_variance(between_run_variance, pbar)
        source = (f"between-run variance {between_run_variance:g} given on the command line, "
                  f"at p = {pbar:.4g}")  # fmt: skip
    elif icc_from_ledger:
        icc, interval, source = _ledger_icc(ledger)
    grids = {
        "grid_runs": _ints(grid_runs, "--grid-runs") or P.DEFAULT_GRID_RUNS,
        "grid_trials": _ints(grid_trials, "--grid-trials") or P.DEFAULT_GRID_TRIALS,
    }
    res["clustering"] = P.clustered(
        res["p0"], res["p1"], res["alpha"], k, res["trials_per_arm"] / k, icc,
        res["target_power"], res["primary_sidedness"], source, interval, **grids,
    )  # fmt: skip
    if simulate < 0:
        raise MpregError(f"--simulate must be 0 or more, got {simulate}")
    from mpreg.analysis.power_runs import run_level_power

    res["clustering"]["run_level"] = run_level_power(
        res["p0"], res["p1"], res["alpha"], k, res["trials_per_arm"] / k,
        res["clustering"]["icc_used"], res["target_power"], res["primary_sidedness"], simulate,
    )  # fmt: skip
    emit_output(fmt, res, res["clustering"]["grid"], table=lambda: _print_power(res))


# between-run ICCs at which a protocol with training runs is shown when none is given (0: as if
# runs did not differ; pilots of this project measured 0.06 and 0.12, docs/policy.md)
PLANNING_ICCS = (0.0, 0.02, 0.05, 0.1, 0.2)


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


def _ints(text: str | None, name: str) -> tuple[int, ...] | None:
    """'2,3,4' -> (2, 3, 4); None for None."""
    from mpreg.ledger.errors import MpregError

    if text is None:
        return None
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise MpregError(f"{name} takes whole numbers separated by commas, got {text!r}") from None
    if not out or min(out) < 1:
        raise MpregError(f"{name} takes positive whole numbers, got {text!r}")
    return out


def _ledger_icc(url: str) -> tuple[float, tuple[float, float], str]:
    """The between-run ICC of the ledger's analysed trials (as the report computes it)."""
    from mpreg.analysis import counts as C
    from mpreg.analysis.icc import training_run_icc
    from mpreg.analysis.runs import training_runs
    from mpreg.ledger.errors import MpregError, display_url

    ds = C.from_ledger(url)
    url = display_url(url)  # only shown from here on
    try:
        ckpts = {int(c["id"]): c for c in ds.ledger.checkpoints()}
        tr = training_runs(ds.cells, ckpts, [r["setting"] for r in ds.settings])
    finally:
        ds.ledger.close()
    est = training_run_icc(tr["runs"])
    if est is None:
        raise MpregError(f"ledger {url}: no setting has two or more training runs to estimate "
                         "an ICC from")  # fmt: skip
    pooled = est["pooled"]
    if pooled is None or pooled["icc"] is None:
        why = est.get("reason") or "every trial had the same outcome"
        raise MpregError(f"ledger {url}: the between-run ICC is undefined ({why})")
    source = (
        f"estimated from ledger {url}: {pooled['runs']} training runs, {pooled['trials']} "
        f"trials in {len(pooled['settings'])} setting(s), ICC {pooled['icc']:.4f} "
        f"[{pooled['low']:.4f}, {pooled['high']:.4f}] ({100 * pooled['confidence']:g}%)"
    )
    return pooled["icc"], (pooled["low"], pooled["high"]), source


def _print_power(res: dict[str, Any]) -> None:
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


def register(root: typer.Typer) -> None:
    """Attach `mpreg replicate` to the root app."""
    from mpreg.cli.replicate_export_cmd import export  # the OSF document (its own module)

    app.command("export")(export)
    root.add_typer(app, name="replicate")
