"""Golden pins: `check`'s full output (kind, severity, message, trials) on the test fixtures.

Each scenario builds a ledger from the replicate fixtures (``replicate_synth.Study``) with
one or several departures from the protocol, the same ones ``test_conformance.py`` tests one
by one, plus a scenario with many at once. The expected deviations in
``golden/conformance.json`` were computed with ``analysis.conformance.check`` as it stood
before it was split into one function per kind (issue 13): regression pins of our own
output, so a restructuring that changes any message, severity or trial list fails here.
Regenerate only for a deliberate change: ``python tests/replicate/test_golden_conformance.py``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from replicate_synth import DEMOS, Study, protocol_text  # noqa: E402

GOLDEN = Path(__file__).parent / "golden" / "conformance.json"


def _ckpt(st: Study, setting: str, run: int, **changes: Any) -> str:
    """Register one extra checkpoint for (setting, run) with changed metadata."""
    p = st.protocol
    w = dict(p.setting(setting).weights)
    w.update(changes.pop("weights", {}))
    kw = {"training_seed": p.training_seed(run), "demos_sha256": DEMOS, "weights": w,
          "config": {"preset": "smoke", "policy": {"obs_mode": "image"}}}  # fmt: skip
    kw.update(changes)
    sha = hashlib.sha256(json.dumps([setting, run, kw], default=str).encode()).hexdigest()
    st.ledger.register_checkpoint(sha, setting, **kw)
    return sha


def _slot(st: Study, **want: Any) -> int:
    return next(i for i, s in enumerate(st.slots) if all(s[k] == v for k, v in want.items()))


def conforming(st: Study) -> None:
    st.append(st.records())


def empty(st: Study) -> None:
    """No trials at all: the scenario is the locked protocol and its schedule alone."""


def missing_and_extra(st: Study) -> None:
    recs = st.records()
    st.append(recs[:-1] + [dict(recs[0], slot_id=None, seed=1)])


def stray_trials(st: Study) -> None:
    recs = st.records()
    st.append(recs[:-1] + [dict(recs[-1], protocol_id=None),
                           dict(recs[0], slot_id=None, protocol_id=None, seed=1)])  # fmt: skip


def out_of_order(st: Study) -> None:
    recs = st.records()
    recs[0], recs[10] = recs[10], recs[0]
    recs[20], recs[21] = recs[21], recs[20]
    st.append(recs)


def pre_lock(st: Study) -> None:
    recs = st.records()
    recs[3] = dict(recs[3], started_at="2020-01-01T00:00:00Z", ended_at="2020-01-01T00:01:00Z")
    st.append(recs)


def checkpoints(st: Study) -> None:
    recs = st.records()
    i = _slot(st, setting="jerk_only", training_run=0)
    recs[i] = dict(recs[i], checkpoint=_ckpt(st, "jerk_only", 0, weights={"jerk": 0.02}))
    i = _slot(st, setting="full", training_run=1)
    recs[i] = dict(recs[i], checkpoint=_ckpt(st, "full", 1, demos_sha256="e" * 64))
    i = _slot(st, setting="neither", training_run=1)
    cfg = {"preset": "cpu", "reg": {"curvature_floor": 0.01}}
    recs[i] = dict(recs[i], checkpoint=_ckpt(st, "neither", 1, config=cfg))
    i = _slot(st, setting="generic", training_run=0)
    recs[i] = dict(recs[i], checkpoint=_ckpt(st, "generic", 0, weights={}, config=None))
    st.append(recs)


def other_setting(st: Study) -> None:
    recs = st.records()
    i = _slot(st, setting="jerk_only")
    run = st.slots[i]["training_run"]
    recs[i] = dict(recs[i], setting="full", checkpoint=st.ckpt[("full", run)])
    st.append(recs)


def training_runs(st: Study) -> None:
    recs = st.records()
    for i, s in enumerate(st.slots):
        if s["setting"] == "neither":
            recs[i] = dict(recs[i], checkpoint=st.ckpt[("neither", 0)])
    twin = _ckpt(st, "full", 0, path="twin")
    for i, s in enumerate(st.slots):
        if s["setting"] == "full" and s["training_run"] == 1:
            recs[i] = dict(recs[i], checkpoint=twin)
    st.append(recs)


def run_params(st: Study) -> None:
    recs = st.records()
    rp = st.protocol.run_params(recs[7]["condition"])
    rp["criteria"]["task_budget_s"] = 30.0
    del rp["criteria"]["dwell_s"]
    recs[7] = dict(recs[7], run_params=rp)
    recs[2] = dict(recs[2], run_params=None)
    recs[3] = dict(recs[3], run_params=[1, 2])
    rp = st.protocol.run_params(recs[4]["condition"])
    rp["observation"] = "state"
    rp["condition"]["name"] = "elsewhere"
    recs[4] = dict(recs[4], run_params=rp)
    recs[5] = dict(recs[5], seed=recs[5]["seed"] + 1)
    st.append(recs)


def magnitudes(st: Study) -> None:
    recs = st.records()
    i = _slot(st, condition="pose")
    rp = st.protocol.run_params("pose")
    rp["condition"]["magnitudes"]["offset_max_m"] = 0.08
    recs[i] = dict(recs[i], run_params=rp)
    j = _slot(st, condition="pose", setting="neither")
    rp = st.protocol.run_params("pose")
    rp["condition"].pop("magnitudes")
    recs[j] = dict(recs[j], run_params=rp)
    st.append(recs)


def corrections(st: Study) -> None:
    ids = [r["id"] for r in st.append(st.records())]
    st.ledger.correct(ids[0], "relabel", "n/a", "alice", new_success=False)
    st.ledger.correct(ids[1], "exclude", "hardware_fault: sensor dropout", "alice")
    st.ledger.correct(ids[2], "exclude", "looked odd to the operator", "bob")
    st.ledger.correct(ids[3], "relabel", "video shows plug not seated", "bob", new_success=False)
    st.ledger.correct(ids[4], "exclude", "software_crash in the sim", "bob")
    st.sql("UPDATE corrections SET reason = '   ' WHERE id = 5")


def chain(st: Study) -> None:
    st.append(st.records())
    st.sql("UPDATE trials SET success = 1 - success WHERE id = 3")


def protocol_edited(st: Study) -> None:
    st.append(st.records())
    st.sql("UPDATE protocols SET text = replace(text, 'task_budget_s = 25.0', "
           "'task_budget_s = 40.0') WHERE id = 1")  # fmt: skip


def protocol_rewritten(st: Study) -> None:
    st.append(st.records())
    row = st.ledger.protocols()[0]
    text = row["text"].replace("task_budget_s = 25.0", "task_budget_s = 40.0")
    sha = hashlib.sha256(text.encode()).hexdigest()
    st.sql(f"UPDATE protocols SET text = '{text}', sha256 = '{sha}' WHERE id = 1")


def protocol_lists(st: Study) -> None:
    st.append(st.records())
    st.sql("UPDATE protocols SET settings_json = '[\"full\"]' WHERE id = 1")


def lighting_state_policy(st: Study) -> None:
    recs = st.records()
    for i, s in enumerate(st.slots):
        if s["condition"] == "lighting":
            rp = st.protocol.run_params("lighting")
            rp["observation"] = "state"
            recs[i] = dict(recs[i], run_params=rp)
    st.append(recs)


def interrupted(st: Study) -> None:
    recs = st.records()
    recs[6] = dict(recs[6], success=False, aborted=True, abort_reason="interrupted")
    st.ledger.mark_started([st.slots[0]["id"]])
    st.ledger.mark_started([st.slots[0]["id"]])
    st.ledger.mark_started([st.slots[-1]["id"]])
    st.append(recs[:-1])


def schedule_altered(st: Study) -> None:
    st.sql("UPDATE slots SET trial_seed = trial_seed + 1 WHERE position = 0")
    st.append(st.records()[:5])


def amendments(st: Study) -> None:
    from mpreg.ledger.protocol import load_protocol, lock

    amended = load_protocol(protocol_text(**{"criteria.success.dwell_s": 1.0}))
    lock(st.ledger, amended, amends_id=1, reason="dwell time too short for the sim")
    st.append(st.records())  # attached to protocol 1
    lock(st.ledger, load_protocol(protocol_text(**{"criteria.success.dwell_s": 2.0})),
         amends_id=2, reason="changed again")  # fmt: skip


def many(st: Study) -> None:
    """Several departures at once, so their interplay is pinned too."""
    recs = st.records()
    recs[0], recs[10] = recs[10], recs[0]
    recs[3] = dict(recs[3], started_at="2020-01-01T00:00:00Z", ended_at="2020-01-01T00:01:00Z")
    recs[6] = dict(recs[6], success=False, aborted=True, abort_reason="interrupted")
    i = _slot(st, setting="jerk_only", training_run=1)
    recs[i] = dict(recs[i], checkpoint=_ckpt(st, "jerk_only", 1, weights={"curvature": 0.5}))
    extra = dict(recs[1], slot_id=None, seed=99)
    ids = [r["id"] for r in st.append(recs[:-2] + [extra])]
    st.ledger.correct(ids[8], "exclude", "tbd", "carol")
    st.ledger.correct(ids[9], "relabel", "gripper slipped on video", "carol", new_success=True)


# name -> (protocol changes or None for the default fixture, schedule stored?, build)
SCENARIOS: dict[str, tuple[dict[str, Any] | None, bool, Callable[[Study], None]]] = {
    "conforming": (None, True, conforming),
    "empty": (None, True, empty),
    "no_schedule": (None, False, conforming),
    "missing_and_extra": (None, True, missing_and_extra),
    "stray_trials": (None, True, stray_trials),
    "out_of_order": (None, True, out_of_order),
    "pre_lock": (None, True, pre_lock),
    "checkpoints": (None, True, checkpoints),
    "other_setting": (None, True, other_setting),
    "training_runs": (None, True, training_runs),
    "run_params": (None, True, run_params),
    "magnitudes": ({"conditions.pose.magnitudes": {"offset_max_m": 0.05}}, True, magnitudes),
    "corrections": (None, True, corrections),
    "chain": (None, True, chain),
    "protocol_edited": (None, True, protocol_edited),
    "protocol_rewritten": (None, True, protocol_rewritten),
    "protocol_lists": (None, True, protocol_lists),
    "inert_lighting": ({"design.observation": "state"}, True, conforming),
    "lighting_state_policy": (None, True, lighting_state_policy),
    "interrupted_rerun": (None, True, interrupted),
    "interrupted_record": ({"interruption.rule": "record"}, True, interrupted),
    "schedule_altered": (None, True, schedule_altered),
    "amendments": (None, True, amendments),
    "demos_unpinned": ({"design.demos_sha256": "any"}, True, checkpoints),
    "many": (None, True, many),
}


def _run(tmp: Path, name: str) -> tuple[list[dict[str, Any]], Any]:
    """check's deviations on the scenario's ledger, and what ``ledger.verify`` says of it."""
    from mpreg.analysis.conformance import check

    changes, schedule, build = SCENARIOS[name]
    st = Study(tmp, protocol_text(**changes) if changes else None, schedule)
    try:
        build(st)
        return [d.to_dict() for d in check(st.ledger)], st.ledger.verify()
    finally:
        st.ledger.close()


def _own(devs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The deviations check derives itself (``chain`` relays ``ledger.verify``, whose coverage
    and messages the ledger's own tests pin)."""
    return [d for d in devs if d["kind"] != "chain"]


