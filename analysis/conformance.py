"""Conformance of a ledger with its locked protocol: every deviation, its kind and its trials.

``check(ledger, protocol_id=None) -> list[Deviation]``. A *violation* invalidates the
preregistered analysis as it stands (``mpreg replicate check`` exits 1, ``verdict`` refuses
without ``--allow-deviations``); a *warning* is reported with the verdict but does not block
it. The kinds (documented in ``docs/protocol.md``):

chain, protocol_tampered, amendment, no_schedule, schedule_mismatch, missing_trials,
extra_trials, outside_schedule, slot_mismatch, out_of_order, pre_lock, superseded,
unattached, checkpoint_setting, checkpoint_weights, checkpoint_demos, checkpoint_config,
demos_unpinned, training_runs, training_mode, criteria, condition_magnitudes, observation,
interruption, inert_condition, correction_reason, exclusion, relabel, rehearsal.

A trial is *attached* to the protocol when its ``protocol_id`` is the protocol's or its
``slot_id`` is one of the protocol's slots; only attached trials are analysed.

Each kind has its own ``_check_<kind>(out, ctx)`` function reading a shared ``_Context``
(the protocol, its schedule, the trials sorted by attachment); ``CHECKS`` lists them and
``check`` runs them all. A new rule is a new function added to ``CHECKS``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger.errors import MpregError

VIOLATION = "violation"
WARNING = "warning"
# Correction reasons that say nothing (the ledger refuses empty ones; these slip through).
PLACEHOLDER_REASONS = frozenset(
    {"n/a", "na", "none", "null", "nil", "tbd", "todo", "fixme", "fix", "fixed", "-", "--", "...",
     "?", "??", "x", "xx", "xxx", "asdf", "test", "reason", "no reason", "correction", "changed",
     "update", "updated", "see above", "whatever", "."}
)  # fmt: skip
INTERRUPTED = "interrupted"  # abort_reason of a trial logged under interruption rule "record"


@dataclass(frozen=True)
class Deviation:
    """One departure from the locked protocol."""

    kind: str
    severity: str  # "violation" | "warning"
    message: str
    trials: tuple[int, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "severity": self.severity,
            "message": self.message,
            "trials": list(self.trials),
        }


def is_placeholder_reason(reason: str | None) -> bool:
    """True for a correction reason that is blank, too short, or a placeholder."""
    r = (reason or "").strip().lower()
    return len(r) < 3 or r in PLACEHOLDER_REASONS or not any(ch.isalpha() for ch in r)


def violations(devs: Iterable[Deviation]) -> list[Deviation]:
    return [d for d in devs if d.severity == VIOLATION]


class _Collector:
    """Groups identical (kind, severity, message) findings into one deviation with trials."""

    def __init__(self) -> None:
        self._items: dict[tuple[str, str, str], list[int]] = {}

    def add(self, kind: str, severity: str, message: str, trials: Iterable[int] = ()) -> None:
        self._items.setdefault((kind, severity, message), []).extend(int(t) for t in trials)

    def result(self) -> list[Deviation]:
        out = [Deviation(k, s, m, tuple(sorted(set(ts)))) for (k, s, m), ts in self._items.items()]
        rank = {VIOLATION: 0, WARNING: 1}
        return sorted(out, key=lambda d: (rank[d.severity], d.kind, d.message))


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _ids(trials: Iterable[Mapping[str, Any]]) -> list[int]:
    return [int(t["id"]) for t in trials]


@dataclass
class _Context:
    """What every check reads: the protocol, its schedule, and the trials attached to it."""

    ledger: Any
    rows: list[dict[str, Any]]  # every locked protocol, oldest first
    row: dict[str, Any]  # the checked protocol's row
    lp: Any  # its LockedProtocol
    trials: list[dict[str, Any]]
    slots: list[dict[str, Any]]
    checkpoints: dict[int, dict[str, Any]]
    attached: list[dict[str, Any]] = field(default_factory=list)
    superseded: list[dict[str, Any]] = field(default_factory=list)
    pre_lock_free: list[dict[str, Any]] = field(default_factory=list)
    unattached: list[dict[str, Any]] = field(default_factory=list)
    rehearsal: list[dict[str, Any]] = field(default_factory=list)  # against the simulator

    @property
    def p(self) -> Any:
        return self.lp.protocol

    @property
    def pid(self) -> int:
        return int(self.row["id"])

    @functools.cached_property
    def slot_by_id(self) -> dict[int, dict[str, Any]]:
        return {int(s["id"]): s for s in self.slots}

    @functools.cached_property
    def by_id(self) -> dict[int, dict[str, Any]]:
        return {int(t["id"]): t for t in self.trials}

    @functools.cached_property
    def used(self) -> dict[int, list[int]]:
        """checkpoint id -> the attached trials that ran it."""
        used: dict[int, list[int]] = defaultdict(list)
        for t in self.attached:
            used[int(t["checkpoint_id"])].append(int(t["id"]))
        return used

    def label(self, cid: int) -> str:
        ck = self.checkpoints[cid]
        return f"checkpoint {ck['sha256'][:12]} ({ck['setting']})"

    def slot_of(self, t: Mapping[str, Any]) -> dict[str, Any] | None:
        return self.slot_by_id.get(t["slot_id"]) if t["slot_id"] is not None else None


def check(ledger: Any, protocol_id: int | None = None) -> list[Deviation]:
    """Every deviation of the ledger from the locked protocol (the one in force by default)."""
    from mpreg.ledger.protocol import locked_protocol

    out = _Collector()
    rows = ledger.protocols()
    if not rows:
        raise MpregError("no protocol is locked in this ledger (run `mpreg replicate init`)")
    row = (
        rows[-1]
        if protocol_id is None
        else next((r for r in rows if int(r["id"]) == protocol_id), None)
    )
    if row is None:
        raise MpregError(f"no locked protocol with id {protocol_id}")
    _check_chain(out, ledger)
    _check_protocol_texts(out, rows)
    try:
        lp = locked_protocol(ledger, int(row["id"]))
    except MpregError as exc:
        out.add("protocol_tampered", VIOLATION, f"protocol {row['id']} cannot be read: {exc}")
        return out.result()
    ctx = _Context(
        ledger=ledger,
        rows=rows,
        row=row,
        lp=lp,
        trials=ledger.trials(),
        slots=ledger.slots(int(row["id"])),
        checkpoints={int(c["id"]): c for c in ledger.checkpoints()},
    )
    _attach(ctx)
    for run_check in CHECKS:
        run_check(out, ctx)
    return out.result()


def _attach(ctx: _Context) -> None:
    """Sort the trials: attached to this protocol (analysed, or in an undeclared cell),
    rehearsals on the AUBO simulator, logged under another version, recorded before the lock
    without protocol/slot, or recorded after it without them. The rule is
    `mpreg.analysis.scope`'s, the one the report and the verdict analyse by."""
    from mpreg.analysis.scope import labels, protocol_case_sql

    bucket = {
        "analysed": ctx.attached,
        "undeclared_cell": ctx.attached,
        "rehearsal": ctx.rehearsal,
        "other_protocol": ctx.superseded,
        "before_lock": ctx.pre_lock_free,
        "unattached": ctx.unattached,
    }
    scope = labels(ctx.ledger, protocol_case_sql(ctx.ledger, ctx.lp))
    for t in ctx.trials:
        bucket[scope[int(t["id"])]].append(t)


