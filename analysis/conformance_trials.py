"""Conformance checks of the protocol, its schedule, the trials and their corrections: one
``_check_<kind>(out, ctx)`` per deviation kind (``analysis.conformance`` lists and runs them)."""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from typing import Any

from mpreg.analysis.conformance_context import (
    INTERRUPTED,
    VIOLATION,
    WARNING,
    _close,
    _Collector,
    _Context,
    _ids,
    _observation_of,
    _params,
    is_placeholder_reason,
)
from mpreg.ledger.errors import MpregError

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