def _expected() -> dict[str, list[dict[str, Any]]]:
    return json.loads(GOLDEN.read_text(encoding="utf-8"))


def test_every_scenario_is_pinned():
    assert sorted(_expected()) == sorted(SCENARIOS)


# ------------------------------------------------------------ the independent expectation
# What each scenario's construction must make `check` report, written from the scenario and the
# deviation kinds' meaning (analysis/conformance.py's docstring), not from check's output: the
# kind, the severity and exactly which trials, and for the count deviations the message.
# The golden file above pins the rest of each message (a regression pin of our own output).


class Facts:
    """What an oracle needs of a built scenario: the schedule, the trials, their slots."""

    def __init__(self, st: Study) -> None:
        self.st = st
        self.trials = st.ledger.trials()
        self.by_slot = {t["slot_id"]: t["id"] for t in self.trials if t["slot_id"] is not None}
        self.n = st.protocol.design.trials_per_cell
        self.cells = [(s, c) for s in st.protocol.setting_names
                      for c in st.protocol.condition_names]  # fmt: skip

    def tid(self, slot_index: int) -> int:
        """The id of the trial logged for the schedule's slot at ``slot_index``."""
        return self.by_slot[self.st.slots[slot_index]["id"]]

    def ids(self, **want: Any) -> list[int]:
        """Ids of the logged trials whose slot has these fields (all trials: no fields)."""
        slot = {s["id"]: s for s in self.st.slots}
        return sorted(t["id"] for t in self.trials
                      if all(slot.get(t["slot_id"], {}).get(k) == v for k, v in want.items())
                      and (t["slot_id"] is not None or not want))  # fmt: skip

    def cell(self, slot_index: int) -> tuple[str, str]:
        s = self.st.slots[slot_index]
        return s["setting"], s["condition"]

    def missing(self, recorded: dict[tuple[str, str], int] | None = None) -> list[tuple]:
        """missing_trials for every cell short of its declared count (``recorded``: per cell,
        how many trials count; absent cells count ``n``)."""
        recorded = recorded or {}
        out = []
        for s, c in self.cells:
            got = recorded.get((s, c), self.n)
            if got < self.n:
                msg = f"{s} x {c}: {got} of {self.n} trials recorded ({self.n - got} missing)"
                out.append(("missing_trials", "violation", (), msg))
        return out

    def none_recorded(self) -> dict[tuple[str, str], int]:
        return dict.fromkeys(self.cells, 0)

    def extra(self, cell: tuple[str, str], trials: list[int]) -> tuple:
        s, c = cell
        msg = f"{s} x {c}: {self.n + len(trials)} trials recorded, {self.n} declared"
        return ("extra_trials", "violation", tuple(trials), msg)

    def out_of_order(self) -> list[tuple]:
        """From the logged order alone: a trial logged after a trial of a later block broke
        the blocks (violation); one logged after a later position of its own block, the order
        within the block (warning)."""
        slot = {s["id"]: s for s in self.st.slots}
        seen: list[dict[str, Any]] = []
        across, within = [], []
        for t in self.trials:
            s = slot.get(t["slot_id"])
            if s is None:
                continue
            if any(p["block"] > s["block"] for p in seen):
                across.append(t["id"])
            elif any(p["block"] == s["block"] and p["position"] > s["position"] for p in seen):
                within.append(t["id"])
            seen.append(s)
        out = []
        if across:
            out.append(("out_of_order", "violation", tuple(across), None))
        if within:
            out.append(("out_of_order", "warning", tuple(within), None))
        return out

    def slot_index(self, **want: Any) -> int:
        return _slot(self.st, **want)


