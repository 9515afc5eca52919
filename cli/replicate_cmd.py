"""`mpreg replicate ...`: lock a preregistered protocol, schedule it, check it, judge it.

Every command takes ``--format table|csv|json`` (``cli.common.FormatOpt``: JSON carries the
whole result, unrounded; CSV the command's main table) and ``--ledger URL``. Heavy imports
(statsmodels, scipy) happen inside commands.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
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
from mpreg.cli.replicate_power_cmd import power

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
    fmt: FormatOpt = DEFAULT_FORMAT,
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
def protocols(fmt: FormatOpt = DEFAULT_FORMAT) -> None:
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
    fmt: FormatOpt = DEFAULT_FORMAT,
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
    fmt: FormatOpt = DEFAULT_FORMAT,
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
def status(fmt: FormatOpt = DEFAULT_FORMAT, ledger: LedgerOpt = DEFAULT_LEDGER) -> None:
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
    fmt: FormatOpt = DEFAULT_FORMAT,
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
app.command("power")(power)  # the command: cli/replicate_power_cmd.py; the plan: analysis/


def register(root: typer.Typer) -> None:
    """Attach `mpreg replicate` to the root app."""
    from mpreg.cli.replicate_export_cmd import export  # the OSF document (its own module)

    app.command("export")(export)
    root.add_typer(app, name="replicate")
