"""Rehearsing the real-robot path against the AUBO simulator stand-in (``runner.sim_aubo``).

What is rehearsed is the real path itself (:class:`mpreg.runner.real.RealTrialRunner`: the
connection check, calibration, plug tracker, action decoding into ``servoCartesian`` targets,
the servo loop, gripper I/O, phase and seat detection, abort rules, the operator's prompts and
blinding); only the controller is simulated. Trials are logged with ``runner = "rehearsal"``.

- :func:`make_rehearsal_fn`: the real path's trial function against the simulator, with a
  measured calibration and the scripted operator (``runner.rehearsal_cell``:
  :func:`measure_calibration`, :class:`RehearsalOperator`); ``interactive`` runs ask a person.
- :func:`rehearse`: the protocol's first block in a scratch ledger, with a pass/fail summary
  (``mpreg rehearse``; docs/real-robot.md); :func:`cli_trial_fn` for ``run --robot sim``.
- The equivalence check (a deterministic :class:`ScriptedStatePolicy`, :func:`sim_twin`,
  :func:`run_pair`, :class:`Comparison`) lives in ``runner.rehearsal_compare``, its
  statistics in ``analysis.rehearsal_stats``; these names are re-exported here.

Nothing here is evidence of how the real controller behaves.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import REHEARSAL
from mpreg.runner.operator import InputFn, OperatorConsole
from mpreg.runner.rehearsal_cell import (
    RehearsalOperator,
    cell_placer,
    measure_calibration,
    write_calibration,
)
from mpreg.runner.rehearsal_compare import (
    Comparison,
    ScriptedStatePolicy,
    outcome_of,
    run_pair,
    sim_twin,
)
from mpreg.runner.sim_aubo import (
    PROTECTIVE_STOP,
    SIM_HOST,
    SimAuboCell,
    SimAuboRpcClient,
    SimCamera,
)

__all__ = [
    "REHEARSAL", "Comparison", "RehearsalOperator", "RehearsalResult", "ScriptedStatePolicy",
    "cell_placer", "cli_trial_fn", "format_summary", "make_rehearsal_fn", "measure_calibration",
    "outcome_of", "rehearse", "run_pair", "scratch_ledger", "sim_twin", "summarise",
    "write_calibration",
]  # fmt: skip


def make_rehearsal_fn(
    cell: SimAuboCell | None = None,
    calibration: str | Path | None = None,
    calibration_path: str | Path | None = None,
    calibration_error_m: float = 0.0,
    calibration_error_rad: float = 0.0,
    calibration_seed: int = 0,
    interactive: bool = False,
    input_fn: InputFn = input,
    out: TextIO | None = None,
    blinded: bool = True,
    **kwargs: Any,
) -> Any:
    """The real-robot trial function against the simulator (``runner="rehearsal"``).

    Without ``calibration`` one is measured from the cell (with the given error) and written
    to ``calibration_path`` (default: in a temporary folder). ``interactive`` asks a person at
    the terminal; otherwise :class:`RehearsalOperator` answers. Unpaced cells run the loop on
    simulated time (no sleeping); paced ones on the wall clock. Further keyword arguments go
    to :class:`mpreg.runner.real.RealTrialRunner` (policy_loader, operator, config, ...).
    """
    from mpreg.runner.real import RealTrialRunner

    cell = cell or SimAuboCell()
    if calibration is None:
        path = calibration_path or (
            Path(tempfile.mkdtemp(prefix="mpreg-rehearsal-")) / "sim-cell-calibration.json"
        )
        calib = measure_calibration(cell, calibration_error_m, calibration_error_rad,
                                    calibration_seed)  # fmt: skip
        calibration = write_calibration(calib, path)
    console = (
        OperatorConsole(input_fn, out, blinded)
        if interactive
        else RehearsalOperator(cell, out=out, blinded=blinded)
    )
    if not cell.paced:
        kwargs.setdefault("sleep", lambda _s: None)
        kwargs.setdefault("clock", cell.sim_time)
    fn = RealTrialRunner(
        SIM_HOST,
        manual=False,
        blinded=blinded,
        client_factory=lambda: SimAuboRpcClient(cell),
        calibration=calibration,
        camera_factory=lambda _c, size: SimCamera(cell, size),
        console=console,
        on_reset=cell_placer(cell),
        runner=REHEARSAL,
        operator=kwargs.pop("operator", None) or ("person" if interactive else "scripted"),
        **kwargs,
    )
    fn.cell = cell  # type: ignore[attr-defined]
    return fn


# ---------------------------------------------------------------------- the rehearsal command
@dataclass
class RehearsalResult:
    """What :func:`rehearse` did and found."""

    ledger_url: str
    block: int
    trials: list[dict[str, Any]]
    timing: list[dict[str, Any]]
    summary: dict[str, Any]
    passed: bool
    run: Any = None  # the session's RunSummary (``terminated``/``stopped_early`` by a signal)


def scratch_ledger(source_url: str, scratch_url: str) -> tuple[int, Any]:
    """A new ledger with the source's protocol in force locked again, its checkpoints and
    its schedule (rehearsal trials never go into a study ledger). Returns (protocol id, the
    parsed protocol)."""
    from mpreg.ledger.protocol import lock, locked_protocol
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    with Ledger.open(source_url) as src:
        locked = locked_protocol(src)
        cks = [c for c in src.checkpoints() if not c["external"]]
    with Ledger.init(scratch_url, rehearsal=True) as lg:
        if lg.protocols() or lg.count():
            raise MpregError(f"the rehearsal ledger {scratch_url} is not empty")
        new = lock(lg, locked.protocol)
        for c in cks:
            lg.register_checkpoint(
                c["sha256"], c["setting"], training_seed=c["training_seed"],
                demos_sha256=c["demos_sha256"], weights=c["weights"], config=c["config"],
                iterations=c["iterations"], path=c["path"],
                software_version=c["software_version"],
            )  # fmt: skip
        store_schedule(lg, new.id, new.protocol)
    return new.id, new.protocol


def rehearse(
    source_url: str,
    scratch_url: str,
    block: int | None = None,
    paced: bool = False,
    calibration: str | None = None,
    calibration_error_m: float = 0.001,
    calibration_error_rad: float = 0.01,
    interactive: bool = False,
    limit: int | None = None,
    out: TextIO | None = None,
    calibration_path: str | Path | None = None,
    max_missed_fraction: float = 0.01,
    compare_sim: bool = True,
) -> RehearsalResult:
    """Run the protocol's ``block`` (default: its first) through the real path against the
    simulator, in a scratch
    ledger, and judge it: every slot logged, no controller or runner error, the connection
    check passed, (paced) at most ``max_missed_fraction`` of the servo targets late; the sim
    runner's outcomes on the same slots are reported next to the rehearsal's.

    A SIGTERM or Ctrl-C during the run stops it as it stops the study runner (``run_plan``:
    no further slot; SIGTERM abandons the trial in flight, Ctrl-C logs it first): the sim
    runner's comparison is then skipped, the summary has ``terminated``/``stopped_early``,
    and ``RehearsalResult.run`` says how it stopped (`session.stop_notice`)."""
    from mpreg.ledger.store import Ledger
    from mpreg.runner.executors import SerialExecutor
    from mpreg.runner.plan import Plan, plan_schedule
    from mpreg.runner.session import run_plan

    pid, _protocol = scratch_ledger(source_url, scratch_url)
    cell = SimAuboCell(paced=paced)
    with Ledger.open(scratch_url) as lg:
        every = lg.slots(pid)
        if block is None:
            block = min(int(s["block"]) for s in every)
        slots = [s for s in every if int(s["block"]) == int(block)]
        if not slots:
            raise MpregError(f"the protocol's schedule has no block {block}")
        n = len(slots) if limit is None else min(limit, len(slots))
        first = min(int(s["position"]) for s in slots)
        before = sum(1 for s in every if int(s["position"]) < first)
        plan = plan_schedule(lg, limit=before + n)
        specs = [s for s in plan.specs if s.slot_id in {int(x["id"]) for x in slots}][:n]
        plan = Plan(specs, protocol_id=plan.protocol_id, blinded=plan.blinded,
                    total_slots=plan.total_slots)  # fmt: skip
        fn = make_rehearsal_fn(
            cell, calibration=calibration, calibration_path=calibration_path,
            calibration_error_m=calibration_error_m, calibration_error_rad=calibration_error_rad,
            interactive=interactive, out=out, blinded=plan.blinded,
        )  # fmt: skip
        try:
            fn.preflight(plan.specs)  # (earlier blocks' slots stay pending in the scratch ledger)
            t0 = time.monotonic()
            run = run_plan(lg, plan, SerialExecutor(), fn, runner=REHEARSAL)
            wall = time.monotonic() - t0
        finally:
            fn.close()
        trials = lg.trials()
    sim_records = []
    if compare_sim and not run.stopped_early:  # a stop runs nothing further
        from mpreg.runner.sim_trial import run_sim_trial

        sim_records = [run_sim_trial(s) for s in plan.specs]
    codes = {int(s["id"]): str(s["blind_code"]) for s in slots}
    summary = summarise(trials, cell, plan.blinded, wall, len(plan.specs), max_missed_fraction,
                        sim_records, codes)  # fmt: skip
    summary.update(stopped_early=run.stopped_early, terminated=run.terminated)
    return RehearsalResult(scratch_url, block, trials, cell.sessions, summary, summary["passed"],
                           run)  # fmt: skip


def summarise(
    trials: list[dict[str, Any]],
    cell: SimAuboCell,
    blinded: bool,
    wall_s: float,
    planned: int,
    max_missed_fraction: float,
    sim_records: list[dict[str, Any]] | None = None,
    codes: dict[int, str] | None = None,
) -> dict[str, Any]:
    """The rehearsal's pass/fail summary: rates (per blinding code when blinded), timing,
    aborts by reason, controller errors, and the sim runner's outcomes on the same slots."""
    rates: dict[str, list[int]] = {}
    aborts: Counter = Counter()
    errors: list[str] = []
    runner_aborts: Counter = Counter()
    for t in trials:
        params = json.loads(t["run_params"]) if isinstance(t["run_params"], str) else {}
        realised = (params or {}).get("realised") or {}
        real = realised.get("real") or {}
        key = (codes or {}).get(t["slot_id"], "blinded") if blinded else str(t["setting"])
        r = rates.setdefault(key, [0, 0])
        r[0] += int(bool(t["success"]))
        r[1] += 1
        if t["aborted"]:
            aborts[t["abort_reason"]] += 1
        if real.get("error"):
            errors.append(str(real["error"]))
        if real.get("runner_abort"):
            runner_aborts[real["runner_abort"]] += 1
    stop_code = f"code {PROTECTIVE_STOP}"  # the simulator's protective stop, not an error
    targets = sum(s["targets"] for s in cell.sessions)
    missed = sum(s["missed_deadlines"] for s in cell.sessions)
    periods = [s["period_ms"] for s in cell.sessions if s["period_ms"]["p50"] is not None]
    timing: dict[str, Any] = {"paced": cell.paced, "wall_s": round(wall_s, 3)}
    if cell.paced and periods:
        timing.update(
            targets=targets,
            missed_deadlines=missed,
            period_ms_p50=float(np.median([p["p50"] for p in periods])),
            period_ms_p99=float(max(p["p99"] for p in periods)),
            period_ms_max=float(max(p["max"] for p in periods)),
        )
    checks = {
        "all_slots_logged": len(trials) == planned,
        "no_controller_errors": not [e for e in errors if stop_code not in e],
        "rehearsal_runner_only": all(t["runner"] == REHEARSAL for t in trials),
    }
    if cell.paced:
        checks["servo_deadlines"] = targets > 0 and missed <= max_missed_fraction * targets
    out: dict[str, Any] = {
        "simulator": "mpreg.runner.sim_aubo (MuJoCo cell); not evidence of the real controller",
        "trials": len(trials),
        "successes": sum(v[0] for v in rates.values()),
        "rates": {k: {"successes": v[0], "trials": v[1]} for k, v in sorted(rates.items())},
        "aborts": dict(sorted(aborts.items(), key=lambda kv: str(kv[0]))),
        "runner_aborts": dict(runner_aborts),
        "protective_stops": sum(1 for e in errors if stop_code in e),
        "controller_errors": errors,
        "timing": timing,
        "checks": checks,
        "passed": all(checks.values()),
    }
    if sim_records:
        by_slot = {r["slot_id"]: r for r in sim_records}
        same = sum(
            outcome_of(t | {"abort": t["aborted"]}) == outcome_of(by_slot[t["slot_id"]])
            for t in trials
            if t["slot_id"] in by_slot
        )
        out["sim_runner"] = {
            "successes": sum(bool(r["success"]) for r in sim_records),
            "trials": len(sim_records),
            "same_outcome": same,
        }
    return out