def _x_conforming(f: Facts) -> list[tuple]:
    return []


def _x_empty(f: Facts) -> list[tuple]:
    return f.missing(f.none_recorded())


def _x_no_schedule(f: Facts) -> list[tuple]:
    no_schedule = ("no_schedule", "violation", (), f"protocol {f.st.pid} has no schedule "
                   "(`replicate schedule`)")  # fmt: skip
    return [no_schedule, *f.missing(f.none_recorded())]


def _x_missing_and_extra(f: Facts) -> list[tuple]:
    extra = [f.trials[-1]["id"]]  # the copy of the first record, appended last, no slot
    return [*f.missing({f.cell(-1): f.n - 1}), f.extra(f.cell(0), extra),
            ("outside_schedule", "violation", tuple(extra), None)]  # fmt: skip


def _x_stray_trials(f: Facts) -> list[tuple]:
    no_protocol, no_slot = f.trials[-2]["id"], f.trials[-1]["id"]
    return [("outside_schedule", "violation", (no_protocol,), None),
            ("unattached", "warning", (no_slot,), None)]  # fmt: skip


def _x_out_of_order(f: Facts) -> list[tuple]:
    return f.out_of_order()


def _x_pre_lock(f: Facts) -> list[tuple]:
    return [("pre_lock", "violation", (f.tid(3),), None)]