# ----------------------------------------------------------------------------- the checks
# Each ``_check_<kind>(out, ctx)`` adds the deviations of one kind (``_check_checkpoint``
# names the checkpoint kinds' common stem); ``check`` runs them all, and the collector sorts
# the result, so their order does not matter.


def _check_chain(out: _Collector, ledger: Any) -> None:
    """chain: the trials' and corrections' hash chains hold."""
    vr = ledger.verify()
    if not vr.ok:
        bad = [vr.first_bad_id] if vr.first_bad_id else []
        out.add("chain", VIOLATION, f"hash chain broken: {vr.message}", bad)


def _check_protocol_texts(out: _Collector, rows: list[dict[str, Any]]) -> None:
    """protocol_tampered: each stored text hashes to its sha256 and is in canonical form."""
    from mpreg.ledger.protocol import canonical_text, load_protocol

    for r in rows:
        text = r["text"]
        if hashlib.sha256(text.encode("utf-8")).hexdigest() != r["sha256"]:
            out.add(
                "protocol_tampered", VIOLATION,
                f"protocol {r['id']}: stored text no longer hashes to its locked sha256 "
                f"{r['sha256'][:12]}: edited after locking",
            )  # fmt: skip
            continue
        try:
            if canonical_text(load_protocol(text)) != text:
                out.add(
                    "protocol_tampered", VIOLATION,
                    f"protocol {r['id']}: stored text is not in canonical form",
                )  # fmt: skip
        except MpregError as exc:
            out.add(
                "protocol_tampered", VIOLATION, f"protocol {r['id']}: stored text invalid: {exc}"
            )


def _check_protocol_tampered(out: _Collector, ctx: _Context) -> None:
    """protocol_tampered: the stored setting/condition lists match the protocol's text."""
    p, row = ctx.p, ctx.row
    if json.loads(row["settings_json"]) != list(p.setting_names) or json.loads(
        row["conditions_json"]
    ) != list(p.condition_names):
        out.add(
            "protocol_tampered", VIOLATION,
            f"protocol {ctx.pid}: stored setting/condition lists differ from its text",
        )  # fmt: skip


