"""`mpreg run`: execute the locked schedule's pending slots (or an ad-hoc sweep) and log them."""

from __future__ import annotations

import os
import sys
from enum import Enum
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    Format,
    FormatOpt,
    LedgerOpt,
    QuietOpt,
    emit_output,
    emit_rows,
    fail,
    note,
)


class RunnerKind(str, Enum):
    sim = "sim"
    real = "real"


class ExecutorKind(str, Enum):
    process = "process"
    serial = "serial"
    ray = "ray"


RunnerOpt = Annotated[RunnerKind, typer.Option("--runner", help="sim (MuJoCo) or real.")]
WorkersOpt = Annotated[int, typer.Option(help="Sim worker processes (default: cores).")]
ExecutorOpt = Annotated[ExecutorKind, typer.Option(help="Where sim trials run.")]
RayAddressOpt = Annotated[
    str | None, typer.Option(help="Ray cluster address (default: start a local one).")
]
LimitOpt = Annotated[int | None, typer.Option(help="Run at most this many slots.")]
ReclaimOpt = Annotated[
    bool,
    typer.Option(
        help="Take over slots claimed by runners on other hosts, stating that those "
        "runners are gone (claims from this host are checked by process id)."
    ),
]
SettingOpt = Annotated[str | None, typer.Option(help="Ad-hoc sweep: setting.")]
ConditionOpt = Annotated[str | None, typer.Option(help="Ad-hoc sweep: condition.")]
TrialsOpt = Annotated[int | None, typer.Option(help="Ad-hoc sweep: number of trials.")]
CheckpointOpt = Annotated[
    str | None, typer.Option(help="Ad-hoc sweep: checkpoint id, sha256 or file.")
]
SeedOpt = Annotated[int, typer.Option(help="Ad-hoc sweep: first trial seed.")]
ManualOpt = Annotated[
    bool, typer.Option(help="Real robot: log outcomes only (robot driven by other means).")
]
RobotHostOpt = Annotated[
    str,
    typer.Option(
        "--robot-host",
        "--robot",
        help="AUBO controller address; `sim` (or sim://...) rehearses the real path "
        "against the AUBO simulator (trials logged as runner `rehearsal`).",
    ),
]
SimPacedOpt = Annotated[
    bool, typer.Option(help="Simulator: hold the servo stream to wall-clock time.")
]
SimErrorOpt = Annotated[
    float, typer.Option(help="Simulator: error of the measured socket positions (mm).")
]
SimInteractiveOpt = Annotated[
    bool, typer.Option(help="Simulator: a person answers the prompts (not the script).")
]
CalibrationOpt = Annotated[
    str | None,
    typer.Option(
        help="Real robot: calibration JSON (socket poses, gripper, camera); "
        "default $MPREG_AUBO_CALIBRATION."
    ),
]
OperatorOpt = Annotated[str | None, typer.Option(help="Who runs the trials (real robot).")]
PolicyOpt = Annotated[
    str | None,
    typer.Option(
        "--policy",
        help="A foreign policy factory, MODULE:FACTORY or FILE.py:FACTORY "
        "(mpreg.runner.policy_api): run the locked schedule with the slots whose checkpoint "
        "was registered for it under it; with --checkpoint FILE and --setting, register "
        "that file first.",
    ),
]
TrainingRunOpt = Annotated[
    int, typer.Option(help="--policy --checkpoint: the training run the file is (0-based).")
]
DemosShaOpt = Annotated[
    str | None,
    typer.Option(help="--policy --checkpoint: sha256 of the demonstrations it was trained on."),
]
UnblindOpt = Annotated[
    bool,
    typer.Option(
        "--unblind",
        help="A blinded study: show successes per blinding code (progress and summary). "
        "An interim look per arm: each trial this run logs records it in its note.",
    ),
]
RecordVideoOpt = Annotated[
    int,
    typer.Option(
        help="Film the first N trials this run logs (sim): each is replayed after the run "
        "(`mpreg replay`), so what is logged is the same as without it."
    ),
]
VideoDirOpt = Annotated[
    str | None,
    typer.Option(help="--record-video: where (default: videos/ beside a SQLite ledger)."),
]