def _checkpoint_changes(f: Facts) -> list[tuple]:
    i = f.slot_index(setting="jerk_only", training_run=0)
    j = f.slot_index(setting="full", training_run=1)
    k = f.slot_index(setting="neither", training_run=1)
    g = f.slot_index(setting="generic", training_run=0)
    return [("checkpoint_weights", "violation", (f.tid(i),), None),
            ("checkpoint_demos", "violation", (f.tid(j),), None),
            ("checkpoint_config", "violation", (f.tid(k),), None),
            ("checkpoint_config", "warning", (f.tid(g),), None)]  # fmt: skip


def _x_checkpoints(f: Facts) -> list[tuple]:
    return _checkpoint_changes(f)


def _x_demos_unpinned(f: Facts) -> list[tuple]:
    per_checkpoint = [d for d in _checkpoint_changes(f) if d[0] != "checkpoint_demos"]
    return [*per_checkpoint, ("checkpoint_demos", "violation", tuple(f.ids()), None),
            ("demos_unpinned", "warning", (), None)]  # fmt: skip


def _x_other_setting(f: Facts) -> list[tuple]:
    i = f.slot_index(setting="jerk_only")
    now_full = ("full", f.cell(i)[1])
    last_of_cell = max(t["id"] for t in f.trials if (t["setting"], t["condition"]) == now_full)
    return [
        ("checkpoint_setting", "violation", (f.tid(i),), None),
        f.extra(now_full, [last_of_cell]),
        *f.missing({f.cell(i): f.n - 1}),
    ]


