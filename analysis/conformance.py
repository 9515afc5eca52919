"""Conformance of a ledger with its locked protocol: every deviation, its kind and its trials.

``check(ledger, protocol_id=None) -> list[Deviation]``. A *violation* invalidates the
preregistered analysis as it stands (``mpreg replicate check`` exits 1, ``verdict`` refuses
without ``--allow-deviations``); a *warning* is reported with the verdict but does not block
it. The kinds (documented in ``docs/protocol.md``):

chain, protocol_tampered, amendment, no_schedule, schedule_mismatch, missing_trials,
extra_trials, outside_schedule, slot_mismatch, out_of_order, pre_lock, superseded,
unattached, checkpoint_setting, checkpoint_weights, checkpoint_demos, checkpoint_config,
demos_unpinned, training_runs, criteria, condition_magnitudes, observation, interruption,
inert_condition, correction_reason, exclusion, relabel.

A trial is *attached* to the protocol when its ``protocol_id`` is the protocol's or its
``slot_id`` is one of the protocol's slots; only attached trials are analysed.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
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


def check(ledger: Any, protocol_id: int | None = None) -> list[Deviation]:
    """Every deviation of the ledger from the locked protocol (the one in force by default)."""
    from mpreg.ledger.protocol import canonical_text, load_protocol, locked_protocol
    from mpreg.ledger.schedule import same_schedule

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
    pid = int(row["id"])

    # ---- the ledger's integrity
    vr = ledger.verify()
    if not vr.ok:
        bad = [vr.first_bad_id] if vr.first_bad_id else []
        out.add("chain", VIOLATION, f"hash chain broken: {vr.message}", bad)

    # ---- the protocol text(s): stored text must hash to the stored sha256 and be canonical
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
    try:
        lp = locked_protocol(ledger, pid)
    except MpregError as exc:
        out.add("protocol_tampered", VIOLATION, f"protocol {pid} cannot be read: {exc}")
        return out.result()
    p = lp.protocol
    if json.loads(row["settings_json"]) != list(p.setting_names) or json.loads(
        row["conditions_json"]
    ) != list(p.condition_names):
        out.add(
            "protocol_tampered", VIOLATION,
            f"protocol {pid}: stored setting/condition lists differ from its text",
        )  # fmt: skip

    trials = ledger.trials()
    by_id = {int(t["id"]): t for t in trials}

    # ---- amendments in the chain leading to this protocol
    chain_rows = {int(r["id"]): r for r in rows}
    cur = row
    while cur is not None and cur.get("amends_id") is not None:
        prev_id = int(cur["amends_id"])
        before = [
            t for t in trials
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

    # ---- the schedule
    slots = ledger.slots(pid)
    slot_by_id = {int(s["id"]): s for s in slots}
    if not slots:
        out.add("no_schedule", VIOLATION, f"protocol {pid} has no schedule (`replicate schedule`)")
    else:
        bad = same_schedule(slots, p)
        if bad:
            out.add(
                "schedule_mismatch", VIOLATION,
                f"stored schedule differs from the protocol's at {len(bad)} positions "
                f"(first: {bad[0]})",
            )  # fmt: skip

    # ---- which trials belong to this protocol
    attached, superseded, pre_lock_free, unattached = [], [], [], []
    for t in trials:
        if t["protocol_id"] == pid or (t["slot_id"] is not None and t["slot_id"] in slot_by_id):
            attached.append(t)
        elif t["protocol_id"] is not None:
            superseded.append(t)
        elif t["recorded_at"] < lp.locked_at:
            pre_lock_free.append(t)
        else:
            unattached.append(t)
    if superseded:
        out.add(
            "superseded", WARNING,
            "trials logged under another protocol version: not analysed", _ids(superseded),
        )  # fmt: skip
    if pre_lock_free:
        out.add(
            "pre_lock", WARNING,
            "trials recorded before the protocol was locked (not attached to it, not analysed): "
            "the protocol may have been written with these data in view",
            _ids(pre_lock_free),
        )  # fmt: skip
    if unattached:
        out.add(
            "unattached", WARNING,
            "trials recorded after the lock without protocol/slot: not analysed",
            _ids(unattached),
        )  # fmt: skip

    checkpoints = {int(c["id"]): c for c in ledger.checkpoints()}
    settings, conditions = set(p.setting_names), set(p.condition_names)

    # ---- per trial
    for t in attached:
        tid = int(t["id"])
        start = t["started_at"] or t["recorded_at"]
        if start < lp.locked_at or t["recorded_at"] < lp.locked_at:
            out.add("pre_lock", VIOLATION, "trials run before the protocol was locked", [tid])
        if t["protocol_id"] != pid:
            out.add(
                "outside_schedule", VIOLATION,
                f"trials in protocol {pid}'s slots but logged without its protocol_id", [tid],
            )  # fmt: skip
        if t["setting"] not in settings or t["condition"] not in conditions:
            out.add(
                "outside_schedule", VIOLATION,
                f"trials in a setting/condition the protocol does not declare "
                f"({t['setting']}/{t['condition']})",
                [tid],
            )  # fmt: skip
        ck = checkpoints.get(int(t["checkpoint_id"]), {})
        slot = slot_by_id.get(t["slot_id"]) if t["slot_id"] is not None else None
        if slot is None:
            why = "without a slot" if t["slot_id"] is None else "in a slot of another protocol"
            out.add("outside_schedule", VIOLATION, f"trials logged {why}", [tid])
        else:
            if slot["setting"] != t["setting"]:
                out.add(
                    "checkpoint_setting", VIOLATION,
                    f"slot {slot['position']} is {slot['setting']} but ran a "
                    f"{ck.get('setting', t['setting'])} checkpoint",
                    [tid],
                )  # fmt: skip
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
            want = p.training_seed(int(slot["training_run"]))
            if ck.get("training_seed") != want:
                out.add(
                    "slot_mismatch", VIOLATION,
                    "trials that used a checkpoint of another training run than their slot's "
                    "(checkpoint training_seed != design.training_seeds[slot.training_run])",
                    [tid],
                )  # fmt: skip
        _check_run_params(out, p, t)
        if (t["abort_reason"] or "").strip() == INTERRUPTED and p.interruption.rule == "rerun":
            out.add(
                "interruption", VIOLATION,
                "interrupted trials were logged, but the interruption rule is `rerun` "
                "(the slot should have been run again)",
                [tid],
            )  # fmt: skip

    # ---- interruptions seen through slot starts (a start without a trial, or several starts)
    if hasattr(ledger, "slot_start_counts") and slots:
        starts = ledger.slot_start_counts(pid)
        trial_of = {t["slot_id"]: int(t["id"]) for t in attached if t["slot_id"] is not None}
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
            pos = sorted(int(slot_by_id[sid]["position"]) for sid in lost if sid in slot_by_id)
            out.add(
                "interruption", VIOLATION if record else WARNING,
                f"{len(lost)} slot(s) started but never logged (interrupted; positions "
                f"{', '.join(map(str, pos[:10]))}{'...' if len(pos) > 10 else ''}): "
                + ("the rule `record` requires logging them" if record else "rerun pending"),
            )  # fmt: skip

    # ---- cells: missing / extra
    cell_trials: dict[tuple[str, str], list[int]] = defaultdict(list)
    for t in attached:
        cell_trials[(t["setting"], t["condition"])].append(int(t["id"]))
    n = p.design.trials_per_cell
    for s in p.setting_names:
        for c in p.condition_names:
            got = cell_trials.get((s, c), [])
            if len(got) < n:
                out.add(
                    "missing_trials", VIOLATION,
                    f"{s} x {c}: {len(got)} of {n} trials recorded ({n - len(got)} missing)",
                )  # fmt: skip
            elif len(got) > n:
                out.add(
                    "extra_trials", VIOLATION,
                    f"{s} x {c}: {len(got)} trials recorded, {n} declared", got[n:],
                )  # fmt: skip

    # ---- run order: trial ids must follow slot positions
    ordered = sorted(
        (t for t in attached if t["slot_id"] in slot_by_id), key=lambda t: int(t["id"])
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

    # ---- checkpoints used by attached trials
    used: dict[int, list[int]] = defaultdict(list)
    for t in attached:
        used[int(t["checkpoint_id"])].append(int(t["id"]))
    demos_seen: dict[Any, list[int]] = defaultdict(list)
    for cid, tids in used.items():
        ck = checkpoints[cid]
        label = f"checkpoint {ck['sha256'][:12]} ({ck['setting']})"
        if ck["setting"] not in settings:
            out.add(
                "checkpoint_setting", VIOLATION,
                f"{label}: setting not declared by the protocol", tids,
            )  # fmt: skip
        else:
            _check_weights(out, label, ck, p.setting(ck["setting"]).weights, tids)
        demos_seen[ck.get("demos_sha256")].extend(tids)
        if p.design.demos_pinned and ck.get("demos_sha256") != p.design.demos_sha256:
            out.add(
                "checkpoint_demos", VIOLATION,
                f"{label}: trained on demonstrations {str(ck.get('demos_sha256'))[:12]}, "
                f"protocol pins {p.design.demos_sha256[:12]}",
                tids,
            )  # fmt: skip
        _check_config(out, p, label, ck, tids)
    if not p.design.demos_pinned:
        out.add(
            "demos_unpinned", WARNING,
            'the protocol does not pin the demonstrations (design.demos_sha256 = "any")',
        )  # fmt: skip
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

    # ---- independent training runs per setting
    runs: dict[str, set[Any]] = defaultdict(set)
    for t in attached:
        ck = checkpoints[int(t["checkpoint_id"])]
        seed = ck.get("training_seed")
        runs[t["setting"]].add(("seed", seed) if seed is not None else ("ckpt", ck["id"]))
    want = p.design.training_runs_per_setting
    for s in p.setting_names:
        if s in runs and len(runs[s]) < want:
            out.add(
                "training_runs", VIOLATION,
                f"{s}: {len(runs[s])} independent training run(s) (distinct checkpoints and "
                f"training seeds), {want} declared",
                [int(t["id"]) for t in attached if t["setting"] == s],
            )  # fmt: skip

    # ---- conditions that cannot act
    inert = p.inert_conditions()
    for c in inert:
        out.add(
            "inert_condition", WARNING,
            f"{c} perturbs only the image but the protocol declares state observations: its "
            f"cells replicate the unperturbed condition (declared before data; pooled contrasts "
            f"stay valid, no {c}-specific conclusion is possible)",
            [int(t["id"]) for t in attached if t["condition"] == c],
        )  # fmt: skip
    if p.design.observation == "image":
        image_only = {x.name for x in p.conditions if x.acts_on and set(x.acts_on) <= {"image"}}
        for t in attached:
            if t["condition"] not in image_only:
                continue
            ck = checkpoints[int(t["checkpoint_id"])]
            if _observation_of(t, ck) == "state":
                out.add(
                    "inert_condition", VIOLATION,
                    f"{t['condition']} trials ran a policy with state observations: the "
                    "perturbation could not act, although the protocol declares images",
                    [t["id"]],
                )  # fmt: skip

    # ---- corrections
    attached_ids = {int(t["id"]) for t in attached}
    reasons = [r.lower() for r in p.exclusions.reasons]
    for c in ledger.corrections():
        tid = int(c["trial_id"])
        if is_placeholder_reason(c["reason"]):
            out.add(
                "correction_reason", VIOLATION,
                f"correction {c['id']} ({c['action']}) has no real reason: {c['reason']!r}",
                [tid],
            )  # fmt: skip
            continue
        if tid not in attached_ids:
            continue
        if c["action"] == "exclude":
            low = c["reason"].strip().lower()
            if not any(low.startswith(r) or f" {r}" in f" {low}" for r in reasons):
                out.add(
                    "exclusion", WARNING,
                    f"trial excluded for a reason the protocol does not list "
                    f"({', '.join(p.exclusions.reasons) or 'none listed'}): {c['reason']!r}",
                    [tid],
                )  # fmt: skip
        elif c["action"] == "relabel":
            t = by_id.get(tid, {})
            out.add(
                "relabel", WARNING,
                f"outcome relabelled after the trial (correction {c['id']}, "
                f"{'failure' if not t.get('success') else 'success'} -> "
                f"{'success' if c['new_success'] else 'failure'}): {c['reason']}",
                [tid],
            )  # fmt: skip
    return out.result()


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


def _check_run_params(out: _Collector, p: Any, t: Mapping[str, Any]) -> None:
    tid = int(t["id"])
    params = _params(t)
    if not isinstance(params, dict):
        what = "unreadable" if params == "invalid" else "not recorded"
        out.add("criteria", VIOLATION, f"run_params {what}: criteria cannot be verified", [tid])
        return
    crit = params.get("criteria")
    want = p.criteria.to_dict()
    if not isinstance(crit, dict):
        out.add("criteria", VIOLATION, "run_params has no criteria", [tid])
    else:
        for k, v in want.items():
            if k not in crit:
                out.add("criteria", VIOLATION, f"criterion {k} not recorded", [tid])
            elif not _close(crit[k], v):
                out.add(
                    "criteria", VIOLATION, f"criterion {k} = {crit[k]!r}, locked value {v!r}", [tid]
                )
    cond = params.get("condition")
    if t["condition"] in p.condition_names:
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
    obs = params.get("observation")
    if obs is not None and obs != p.design.observation:
        out.add(
            "observation", VIOLATION,
            f"trials ran with {obs} observations, protocol declares {p.design.observation}",
            [tid],
        )  # fmt: skip


def _check_weights(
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


def _check_config(
    out: _Collector, p: Any, label: str, ck: Mapping[str, Any], tids: list[int]
) -> None:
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