def run(
    runner: RunnerOpt = RunnerKind.sim,
    workers: WorkersOpt = 0,
    executor: ExecutorOpt = ExecutorKind.process,
    ray_address: RayAddressOpt = None,
    limit: LimitOpt = None,
    reclaim: ReclaimOpt = False,
    setting: SettingOpt = None,
    condition: ConditionOpt = None,
    trials: TrialsOpt = None,
    checkpoint: CheckpointOpt = None,
    seed: SeedOpt = 0,
    manual: ManualOpt = False,
    robot_host: RobotHostOpt = "127.0.0.1",
    sim_paced: SimPacedOpt = False,
    sim_calibration_error_mm: SimErrorOpt = 0.0,
    sim_interactive: SimInteractiveOpt = False,
    calibration: CalibrationOpt = None,
    operator: OperatorOpt = None,
    policy: PolicyOpt = None,
    training_run: TrainingRunOpt = 0,
    demos_sha256: DemosShaOpt = None,
    unblind: UnblindOpt = False,
    record_video: RecordVideoOpt = 0,
    video_dir: VideoDirOpt = None,
    quiet: QuietOpt = False,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Run trials and append each to the ledger as it ends (resumable; Ctrl-C stops cleanly)."""
    if record_video < 0 or (record_video and runner is not RunnerKind.sim):
        raise fail("--record-video takes a number of trials, 0 or more, and films sim trials")
    from mpreg.ledger.store import Ledger
    from mpreg.runner.progress import RichProgress
    from mpreg.runner.session import SessionInterrupted, run_plan, stop_notice

    with Ledger.open(ledger) as lg:
        if policy is not None:
            plan = _plan_foreign(lg, policy, checkpoint, setting, condition, trials, runner,
                                 training_run, demos_sha256, limit, reclaim)  # fmt: skip
        else:
            plan = _plan(lg, setting, condition, trials, checkpoint, seed, limit, reclaim)
        if _nothing_to_run(plan, policy):
            _emit_summary(fmt, {"logged": 0, "held": plan.held, "head": lg.quoted_head()})
            return
        if record_video and plan.blinded and not unblind:
            raise fail("--record-video on a blinded study shows outcomes per arm: add --unblind")
        if runner is RunnerKind.sim:
            label, ex, fn = _sim_trials(plan, workers, executor, ray_address)
        else:
            label, ex, fn = _real_trials(
                lg, plan, robot_host, manual, calibration, operator,
                sim_paced, sim_calibration_error_mm, sim_interactive,
            )  # fmt: skip
            quiet = True  # the operator's prompts share stderr with the progress bar
        note(f"running {len(plan.specs)} trials ({label}, {type(ex).__name__})")
        # a blinded study shows no outcome per arm unless asked, and then says so in the ledger
        show_outcomes = not plan.blinded or unblind
        trial_note = _blinding_note(plan, unblind)
        progress = RichProgress(enabled=not quiet, show_outcomes=show_outcomes)
        try:
            summary = run_plan(lg, plan, ex, fn, progress, runner=label, trial_note=trial_note)
        except SessionInterrupted as stop:  # a second Ctrl-C: end as the other stops do
            summary = stop.summary
        finally:
            close = getattr(fn, "close", None)
            if close is not None:
                close()
        films = _film(lg, ledger, summary, record_video, video_dir, unblind)
        head = lg.quoted_head()
    _emit_summary(fmt, {
        "logged": summary.logged,
        "interrupted_recorded": summary.interrupted_recorded,
        "stopped_early": summary.stopped_early,
        "skipped": summary.skipped,
        "blinded": plan.blinded and not unblind,
        # outcomes per arm only where the study is not blinded or the runner unblinded it
        **({"successes": dict(summary.successes)} if show_outcomes else {}),
        "trials": dict(summary.trials),
        **({"videos": films} if films is not None else {}),
        "head": head,
    })  # fmt: skip
    stopped = stop_notice(summary)
    if stopped is not None:
        note(f"{stopped[1]}; rerun to continue")
        sys.exit(stopped[0])


def _plan(
    lg: Any,
    setting: str | None,
    condition: str | None,
    trials: int | None,
    checkpoint: str | None,
    seed: int,
    limit: int | None,
    reclaim: bool,
) -> Any:
    """An ad-hoc sweep when any of its four options is given (then all four), else the
    locked schedule's pending slots."""
    from mpreg.runner.plan import plan_adhoc, plan_schedule

    adhoc = [setting, condition, trials, checkpoint]
    if any(v is not None for v in adhoc):
        if any(v is None for v in adhoc):
            raise fail("an ad-hoc sweep needs --setting, --condition, --trials and --checkpoint")
        return plan_adhoc(lg, setting, condition, trials, checkpoint, seed=seed)
    return plan_schedule(lg, limit=limit, reclaim=reclaim)


def _nothing_to_run(plan: Any, policy: str | None) -> bool:
    """Say what the plan leaves out and, when nothing is left to run, why; True then."""
    if plan.other_policy:
        note(
            f"left out {plan.other_policy} pending slot(s) whose checkpoint runs under "
            + ("another foreign policy" if policy else "a foreign policy (--policy)")
        )
    if plan.specs or plan.interrupted:
        return False
    if plan.other_policy and not plan.held:
        note(
            "nothing to run: "
            + (
                "no pending slot runs under this policy"
                if policy
                else "every pending slot runs under a foreign policy"
            )
        )
    elif plan.held:
        note(f"nothing to run: {plan.held} pending slot(s) are held by other runners")
    else:
        note("nothing to run: every scheduled slot is logged")
    return True


def _sim_trials(
    plan: Any, workers: int, executor: ExecutorKind, ray_address: str | None
) -> tuple[str, Any, Any]:
    """(runner label, executor, trial function) for sim trials."""
    from mpreg.runner.executors import make_executor
    from mpreg.runner.sim_trial import run_sim_trial

    n = workers or os.cpu_count() or 1
    ex = make_executor(executor.value, min(n, len(plan.specs) or 1), ray_address)
    return RunnerKind.sim.value, ex, run_sim_trial


def _real_trials(
    lg: Any,
    plan: Any,
    robot_host: str,
    manual: bool,
    calibration: str | None,
    operator: str | None,
    sim_paced: bool,
    sim_calibration_error_mm: float,
    sim_interactive: bool,
) -> tuple[str, Any, Any]:
    """(runner label, executor, trial function) for the real robot, or its rehearsal against
    the AUBO simulator; a bad checkpoint or a missing calibration is refused here, before
    any slot is marked."""
    from mpreg.runner.executors import SerialExecutor
    from mpreg.runner.real import make_real_trial_fn
    from mpreg.runner.sim_aubo import is_sim_host

    label = RunnerKind.real.value
    if is_sim_host(robot_host):
        from mpreg.runner.rehearsal import REHEARSAL, cli_trial_fn

        label = REHEARSAL
        if any(s.slot_id is not None for s in plan.specs) and not lg.is_rehearsal_ledger():
            raise fail(
                "a rehearsal against the simulator cannot take this study's slots (they "
                "would never get their real trial): `mpreg rehearse` runs them in a "
                "scratch ledger"
            )
        fn = cli_trial_fn(lg, plan, manual, calibration, operator, sim_paced,
                          sim_calibration_error_mm, sim_interactive)  # fmt: skip
    else:
        fn = make_real_trial_fn(
            robot_host,
            manual=manual,
            blinded=plan.blinded,
            calibration=calibration,
            operator=operator,
        )
    fn.preflight(plan.specs)
    return label, SerialExecutor(), fn


def _blinding_note(plan: Any, unblind: bool) -> str | None:
    """The note every trial of an unblinded look at a blinded study carries (None otherwise),
    and the line saying how outcomes are shown."""
    if plan.blinded and unblind:
        from mpreg.ledger.claims import Claimant
        from mpreg.ledger.clock import utcnow
        from mpreg.runner.session import unblinding_note

        trial_note = unblinding_note(plan.claimant or Claimant.current(), utcnow())
        note("unblinded: successes per blinding code are shown; each trial logged now "
             "records that in its note")  # fmt: skip
        return trial_note
    if plan.blinded:
        note("blinded study: no outcomes are shown while it runs (--unblind to look)")
    return None


def _film(
    lg: Any, ledger: str, summary: Any, record_video: int, video_dir: str | None, unblind: bool
) -> list[dict[str, Any]] | None:
    """`--record-video N`: replay and film the first N trials this run logged (None: not asked)."""
    if not record_video:
        return None
    from mpreg.runner.replay import default_video_dir, film_trials

    where = video_dir or default_video_dir(ledger)
    films = film_trials(lg, summary.trial_ids[:record_video], where, unblind=unblind)
    for f in films:
        note(f"video of trial {f['trial_id']}: {f['video']}" + (
            "" if f["reproduced"] else " -- replay NOT reproduced: "
            + "; ".join(f["differences"])))  # fmt: skip
    return films


def _plan_foreign(
    lg: Any,
    policy: str,
    checkpoint: str | None,
    setting: str | None,
    condition: str | None,
    trials: int | None,
    runner: RunnerKind,
    training_run: int,
    demos_sha256: str | None,
    limit: int | None,
    reclaim: bool,
) -> Any:
    """`mpreg run --policy`: register the foreign checkpoint (if given), plan its slots."""
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.runner.plan import plan_schedule
    from mpreg.runner.policy_api import (
        load_factory,
        normalise_factory,
        register_foreign_checkpoint,
    )

    if condition is not None or trials is not None:
        raise fail("--policy runs the locked schedule; it takes no --condition or --trials")
    if runner is not RunnerKind.sim:
        raise fail("--policy runs trials in simulation (--runner sim)")
    ref = normalise_factory(policy)
    load_factory(ref)  # an unimportable factory is refused before anything is written
    if checkpoint is not None:
        if setting is None:
            names = locked_protocol(lg).protocol.setting_names
            if len(names) != 1:
                raise fail("--policy --checkpoint FILE needs --setting (the cell the file is)")
            setting = names[0]
        row = register_foreign_checkpoint(lg, ref, checkpoint, setting, training_run, demos_sha256)
        note(
            f"checkpoint {row['sha256'][:12]} registered: setting {setting}, training run "
            f"{training_run}, policy {ref}"
        )
    elif setting is not None:
        raise fail("--setting with --policy names the cell of a --checkpoint FILE")
    return plan_schedule(lg, limit=limit, reclaim=reclaim, policy=ref)


def _emit_summary(fmt: Format, doc: dict[str, Any]) -> None:
    """What the run logged: a table of the trials (and successes, where shown) per setting,
    the films, then one line of counts and the ledger head; one CSV row (nested values as
    JSON text); or the whole summary as JSON (``--format json``, for scripts)."""

    def table() -> None:
        trials, wins = doc.get("trials") or {}, doc.get("successes")
        cols = ["setting", "trials"] if wins is None else ["setting", "successes", "trials"]
        rows = [{"setting": s, "successes": (wins or {}).get(s, 0), "trials": n}
                for s, n in trials.items()]  # fmt: skip
        if rows:
            emit_rows(rows, "table", cols, title="logged this run")
        if doc.get("videos"):
            emit_rows(doc["videos"], "table", ["trial_id", "video", "reproduced"], title="videos")
        typer.echo("; ".join(_counts(doc)) + f"; head {doc['head']}")

    emit_output(fmt, doc, [doc], table=table)


def _counts(doc: dict[str, Any]) -> list[str]:
    """The table's summary line: trials logged, and what else the run met, where it did."""
    parts = [f"logged {doc['logged']} trials"]
    if doc.get("interrupted_recorded"):
        parts.append(f"{doc['interrupted_recorded']} interrupted trials recorded")
    if doc.get("skipped"):
        parts.append(f"{doc['skipped']} slots skipped (another runner took them)")
    if doc.get("held"):
        parts.append(f"{doc['held']} pending slots held by other runners")
    if doc.get("stopped_early"):
        parts.append("stopped early")
    return parts


def register(app: typer.Typer) -> None:
    """Attach `mpreg run` to the root app."""
    app.command("run")(run)
