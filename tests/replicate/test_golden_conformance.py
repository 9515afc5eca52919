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