def _check_amendment(out: _Collector, ctx: _Context) -> None:
    """amendment: each amendment in the chain leading to this protocol, and whether trials had
    been recorded before it (a violation) or not (a warning)."""
    chain_rows = {int(r["id"]): r for r in ctx.rows}
    cur = ctx.row
    while cur is not None and cur.get("amends_id") is not None:
        prev_id = int(cur["amends_id"])
        before = [
            t for t in ctx.trials
            if t["recorded_at"] < cur["locked_at"] and (
                t["protocol_id"] is not None or t["recorded_at"] >= chain_rows.get(
                    prev_id, {"locked_at": ""})["locked_at"])
        ]  # fmt: skip
        sev = VIOLATION if before else WARNING
        when = f"after {len(before)} trials had been recorded" if before else "before any trial"
        out.add(
            "amendment", sev,
            f"protocol {cur['id']} (v{cur['version']}) amends protocol {prev_id}, {when}; "
            f"reason: {cur.get('amendment_reason') or '(none)'}",
            _ids(before),
        )  # fmt: skip
        cur = chain_rows.get(prev_id)


def _check_schedule(out: _Collector, ctx: _Context) -> None:
    """no_schedule, schedule_mismatch: a stored schedule exists and is the protocol's."""
    from mpreg.ledger.schedule import same_schedule

    if not ctx.slots:
        out.add(
            "no_schedule", VIOLATION, f"protocol {ctx.pid} has no schedule (`replicate schedule`)"
        )
        return
    bad = same_schedule(ctx.slots, ctx.p)
    if bad:
        out.add(
            "schedule_mismatch", VIOLATION,
            f"stored schedule differs from the protocol's at {len(bad)} positions "
            f"(first: {bad[0]})",
        )  # fmt: skip


def _check_superseded(out: _Collector, ctx: _Context) -> None:
    """superseded: trials logged under another protocol version (not analysed)."""
    if ctx.superseded:
        out.add(
            "superseded", WARNING,
            "trials logged under another protocol version: not analysed", _ids(ctx.superseded),
        )  # fmt: skip


def _check_rehearsal(out: _Collector, ctx: _Context) -> None:
    """rehearsal: trials of the real-robot path against the AUBO simulator are not part of the
    protocol (never analysed); in its slots they are a violation (those slots have no trial)."""
    inside = [
        t for t in ctx.rehearsal if t["protocol_id"] == ctx.pid or (t["slot_id"] in ctx.slot_by_id)
    ]
    if inside:
        out.add(
            "rehearsal", VIOLATION,
            "rehearsal trials (real-robot path against the AUBO simulator) logged in this "
            "protocol's slots: those slots have no trial of the protocol; rehearse in a scratch "
            "ledger (`mpreg rehearse`)",
            _ids(inside),
        )  # fmt: skip
    rest = [t for t in ctx.rehearsal if t not in inside]
    if rest:
        out.add(
            "rehearsal", WARNING,
            "rehearsal trials (real-robot path against the AUBO simulator): not part of the "
            "protocol, not analysed",
            _ids(rest),
        )  # fmt: skip


UNBLINDED_MARK = "unblinded: "  # how `mpreg run --unblind` notes a trial (runner.session)


def _check_unblinded(out: _Collector, ctx: _Context) -> None:
    """unblinded: trials whose outcome was shown per blinding code as they were logged
    (`mpreg run --unblind`, recorded in each trial's note): an interim look, reported."""
    seen = [
        t for t in ctx.attached
        if any(ln.startswith(UNBLINDED_MARK) for ln in (t["note"] or "").splitlines())
    ]  # fmt: skip
    if seen and ctx.p.blinding.enabled:
        out.add(
            "unblinded", WARNING,
            "outcomes shown per blinding code while the study ran (`mpreg run --unblind`): "
            "an interim look at these trials",
            _ids(seen),
        )  # fmt: skip


def _check_unattached(out: _Collector, ctx: _Context) -> None:
    """unattached: trials recorded after the lock without protocol or slot (not analysed)."""
    if ctx.unattached:
        out.add(
            "unattached", WARNING,
            "trials recorded after the lock without protocol/slot: not analysed",
            _ids(ctx.unattached),
        )  # fmt: skip


def _check_pre_lock(out: _Collector, ctx: _Context) -> None:
    """pre_lock: attached trials run before the lock (a violation), and free trials recorded
    before it (a warning: the protocol may have been written with them in view)."""
    if ctx.pre_lock_free:
        out.add(
            "pre_lock", WARNING,
            "trials recorded before the protocol was locked (not attached to it, not analysed): "
            "the protocol may have been written with these data in view",
            _ids(ctx.pre_lock_free),
        )  # fmt: skip
    locked_at = ctx.lp.locked_at
    for t in ctx.attached:
        start = t["started_at"] or t["recorded_at"]
        if start < locked_at or t["recorded_at"] < locked_at:
            out.add("pre_lock", VIOLATION, "trials run before the protocol was locked", [t["id"]])


