"""Browse a ledger in Datasette, read-only (`mpreg serve`): metadata describing every table and
column, canned queries for the analysed trials and their rates, the study's report beside it.

The SQLite ledger is opened by Datasette as an *immutable* file (``?immutable=1``: no locks,
no writes, no journal). While a locked, blinded study is running (its schedule has slots with
no trial), Datasette is given a blinded copy instead, written into a scratch directory, that
holds no outcome and no assignment at all: the columns in `HIDDEN_WHILE_BLINDED` are left out,
the ``trials_effective`` view and the rate queries are not there, and no report is served, so
no query, download or page can unblind anyone (``unblind=True`` serves the ledger itself, as
``replicate schedule --unblind`` shows setting names). A published ledger archive
(``ledger export --archive``) is served from its checked private copy (``--archive``).
PostgreSQL ledgers are refused: serve takes SQLite files, and archives are made from SQLite.

Datasette and uvicorn are imported inside functions (heavy imports).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import METRICS

_HASH = "sha256 of this row's canonical content and the previous row's hash (the chain)"
_PREV = "hash of the previous row in this table's chain (64 zeros for the first)"

# Every table and column of the ledger schema (ledger/schema.py), for Datasette's metadata.
TABLES: dict[str, tuple[str, dict[str, str]]] = {
    "ledger_meta": (
        "Key/value facts about the ledger file itself (schema version, creating software).",
        {"key": "name of the fact (e.g. schema_version, created_by)", "value": "its value"},
    ),
    "protocols": (
        "Locked protocols (append-only): the preregistration each trial is attached to; an "
        "amendment is a new row pointing at the one it amends.",
        {
            "id": "protocol id",
            "title": "the protocol's [identity] title",
            "version": "the protocol's [identity] version",
            "sha256": "sha256 of the protocol's canonical text (what a preregistration quotes)",
            "text": "the protocol's TOML text as locked",
            "settings_json": "JSON: the declared settings (regularizers, loss weights)",
            "conditions_json": "JSON: the declared test conditions and their magnitudes",
            "locked_at": "UTC time the protocol was locked",
            "amends_id": "the protocol this one amends (null for the first)",
            "amendment_reason": "why it was amended (null for the first)",
            "prev_hash": _PREV,
            "hash": _HASH,
        },
    ),
    "checkpoints": (
        "Registered policy checkpoints (append-only), by content hash: mpreg's own and foreign "
        "policies' (config_json names the factory, runner.policy_api).",
        {
            "id": "checkpoint id (trials.checkpoint_id)",
            "sha256": "sha256 of the checkpoint file's bytes",
            "setting": "the setting (regularizer combination) it was trained for",
            "training_seed": "the training run's seed (the protocol's training_seeds[run])",
            "demos_sha256": "sha256 of the demonstration dataset it was trained on",
            "weights_json": "JSON: the loss weights it was trained with",
            "config_json": "JSON: training config (mpreg) or interface and factory (foreign)",
            "iterations": "training iterations",
            "path": "where the file was when registered",
            "software_version": "software that registered it",
            "external": "1: registered by a CSV import (not runnable), 0: runnable",
            "registered_at": "UTC time of registration",
            "prev_hash": _PREV,
            "hash": _HASH,
        },
    ),
    "slots": (
        "The locked schedule (append-only): one row per trial to run, in randomised blocks.",
        {
            "id": "slot id (trials.slot_id)",
            "protocol_id": "the protocol whose schedule this is",
            "position": "run order within the schedule (0-based)",
            "block": "randomisation block",
            "setting": "the setting this slot runs",
            "condition": "the test condition this slot runs",
            "replicate": "replicate number within its cell",
            "training_run": "which training run's checkpoint (0-based)",
            "blind_code": "the code the evaluator sees instead of the setting",
            "trial_seed": "environment seed of the trial",
        },
    ),
    "slot_starts": (
        "A slot's rollout started (append-only); a start with no trial is an interruption.",
        {
            "id": "start id",
            "slot_id": "the slot started",
            "started_at": "UTC time",
            "host": "host that started it",
        },
    ),
    "slot_claims": (
        "Which runner held a slot (append-only); N runners on one schedule run each slot once.",
        {
            "id": "claim id",
            "slot_id": "the slot claimed",
            "claimed_at": "UTC time",
            "host": "claiming host",
            "pid": "claiming process id",
            "pid_start": "that process's start time (tells a reused pid apart)",
            "token": "the runner session's token",
            "purpose": "run (to run it) or record (to log an interruption)",
        },
    ),
    "training_claims": (
        "Which trainer held a protocol's training run (append-only): N trainers on one locked "
        "protocol train and register each (setting, training seed) once.",
        {
            "id": "claim id",
            "protocol_id": "the locked protocol whose training it is",
            "setting": "the setting being trained",
            "training_seed": "the training run's seed",
            "claimed_at": "UTC time",
            "host": "claiming host",
            "pid": "claiming process id",
            "pid_start": "that process's start time (tells a reused pid apart)",
            "token": "the trainer session's token",
        },
    ),
    "trials": (
        "Every trial as logged (append-only, hash-chained); corrections live in their own table "
        "and are applied by the trials_effective view.",
        {
            "id": "trial id (position in the chain)",
            "setting": "the setting whose checkpoint ran",
            "condition": "test condition",
            "seed": "environment seed",
            "checkpoint_id": "checkpoints.id of the policy that ran",
            "runner": "sim, real, or rehearsal (AUBO simulator; never analysed)",
            "operator": "who ran it (real robot)",
            "started_at": "UTC start",
            "ended_at": "UTC end",
            "success": "1 if the plug was seated and held (as logged)",
            "aborted": "1 if a safety abort ended the trial",
            "abort_reason": "why it aborted (force_limit, joint_limit, collision_*, workspace...)",
            "note": "free-text note",
            **{m: f"metric: {d}" for m, d in METRICS.items()},
            "phase_reached": "furthest phase: start, grasp, unplug, transfer, insert, done",
            "run_params": "JSON: criteria, condition magnitudes and drawn values it ran under",
            "software_version": "software that logged it",
            "protocol_id": "the locked protocol it belongs to (null: outside any protocol)",
            "slot_id": "the schedule slot it ran (null: ad-hoc)",
            "recorded_at": "UTC time it was appended",
            "prev_hash": _PREV,
            "hash": _HASH,
        },
    ),
    "corrections": (
        "Corrections to trials (append-only, hash-chained): exclude or relabel, with a reason; "
        "the trial rows themselves never change.",
        {
            "id": "correction id",
            "trial_id": "the corrected trial",
            "action": "exclude or relabel",
            "new_success": "relabel: the corrected outcome",
            "operator": "who made the correction",
            "reason": "why",
            "created_at": "UTC time",
            "prev_hash": _PREV,
            "hash": _HASH,
        },
    ),
}
EFFECTIVE = (
    "The trials with corrections applied (what readers aggregate): every trials column, plus "
    "excluded and effective_success.",
    {"excluded": "1 if a correction excluded it", "effective_success": "success after relabels"},
)
UNDOCUMENTED = "(not described: add it to mpreg.analysis.browse.TABLES)"
# What a blinded copy leaves out: outcomes, anything that tells which setting a slot ran, and
# the trials' times (a trial's length, or the gap between two, tells a success from a timeout).
HIDDEN_WHILE_BLINDED: dict[str, set[str]] = {
    "trials": {"setting", "checkpoint_id", "success", "aborted", "abort_reason", "note",
               "phase_reached", "run_params", "started_at", "ended_at", "recorded_at",
               *METRICS},
    "slots": {"setting"},
    "slot_starts": {"started_at"},
    "slot_claims": {"claimed_at"},
    "checkpoints": {"setting", "training_seed", "weights_json", "config_json", "path"},
    "corrections": {"new_success", "reason"},
}  # fmt: skip


@dataclass
class Served:
    """What `mpreg serve` hands to Datasette."""

    db_path: Path
    metadata: dict[str, Any]
    blinded: bool
    report_dir: Path | None = None
    notes: list[str] = field(default_factory=list)
    undocumented: list[str] = field(default_factory=list)  # tables/columns TABLES lacks

    @property
    def db_name(self) -> str:
        """Datasette's name for the database (the file's stem)."""
        return self.db_path.stem


def sqlite_path(url: str) -> Path:
    """The file of a SQLite ledger URL; PostgreSQL and others are refused in one line."""
    from mpreg.ledger.errors import display_url

    u = str(url).strip()
    if u.startswith("postgresql"):
        raise MpregError(
            f"mpreg serve takes a SQLite ledger or a ledger archive, not {display_url(u)} "
            "(Datasette opens SQLite files, and `ledger export --archive` archives SQLite "
            "ledgers only)"
        )
    if not u.startswith("sqlite:///") or u == "sqlite:///" or ":memory:" in u:
        raise MpregError(f"mpreg serve needs a sqlite:///FILE ledger URL, not {display_url(u)}")
    p = Path(u.removeprefix("sqlite:///").split("?", 1)[0]).expanduser()
    if not p.is_file():
        raise MpregError(f"ledger file not found: {p}")
    return p


def study_running(ledger: Any) -> bool:
    """True while the latest locked protocol is blinded and its schedule has unlogged slots."""
    from mpreg.ledger.protocol import load_protocol

    row = ledger.latest_protocol()
    if row is None:
        return False
    if not load_protocol(row["text"]).blinding.enabled:
        return False
    pid = int(row["id"])
    return bool(ledger.slots(pid)) and bool(ledger.pending_slots(pid))


def blinded_copy(src: Path, dest: Path) -> list[str]:
    """Write ``dest``: every table of ``src`` that `TABLES` describes, without the
    `HIDDEN_WHILE_BLINDED` columns and without views (a table it does not know might hold
    outcomes: left out). Returns what was left out (``table.column``, or a whole table)."""
    from mpreg.ledger.datasette_sql import copy_without

    return copy_without(src, dest, TABLES, HIDDEN_WHILE_BLINDED)


def _scope_where(ledger: Any) -> str:
    """The analysis scope's condition (the report's trials), as the ledger room writes it."""
    from mpreg.analysis.scope import trial_scope
    from mpreg.ledger.readout import scope_where

    return scope_where(ledger, trial_scope(ledger).selection)


def canned_queries(where: str) -> dict[str, dict[str, str]]:
    """Datasette canned queries: the analysed effective trials and their rates."""
    from mpreg.ledger.datasette_sql import canned_queries as queries

    return queries(where)


def build_metadata(
    db_name: str,
    tables: dict[str, list[str]],
    blinded: bool,
    where: str | None,
    title: str,
    report: bool,
    undocumented: list[str] | None = None,
) -> dict[str, Any]:
    """Datasette metadata: a description of every table and column present, canned queries
    (not while blinded), and a link to the report pages when they are served. Tables or
    columns `TABLES` does not describe (a newer schema) are marked so and appended to
    ``undocumented`` (the tests require it to stay empty for mpreg's own schema)."""
    undocumented = [] if undocumented is None else undocumented
    described: dict[str, Any] = {}
    for t, cols in tables.items():
        if t == "trials_effective":
            doc, extra = EFFECTIVE[0], {**TABLES["trials"][1], **EFFECTIVE[1]}
        else:
            doc, extra = TABLES.get(t, (UNDOCUMENTED, {}))
        if doc == UNDOCUMENTED:
            undocumented.append(t)
        missing = [c for c in cols if c not in extra]
        undocumented += [f"{t}.{c}" for c in missing if doc != UNDOCUMENTED]
        extra = {**extra, **dict.fromkeys(missing, UNDOCUMENTED)}
        hidden = HIDDEN_WHILE_BLINDED.get(t, set()) if blinded else set()
        if hidden:
            doc += f" Blinded while the study runs: {', '.join(sorted(hidden))} left out."
        described[t] = {"description": doc, "columns": {c: extra[c] for c in cols}}
    state = (
        "Blinded: a locked, blinded study is running, so this is a copy without outcomes or "
        "setting assignments (mpreg serve --unblind shows the ledger itself)."
        if blinded
        else "Read-only (immutable) view of the ledger file."
    )
    links = ' <a href="/report/report.html">The study report</a>.' if report else ""
    db: dict[str, Any] = {"description": state, "tables": described}
    if where is not None and not blinded:
        db["queries"] = canned_queries(where)
    return {
        "title": title,
        "description_html": f"{state}{links}",
        "databases": {db_name: db},
    }


def _tables(path: Path) -> dict[str, list[str]]:
    """Tables and views of a SQLite file with their columns."""
    from mpreg.ledger.datasette_sql import tables

    return tables(path)


def _build_report(url: str, out: Path) -> Path | None:
    """The study's report (report.html, figures) into ``out``; None if there is nothing to
    analyse yet."""
    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R

    try:
        ds = C.from_ledger(url)
    except MpregError:
        return None
    with ds:
        doc = R.build(ds)
    R.write(doc, out)
    return out


def prepare(
    url: str,
    workdir: str | Path,
    unblind: bool = False,
    report_dir: str | Path | None = None,
    build_report: bool = True,
    label: str | None = None,
) -> Served:
    """Check the ledger, decide blinding, write what Datasette needs into ``workdir``.
    ``label`` names the ledger in the title (default: its file name)."""
    from mpreg.ledger.store import Ledger

    path = sqlite_path(url)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    src_url = f"sqlite:///{path.resolve()}"
    with Ledger.open_for_reading(src_url, verify=False) as lg:
        running = study_running(lg)
        row = lg.latest_protocol()
        try:
            where: str | None = _scope_where(lg)
        except MpregError as exc:  # e.g. an unparsable protocol: browse, without the queries
            where = None
            notes.append(f"no canned queries: {exc}")
    blinded = running and not unblind
    title = f"mpreg ledger {label or path.name}"
    if row is not None:
        title += f": {row['title']} v{row['version']} ({row['sha256'][:12]})"
    report: Path | None = None
    if blinded:
        db_path = work / path.name
        left = blinded_copy(path, db_path)
        notes.append(f"blinded: the study is running; serving a copy without {len(left)} "
                     "outcome and assignment columns (--unblind to show them)")  # fmt: skip
        if report_dir is not None:
            raise MpregError("--report while the study runs blinded would unblind; add --unblind")
    else:
        db_path = path
        if report_dir is not None:
            report = Path(report_dir)
            if not (report / "report.html").is_file():
                raise MpregError(f"{report} has no report.html (mpreg report --out DIR)")
        elif build_report:
            report = _build_report(src_url, work / "report")
            if report is None:
                notes.append("no report pages: the ledger has no analysed trials yet")
    undocumented: list[str] = []
    meta = build_metadata(db_path.stem, _tables(db_path), blinded, where, title,
                          report is not None, undocumented)  # fmt: skip
    if undocumented:
        notes.append(f"not described in the metadata: {', '.join(undocumented)}")
    return Served(db_path, meta, blinded, report, notes, undocumented)


def datasette_app(served: Served) -> Any:
    """A `datasette.app.Datasette` over the served file: immutable, the metadata, the report
    mounted at /report/."""
    from datasette.app import Datasette

    from mpreg.analysis.browse_errors import use_one_line_errors

    use_one_line_errors()  # a missing table or bad SQL: one line on stderr, not a traceback
    mounts = [("report", str(served.report_dir))] if served.report_dir else []
    return Datasette(
        immutables=[str(served.db_path)],
        metadata=served.metadata,
        static_mounts=mounts,
        settings={"allow_download": True, "suggest_facets": False},
    )


def check_address(host: str, port: int) -> None:
    """Refuse, in one line, a port out of range or an address this process cannot listen on
    (in use, not local), before anything is started."""
    import socket

    if not 1 <= int(port) <= 65535:
        raise MpregError(f"--port must be within 1..65535, not {port}")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, int(port)))
    except OSError as exc:
        raise MpregError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None


def run_server(served: Served, host: str = "127.0.0.1", port: int = 8001) -> None:
    """Serve until interrupted (uvicorn, as `datasette serve` does)."""
    import asyncio

    import rich
    import uvicorn

    # Request errors print one line (analysis/browse_errors.py); anything else Datasette
    # writes on rich's global console goes to stderr, so stdout stays data.
    rich.reconfigure(stderr=True)
    ds = datasette_app(served)
    asyncio.run(ds.invoke_startup())
    uvicorn.run(ds.app(), host=host, port=port, log_level="warning", lifespan="on")