def _x_training_runs(f: Facts) -> list[tuple]:
    other_run = f.ids(setting="neither", training_run=1) + f.ids(setting="full", training_run=1)
    return [
        ("slot_mismatch", "violation", tuple(sorted(other_run)), None),
        ("training_runs", "violation", tuple(f.ids(setting="full")), None),
        ("training_runs", "violation", tuple(f.ids(setting="neither")), None),
    ]


def _x_run_params(f: Facts) -> list[tuple]:
    out = [("criteria", "violation", (f.tid(7),), "criterion dwell_s not recorded"),
           ("criteria", "violation", (f.tid(7),), None),  # task_budget_s 30 for 25
           ("criteria", "violation", (f.tid(2), f.tid(3)), None),  # no usable run_params
           ("observation", "violation", (f.tid(4),), None),
           ("condition_magnitudes", "violation", (f.tid(4),), None),  # names another condition
           ("slot_mismatch", "violation", (f.tid(5),), None)]  # fmt: skip
    if f.cell(4)[1] == "lighting":  # a state policy under lighting: the perturbation is inert
        out.append(("inert_condition", "violation", (f.tid(4),), None))
    return out


def _x_magnitudes(f: Facts) -> list[tuple]:
    i, j = f.slot_index(condition="pose"), f.slot_index(condition="pose", setting="neither")
    return [
        ("condition_magnitudes", "violation", (f.tid(i),), None),
        ("condition_magnitudes", "violation", (f.tid(j),), "pose: magnitudes not recorded"),
    ]