def _check_outside_schedule(out: _Collector, ctx: _Context) -> None:
    """outside_schedule: attached trials without this protocol's id, in an undeclared cell,
    or not in one of its slots."""
    settings, conditions = set(ctx.p.setting_names), set(ctx.p.condition_names)
    for t in ctx.attached:
        tid = int(t["id"])
        if t["protocol_id"] != ctx.pid:
            out.add(
                "outside_schedule", VIOLATION,
                f"trials in protocol {ctx.pid}'s slots but logged without its protocol_id", [tid],
            )  # fmt: skip
        if t["setting"] not in settings or t["condition"] not in conditions:
            out.add(
                "outside_schedule", VIOLATION,
                f"trials in a setting/condition the protocol does not declare "
                f"({t['setting']}/{t['condition']})",
                [tid],
            )  # fmt: skip
        if ctx.slot_of(t) is None:
            why = "without a slot" if t["slot_id"] is None else "in a slot of another protocol"
            out.add("outside_schedule", VIOLATION, f"trials logged {why}", [tid])


def _check_slot_mismatch(out: _Collector, ctx: _Context) -> None:
    """slot_mismatch: a trial's condition, environment seed and training run are its slot's."""
    for t in ctx.attached:
        slot = ctx.slot_of(t)
        if slot is None:
            continue
        tid = int(t["id"])
        if slot["condition"] != t["condition"]:
            out.add(
                "slot_mismatch", VIOLATION,
                "trials run under another condition than their slot's", [tid],
            )  # fmt: skip
        if int(slot["trial_seed"]) != int(t["seed"]):
            out.add(
                "slot_mismatch", VIOLATION,
                "trials whose environment seed differs from their slot's trial_seed", [tid],
            )  # fmt: skip
        ck = ctx.checkpoints.get(int(t["checkpoint_id"]), {})
        if ck.get("training_seed") != ctx.p.training_seed(int(slot["training_run"])):
            out.add(
                "slot_mismatch", VIOLATION,
                "trials that used a checkpoint of another training run than their slot's "
                "(checkpoint training_seed != design.training_seeds[slot.training_run])",
                [tid],
            )  # fmt: skip


def _check_checkpoint_setting(out: _Collector, ctx: _Context) -> None:
    """checkpoint_setting: a slot ran a checkpoint of its own setting, and every checkpoint
    used belongs to a declared setting."""
    for t in ctx.attached:
        slot = ctx.slot_of(t)
        if slot is not None and slot["setting"] != t["setting"]:
            ck = ctx.checkpoints.get(int(t["checkpoint_id"]), {})
            out.add(
                "checkpoint_setting", VIOLATION,
                f"slot {slot['position']} is {slot['setting']} but ran a "
                f"{ck.get('setting', t['setting'])} checkpoint",
                [t["id"]],
            )  # fmt: skip
    settings = set(ctx.p.setting_names)
    for cid, tids in ctx.used.items():
        if ctx.checkpoints[cid]["setting"] not in settings:
            out.add(
                "checkpoint_setting", VIOLATION,
                f"{ctx.label(cid)}: setting not declared by the protocol", tids,
            )  # fmt: skip


def _check_criteria(out: _Collector, ctx: _Context) -> None:
    """criteria: each trial recorded the locked success and abort criteria in run_params."""
    want = ctx.p.criteria.to_dict()
    for t in ctx.attached:
        tid = int(t["id"])
        params = _params(t)
        if not isinstance(params, dict):
            what = "unreadable" if params == "invalid" else "not recorded"
            out.add("criteria", VIOLATION, f"run_params {what}: criteria cannot be verified", [tid])
            continue
        crit = params.get("criteria")
        if not isinstance(crit, dict):
            out.add("criteria", VIOLATION, "run_params has no criteria", [tid])
            continue
        for k, v in want.items():
            if k not in crit:
                out.add("criteria", VIOLATION, f"criterion {k} not recorded", [tid])
            elif not _close(crit[k], v):
                out.add(
                    "criteria", VIOLATION, f"criterion {k} = {crit[k]!r}, locked value {v!r}", [tid]
                )