def format_summary(s: dict[str, Any]) -> list[str]:
    """The summary as lines for the terminal."""
    lines = [f"rehearsal against the AUBO simulator: {'PASS' if s['passed'] else 'FAIL'}"]
    lines.append(f"  trials {s['trials']}, successes {s['successes']}")
    for k, v in s["rates"].items():
        lines.append(f"    {k}: {v['successes']}/{v['trials']}")
    if s["aborts"]:
        lines.append("  aborts: " + ", ".join(f"{k} {v}" for k, v in s["aborts"].items()))
    t = s["timing"]
    if t.get("paced") and "targets" in t:
        lines.append(
            f"  servo loop: {t['targets']} targets, period p50 {t['period_ms_p50']:.2f} ms, "
            f"p99 {t['period_ms_p99']:.2f} ms, max {t['period_ms_max']:.2f} ms, "
            f"missed deadlines {t['missed_deadlines']}"
        )
    lines.append(f"  wall time {t['wall_s']:.1f} s")
    if "sim_runner" in s:
        sr = s["sim_runner"]
        lines.append(
            f"  sim runner on the same slots: {sr['successes']}/{sr['trials']} successes, "
            f"{sr['same_outcome']} of {s['trials']} with the same outcome"
        )
    for name, ok in s["checks"].items():
        lines.append(f"  [{'ok' if ok else 'FAIL'}] {name}")
    return lines


def cli_trial_fn(
    ledger: Any,
    plan: Any,
    manual: bool,
    calibration: str | None,
    operator: str | None,
    paced: bool = False,
    calibration_error_mm: float = 0.0,
    interactive: bool = False,
) -> Any:
    """``mpreg run --runner real --robot sim``: the real path against the simulator.

    Refused for ``--manual`` (there is nothing to rehearse) and for scheduled slots of a ledger
    that already holds real-robot trials (a rehearsal must not take a robot study's slots;
    ``mpreg rehearse`` uses a scratch ledger)."""
    if manual:
        raise MpregError("--manual logs a robot driven by other means: not with --robot sim")
    if any(s.slot_id is not None for s in plan.specs) and ledger.trials(runner="real", limit=1):
        raise MpregError(
            "this ledger holds real-robot trials: rehearsal trials would take its slots; "
            "use `mpreg rehearse` (a scratch ledger) or an ad-hoc sweep"
        )
    return make_rehearsal_fn(
        SimAuboCell(paced=paced),
        calibration=calibration,
        calibration_error_m=calibration_error_mm / 1000.0,
        interactive=interactive,
        blinded=plan.blinded,
        operator=operator,
    )