def _x_corrections(f: Facts) -> list[tuple]:
    t = [x["id"] for x in f.trials]
    return [
        ("correction_reason", "violation", (t[0],), None),  # 'n/a'
        ("exclusion", "warning", (t[2],), None),  # a reason the protocol does not list
        ("relabel", "warning", (t[3],), None),
        ("correction_reason", "violation", (t[4],), None),
    ]  # blanked behind the triggers


def _x_chain(f: Facts) -> list[tuple]:
    return []  # only the chain, which verify reports (and the test checks separately)


def _x_protocol_edited(f: Facts) -> list[tuple]:
    return [("protocol_tampered", "violation", (), None),
            ("criteria", "violation", tuple(f.ids()),
             "criterion task_budget_s = 25.0, locked value 40.0")]  # fmt: skip


def _x_protocol_rewritten(f: Facts) -> list[tuple]:
    return [("criteria", "violation", tuple(f.ids()),
             "criterion task_budget_s = 25.0, locked value 40.0")]  # fmt: skip


def _x_protocol_lists(f: Facts) -> list[tuple]:
    return [("protocol_tampered", "violation", (), None)]


def _x_inert_lighting(f: Facts) -> list[tuple]:
    return [("inert_condition", "warning", tuple(f.ids(condition="lighting")), None)]


def _x_lighting_state_policy(f: Facts) -> list[tuple]:
    lighting = tuple(f.ids(condition="lighting"))
    return [
        ("inert_condition", "violation", lighting, None),
        ("observation", "violation", lighting, None),
    ]


def _interruptions(f: Facts, rule: str) -> list[tuple]:
    severity = "violation" if rule == "record" else "warning"
    out = [
        *f.missing({f.cell(-1): f.n - 1}),
        ("interruption", severity, (), None),  # the last slot: started, never logged
        ("interruption", severity, (f.tid(0),), None),  # the first: started more than once
    ]
    if rule == "rerun":  # an 'interrupted' trial logged although the rule reruns the slot
        out.append(("interruption", "violation", (f.tid(6),), None))
    return out


def _x_interrupted_rerun(f: Facts) -> list[tuple]:
    return _interruptions(f, "rerun")


def _x_interrupted_record(f: Facts) -> list[tuple]:
    return _interruptions(f, "record")


def _x_schedule_altered(f: Facts) -> list[tuple]:
    first = {f.cell(i) for i in range(5)}
    runs = [("training_runs", "violation", tuple(f.ids(setting=s)), None)
            for s in f.st.protocol.setting_names if f.ids(setting=s)]  # fmt: skip
    return [
        ("schedule_mismatch", "violation", (), None),
        ("slot_mismatch", "violation", (f.tid(0),), None),
        *f.missing({c: (1 if c in first else 0) for c in f.cells}),
        *runs,
    ]


def _x_amendments(f: Facts) -> list[tuple]:
    every = tuple(f.ids())
    return [("amendment", "warning", (), None),  # protocol 2, before any trial
            ("amendment", "violation", every, None),  # protocol 3, after every trial
            ("superseded", "warning", every, None),  # logged under protocol 1
            ("no_schedule", "violation", (), "protocol 3 has no schedule (`replicate schedule`)"),
            *f.missing(f.none_recorded())]  # fmt: skip


def _x_many(f: Facts) -> list[tuple]:
    i = f.slot_index(setting="jerk_only", training_run=1)
    extra = f.trials[-1]["id"]
    t = [x["id"] for x in f.trials]
    return [*f.out_of_order(), ("pre_lock", "violation", (f.tid(3),), None),
            ("interruption", "violation", (f.tid(6),), None),
            ("checkpoint_weights", "violation", (f.tid(i),), None),
            f.extra(f.cell(1), [extra]), ("outside_schedule", "violation", (extra,), None),
            *f.missing({f.cell(-2): f.n - 1, f.cell(-1): f.n - 1}),
            ("correction_reason", "violation", (t[8],), None),  # 'tbd'
            ("relabel", "warning", (t[9],), None)]  # fmt: skip