def _check_condition_magnitudes(out: _Collector, ctx: _Context) -> None:
    """condition_magnitudes: run_params names the trial's condition and its locked magnitudes."""
    p = ctx.p
    for t in ctx.attached:
        params = _params(t)
        if not isinstance(params, dict) or t["condition"] not in p.condition_names:
            continue
        tid = int(t["id"])
        cond = params.get("condition")
        mags = p.condition(t["condition"]).magnitudes
        got = cond.get("magnitudes") if isinstance(cond, dict) else None
        if isinstance(cond, dict) and cond.get("name") not in (None, t["condition"]):
            out.add(
                "condition_magnitudes", VIOLATION,
                f"run_params names condition {cond.get('name')!r}, trial says {t['condition']!r}",
                [tid],
            )  # fmt: skip
        if mags and not isinstance(got, dict):
            out.add(
                "condition_magnitudes", VIOLATION,
                f"{t['condition']}: magnitudes not recorded", [tid],
            )  # fmt: skip
        elif mags:
            for k, v in mags.items():
                if k not in got or not _close(got[k], v):
                    out.add(
                        "condition_magnitudes", VIOLATION,
                        f"{t['condition']}: magnitude {k} = {got.get(k)!r}, locked value {v!r}",
                        [tid],
                    )  # fmt: skip


def _check_observation(out: _Collector, ctx: _Context) -> None:
    """observation: trials ran with the declared observation mode (as run_params records)."""
    want = ctx.p.design.observation
    for t in ctx.attached:
        params = _params(t)
        obs = params.get("observation") if isinstance(params, dict) else None
        if obs is not None and obs != want:
            out.add(
                "observation", VIOLATION,
                f"trials ran with {obs} observations, protocol declares {want}",
                [t["id"]],
            )  # fmt: skip


def _check_interruption(out: _Collector, ctx: _Context) -> None:
    """interruption: interrupted trials logged under the rule `rerun`; slots started more than
    once, or started and never logged, judged by the interruption rule.

    A slot whose trial is a rehearsal (the real-robot path against the AUBO simulator) was
    logged, by the rehearsal that claimed and started it: its starts are the rehearsal's, not
    an interrupted trial of the study (``rehearsal`` reports the slot). A start with no trial
    after it cannot be told apart and is judged by the rule."""
    p = ctx.p
    if p.interruption.rule == "rerun":
        for t in ctx.attached:
            if (t["abort_reason"] or "").strip() == INTERRUPTED:
                out.add(
                    "interruption", VIOLATION,
                    "interrupted trials were logged, but the interruption rule is `rerun` "
                    "(the slot should have been run again)",
                    [t["id"]],
                )  # fmt: skip
    if not hasattr(ctx.ledger, "slot_start_counts") or not ctx.slots:
        return
    rehearsed = {t["slot_id"] for t in ctx.rehearsal if t["slot_id"] is not None}
    starts = {
        sid: k for sid, k in ctx.ledger.slot_start_counts(ctx.pid).items() if sid not in rehearsed
    }
    trial_of = {t["slot_id"]: int(t["id"]) for t in ctx.attached if t["slot_id"] is not None}
    rerun = [sid for sid, k in starts.items() if k > 1 and sid in trial_of]
    lost = [sid for sid in starts if sid not in trial_of]
    record = p.interruption.rule == "record"
    if rerun:
        out.add(
            "interruption", VIOLATION if record else WARNING,
            f"{len(rerun)} slot(s) started more than once (interrupted, then rerun); the "
            f"interruption rule is `{p.interruption.rule}`",
            [trial_of[sid] for sid in rerun],
        )  # fmt: skip
    if lost:
        slot_by_id = ctx.slot_by_id
        pos = sorted(int(slot_by_id[sid]["position"]) for sid in lost if sid in slot_by_id)
        out.add(
            "interruption", VIOLATION if record else WARNING,
            f"{len(lost)} slot(s) started but never logged (interrupted; positions "
            f"{', '.join(map(str, pos[:10]))}{'...' if len(pos) > 10 else ''}): "
            + ("the rule `record` requires logging them" if record else "rerun pending"),
        )  # fmt: skip


def _cell_trials(ctx: _Context) -> dict[tuple[str, str], list[int]]:
    cells: dict[tuple[str, str], list[int]] = defaultdict(list)
    for t in ctx.attached:
        cells[(t["setting"], t["condition"])].append(int(t["id"]))
    return cells


def _check_missing_trials(out: _Collector, ctx: _Context) -> None:
    """missing_trials: every declared cell has its trials_per_cell trials."""
    cells, n = _cell_trials(ctx), ctx.p.design.trials_per_cell
    for s in ctx.p.setting_names:
        for c in ctx.p.condition_names:
            got = cells.get((s, c), [])
            if len(got) < n:
                out.add(
                    "missing_trials", VIOLATION,
                    f"{s} x {c}: {len(got)} of {n} trials recorded ({n - len(got)} missing)",
                )  # fmt: skip


def _check_extra_trials(out: _Collector, ctx: _Context) -> None:
    """extra_trials: no declared cell has more than its trials_per_cell trials."""
    cells, n = _cell_trials(ctx), ctx.p.design.trials_per_cell
    for s in ctx.p.setting_names:
        for c in ctx.p.condition_names:
            got = cells.get((s, c), [])
            if len(got) > n:
                out.add(
                    "extra_trials", VIOLATION,
                    f"{s} x {c}: {len(got)} trials recorded, {n} declared", got[n:],
                )  # fmt: skip


def _check_out_of_order(out: _Collector, ctx: _Context) -> None:
    """out_of_order: trial ids follow slot positions (within a block: a warning)."""
    slot_by_id = ctx.slot_by_id
    ordered = sorted(
        (t for t in ctx.attached if t["slot_id"] in slot_by_id), key=lambda t: int(t["id"])
    )
    max_pos, max_block = -1, -1
    for t in ordered:
        s = slot_by_id[t["slot_id"]]
        pos, blk = int(s["position"]), int(s["block"])
        if pos < max_pos:
            if blk == max_block:
                out.add(
                    "out_of_order", WARNING,
                    "trials run out of schedule order within their block "
                    "(the block still ran together)",
                    [t["id"]],
                )  # fmt: skip
            else:
                out.add(
                    "out_of_order", VIOLATION,
                    "trials run after a later block had started (randomised order broken)",
                    [t["id"]],
                )  # fmt: skip
        else:
            max_pos, max_block = pos, blk


def _check_checkpoint_weights(out: _Collector, ctx: _Context) -> None:
    """checkpoint_weights: each checkpoint of a declared setting used its locked weights."""
    settings = set(ctx.p.setting_names)
    for cid, tids in ctx.used.items():
        ck = ctx.checkpoints[cid]
        if ck["setting"] in settings:
            _weights(out, ctx.label(cid), ck, ctx.p.setting(ck["setting"]).weights, tids)


def _check_checkpoint_demos(out: _Collector, ctx: _Context) -> None:
    """checkpoint_demos: checkpoints were trained on the pinned demonstrations (unpinned: on
    one recorded dataset)."""
    design = ctx.p.design
    demos_seen: dict[Any, list[int]] = defaultdict(list)
    for cid, tids in ctx.used.items():
        ck = ctx.checkpoints[cid]
        demos_seen[ck.get("demos_sha256")].extend(tids)
        if design.demos_pinned and ck.get("demos_sha256") != design.demos_sha256:
            out.add(
                "checkpoint_demos", VIOLATION,
                f"{ctx.label(cid)}: trained on demonstrations "
                f"{str(ck.get('demos_sha256'))[:12]}, protocol pins {design.demos_sha256[:12]}",
                tids,
            )  # fmt: skip
    if design.demos_pinned:
        return
    if None in demos_seen:
        out.add(
            "checkpoint_demos", VIOLATION,
            "checkpoints with no recorded demonstrations hash", demos_seen[None],
        )  # fmt: skip
    known = [h for h in demos_seen if h is not None]
    if len(known) > 1:
        out.add(
            "checkpoint_demos", VIOLATION,
            f"checkpoints trained on {len(known)} different demonstration datasets",
            [i for h in known for i in demos_seen[h]],
        )  # fmt: skip


def _check_demos_unpinned(out: _Collector, ctx: _Context) -> None:
    """demos_unpinned: the protocol leaves the demonstrations unpinned (a warning)."""
    if not ctx.p.design.demos_pinned:
        out.add(
            "demos_unpinned", WARNING,
            'the protocol does not pin the demonstrations (design.demos_sha256 = "any")',
        )  # fmt: skip


def _check_checkpoint_config(out: _Collector, ctx: _Context) -> None:
    """checkpoint_config: each checkpoint's training config matches the protocol."""
    for cid, tids in ctx.used.items():
        _config(out, ctx.p, ctx.label(cid), ctx.checkpoints[cid], tids)


def _check_training_runs(out: _Collector, ctx: _Context) -> None:
    """training_runs: each setting ran the declared number of independent training runs."""
    runs: dict[str, set[Any]] = defaultdict(set)
    for t in ctx.attached:
        ck = ctx.checkpoints[int(t["checkpoint_id"])]
        seed = ck.get("training_seed")
        runs[t["setting"]].add(("seed", seed) if seed is not None else ("ckpt", ck["id"]))
    want = ctx.p.design.training_runs_per_setting
    for s in ctx.p.setting_names:
        if s in runs and len(runs[s]) < want:
            out.add(
                "training_runs", VIOLATION,
                f"{s}: {len(runs[s])} independent training run(s) (distinct checkpoints and "
                f"training seeds), {want} declared",
                [int(t["id"]) for t in ctx.attached if t["setting"] == s],
            )  # fmt: skip