def _oracle(name: str, tmp: Path) -> tuple[list[dict[str, Any]], list[tuple]]:
    """check's own deviations on the scenario, and the independent expectation for it."""
    from mpreg.analysis.conformance import check

    changes, schedule, build = SCENARIOS[name]
    st = Study(tmp, protocol_text(**changes) if changes else None, schedule)
    try:
        build(st)
        devs = _own([d.to_dict() for d in check(st.ledger)])
        return devs, globals()[f"_x_{name}"](Facts(st))
    finally:
        st.ledger.close()


def test_every_scenario_has_an_independent_expectation():
    assert sorted(n for n in SCENARIOS if f"_x_{n}" in globals()) == sorted(SCENARIOS)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_check_finds_what_each_scenario_built(name, tmp_path):
    """check reports exactly the departures the scenario made: each kind and severity once per
    departure, on exactly its trials, and the stated message where the expectation gives one."""
    devs, expected = _oracle(name, tmp_path)
    got = Counter((d["kind"], d["severity"], tuple(d["trials"])) for d in devs)
    assert got == Counter(e[:3] for e in expected)
    for kind, severity, trials, message in expected:
        if message is not None:
            assert {"kind": kind, "severity": severity, "message": message,
                    "trials": list(trials)} in devs  # fmt: skip


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_check_output_unchanged(name, tmp_path):
    devs, vr = _run(tmp_path, name)
    assert _own(devs) == _own(_expected()[name])
    chain = [d for d in devs if d["kind"] == "chain"]
    if vr.ok:
        assert chain == []
    else:
        bad = [vr.first_bad_id] if vr.first_bad_id else []
        msg = f"hash chain broken: {vr.message}"
        assert chain == [{"kind": "chain", "severity": "violation", "message": msg, "trials": bad}]


def test_chain_scenarios_were_caught(tmp_path):
    """The tampering scenarios the chain covered when the pins were made still break it."""
    for name in ("chain", "corrections"):
        assert any(d["kind"] == "chain" for d in _expected()[name])
        (tmp_path / name).mkdir()
        _, vr = _run(tmp_path / name, name)
        assert not vr.ok


# The deviation kinds check documented when the pins were made; the scenarios reach each.
# Kinds added later (e.g. ``rehearsal``) are new behaviour, tested where they were added.
PINNED_KINDS = frozenset(
    "chain protocol_tampered amendment no_schedule schedule_mismatch missing_trials "
    "extra_trials outside_schedule slot_mismatch out_of_order pre_lock superseded unattached "
    "checkpoint_setting checkpoint_weights checkpoint_demos checkpoint_config demos_unpinned "
    "training_runs criteria condition_magnitudes observation interruption inert_condition "
    "correction_reason exclusion relabel".split()
)


def test_scenarios_cover_every_pinned_kind():
    """The pins reach every kind documented at pin time, and each is still documented."""
    from mpreg.analysis import conformance

    doc = conformance.__doc__ or ""
    listed = doc.split("The kinds")[1].split("A trial is")[0]
    documented = {k.strip(" .\n") for k in listed.split(":", 1)[1].split(",")}
    seen = {d["kind"] for devs in _expected().values() for d in devs}
    assert seen == PINNED_KINDS
    assert PINNED_KINDS <= documented, sorted(PINNED_KINDS - documented)


def _write() -> None:
    import tempfile

    out = {}
    for name in sorted(SCENARIOS):
        with tempfile.TemporaryDirectory() as d:
            out[name] = _run(Path(d), name)[0]
    GOLDEN.write_text(json.dumps(out, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"wrote {GOLDEN}: {sum(len(v) for v in out.values())} deviations")


if __name__ == "__main__":
    _write()