def _protocol_checkpoints(ctx: _Context) -> dict[int, list[int]]:
    """The protocol's registered checkpoints -> their attached trials: those its trials ran,
    and those `train --locked` would keep for one of its (setting, training seed) runs."""
    runs = {(s.name, seed): dict(s.weights) for s in ctx.p.settings
            for seed in ctx.p.design.training_seeds}  # fmt: skip
    found = {cid: list(tids) for cid, tids in ctx.used.items()}
    for cid, ck in ctx.checkpoints.items():
        w = runs.get((ck["setting"], ck.get("training_seed")))
        got = ck.get("weights") or {}
        if (
            w is not None
            and not ck.get("external")
            and all(k in got and _close(got[k], v) for k, v in w.items())
        ):
            found.setdefault(cid, [])
    return found


def _check_training_mode(out: _Collector, ctx: _Context) -> None:
    """training_mode: each of the protocol's registered checkpoints was trained in its declared
    mode (solo unless ``design.training_mode`` says ensemble; violation), and a training
    deviation recorded in a checkpoint (``train --locked --deviation``) is shown (warning)."""
    design = ctx.p.design
    for cid, tids in sorted(_protocol_checkpoints(ctx).items()):
        cfg = ctx.checkpoints[cid].get("config")
        if not isinstance(cfg, dict):
            continue  # no config recorded: checkpoint_config says so
        mode = cfg.get("training_mode")
        kind = mode.get("kind", "solo") if isinstance(mode, dict) else "solo"
        size = int(mode.get("size") or 1) if isinstance(mode, dict) else 1
        got = "solo" if kind == "solo" else f"{kind} {size}"
        if kind != design.mode or (kind == "ensemble" and size > int(design.ensemble_size or 1)):
            want = "solo" if design.mode == "solo" else f"ensemble of up to {design.ensemble_size}"
            declared = "" if design.training_mode else " (design.training_mode not declared)"
            out.add(
                "training_mode", VIOLATION,
                f"{ctx.label(cid)}: trained {got}, the protocol trains {want}{declared}", tids,
            )  # fmt: skip
        for reason in cfg.get("deviations") or ():
            out.add(
                "training_mode", WARNING,
                f"{ctx.label(cid)}: trained with a recorded deviation: {reason}", tids,
            )  # fmt: skip


def _check_inert_condition(out: _Collector, ctx: _Context) -> None:
    """inert_condition: image-only conditions under state observations (declared: a warning;
    a state policy under an image protocol: a violation)."""
    p = ctx.p
    for c in p.inert_conditions():
        out.add(
            "inert_condition", WARNING,
            f"{c} perturbs only the image but the protocol declares state observations: its "
            f"cells replicate the unperturbed condition (declared before data; pooled contrasts "
            f"stay valid, no {c}-specific conclusion is possible)",
            [int(t["id"]) for t in ctx.attached if t["condition"] == c],
        )  # fmt: skip
    if p.design.observation != "image":
        return
    image_only = {x.name for x in p.conditions if x.acts_on and set(x.acts_on) <= {"image"}}
    for t in ctx.attached:
        if t["condition"] not in image_only:
            continue
        if _observation_of(t, ctx.checkpoints[int(t["checkpoint_id"])]) == "state":
            out.add(
                "inert_condition", VIOLATION,
                f"{t['condition']} trials ran a policy with state observations: the "
                "perturbation could not act, although the protocol declares images",
                [t["id"]],
            )  # fmt: skip


def _real_corrections(ctx: _Context) -> list[dict[str, Any]]:
    """Corrections of attached trials that give a real reason."""
    attached = {int(t["id"]) for t in ctx.attached}
    return [
        c for c in ctx.ledger.corrections()
        if not is_placeholder_reason(c["reason"]) and int(c["trial_id"]) in attached
    ]  # fmt: skip


def _check_correction_reason(out: _Collector, ctx: _Context) -> None:
    """correction_reason: every correction (of any trial) gives a real reason."""
    for c in ctx.ledger.corrections():
        if is_placeholder_reason(c["reason"]):
            out.add(
                "correction_reason", VIOLATION,
                f"correction {c['id']} ({c['action']}) has no real reason: {c['reason']!r}",
                [int(c["trial_id"])],
            )  # fmt: skip


def _check_exclusion(out: _Collector, ctx: _Context) -> None:
    """exclusion: attached trials excluded for a reason the protocol does not list (warning)."""
    listed = ctx.p.exclusions.reasons
    reasons = [r.lower() for r in listed]
    for c in _real_corrections(ctx):
        if c["action"] != "exclude":
            continue
        low = c["reason"].strip().lower()
        if not any(low.startswith(r) or f" {r}" in f" {low}" for r in reasons):
            out.add(
                "exclusion", WARNING,
                f"trial excluded for a reason the protocol does not list "
                f"({', '.join(listed) or 'none listed'}): {c['reason']!r}",
                [int(c["trial_id"])],
            )  # fmt: skip


def _check_relabel(out: _Collector, ctx: _Context) -> None:
    """relabel: attached trials whose outcome was relabelled after the trial (a warning)."""
    for c in _real_corrections(ctx):
        if c["action"] != "relabel":
            continue
        tid = int(c["trial_id"])
        t = ctx.by_id.get(tid, {})
        out.add(
            "relabel", WARNING,
            f"outcome relabelled after the trial (correction {c['id']}, "
            f"{'failure' if not t.get('success') else 'success'} -> "
            f"{'success' if c['new_success'] else 'failure'}): {c['reason']}",
            [tid],
        )  # fmt: skip


# Every check that needs the parsed protocol, run in this order by ``check`` (``chain`` and
# the stored texts' part of ``protocol_tampered`` run before the protocol is read).
CHECKS: tuple[Callable[[_Collector, _Context], None], ...] = (
    _check_protocol_tampered,
    _check_amendment,
    _check_schedule,
    _check_superseded,
    _check_unattached,
    _check_unblinded,
    _check_rehearsal,
    _check_pre_lock,
    _check_outside_schedule,
    _check_slot_mismatch,
    _check_checkpoint_setting,
    _check_criteria,
    _check_condition_magnitudes,
    _check_observation,
    _check_interruption,
    _check_missing_trials,
    _check_extra_trials,
    _check_out_of_order,
    _check_checkpoint_weights,
    _check_checkpoint_demos,
    _check_demos_unpinned,
    _check_checkpoint_config,
    _check_training_runs,
    _check_training_mode,
    _check_inert_condition,
    _check_correction_reason,
    _check_exclusion,
    _check_relabel,
)


def _observation_of(t: Mapping[str, Any], ck: Mapping[str, Any]) -> str | None:
    params = _params(t)
    if isinstance(params, dict) and params.get("observation") in ("state", "image"):
        return params["observation"]
    cfg = ck.get("config") or {}
    pol = cfg.get("policy") if isinstance(cfg, dict) else None
    if isinstance(pol, dict) and pol.get("obs_mode") in ("state", "image"):
        return pol["obs_mode"]
    return None


def _params(t: Mapping[str, Any]) -> Any:
    raw = t.get("run_params")
    if not raw:
        return None
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError):
        return "invalid"


def _weights(
    out: _Collector, label: str, ck: Mapping[str, Any], want: Mapping[str, float], tids: list[int]
) -> None:
    got = ck.get("weights")
    if not got:
        out.add("checkpoint_weights", VIOLATION, f"{label}: no loss weights recorded", tids)
        return
    diffs = [
        f"{k}={got.get(k)!r} (locked {v:g})"
        for k, v in want.items()
        if k not in got or not _close(got[k], v)
    ]
    extra = [k for k in got if k not in want and got[k]]
    if diffs or extra:
        out.add(
            "checkpoint_weights", VIOLATION,
            f"{label}: weights differ from the protocol: {', '.join(diffs + extra)}", tids,
        )  # fmt: skip


def _config(out: _Collector, p: Any, label: str, ck: Mapping[str, Any], tids: list[int]) -> None:
    cfg = ck.get("config")
    if not isinstance(cfg, dict):
        out.add(
            "checkpoint_config", WARNING,
            f"{label}: no training config recorded (preset, observation mode and conventions "
            "unverifiable)",
            tids,
        )  # fmt: skip
        return
    problems = []
    preset = cfg.get("preset")
    if preset is not None and preset != p.design.policy_preset:
        problems.append(f"preset {preset!r} (locked {p.design.policy_preset!r})")
    pol = cfg.get("policy")
    if isinstance(pol, dict) and pol.get("obs_mode") not in (None, p.design.observation):
        problems.append(f"obs_mode {pol.get('obs_mode')!r} (locked {p.design.observation!r})")
    reg = cfg.get("reg")
    if isinstance(reg, dict):
        for k in p.conventions.NUMERIC:
            if k in reg and not _close(reg[k], getattr(p.conventions, k)):
                problems.append(f"reg.{k} {reg[k]!r} (locked {getattr(p.conventions, k)!r})")
    if problems:
        out.add(
            "checkpoint_config", VIOLATION,
            f"{label}: trained differently from the protocol: {', '.join(problems)}", tids,
        )  # fmt: skip


def summary(devs: list[Deviation]) -> dict[str, int]:
    """Counts of violations and warnings."""
    v = sum(1 for d in devs if d.severity == VIOLATION)
    return {"violations": v, "warnings": len(devs) - v}
