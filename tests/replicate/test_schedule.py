"""The schedule: deterministic from the seed, blocked, balanced, blinded."""

from __future__ import annotations

from collections import Counter

from replicate_synth import protocol_text

from mpreg.data import data_path
from mpreg.ledger.protocol import load_protocol
from mpreg.ledger.schedule import balance, blinding_codes, build_schedule


def _paper():
    return load_protocol(data_path("protocols", "paper-replication.toml"))


def test_deterministic_and_seed_dependent():
    p = _paper()
    a, b = build_schedule(p), build_schedule(_paper())
    assert a == b
    other = load_protocol(protocol_text(**{"randomisation.seed": 8}))
    base = load_protocol(protocol_text())
    assert build_schedule(other) != build_schedule(base)


def test_paper_schedule_is_blocked_and_balanced():
    p = _paper()
    slots = [s.to_dict() for s in build_schedule(p)]
    assert len(slots) == 400
    assert [s["position"] for s in slots] == list(range(400))
    b = balance(slots)
    assert set(b["cells"].values()) == {20} and len(b["cells"]) == 20
    assert set(b["blocks"].values()) == {5} and len(b["blocks"]) == 80
    # each block: every setting once, one condition
    for blk in range(80):
        rows = [s for s in slots if s["block"] == blk]
        assert sorted(s["setting"] for s in rows) == sorted(p.setting_names)
        assert len({s["condition"] for s in rows}) == 1
        assert len({s["replicate"] for s in rows}) == 1
    # rounds: blocks 4r..4r+3 cover every condition once
    for r in range(20):
        conds = {s["condition"] for s in slots if s["block"] // 4 == r}
        assert conds == set(p.condition_names)
    # training runs: 40 per setting per run, 10 per cell per run
    assert set(b["runs"].values()) == {40}
    per_cell_run = Counter((s["setting"], s["condition"], s["training_run"]) for s in slots)
    assert set(per_cell_run.values()) == {10}
    # shuffled: the within-block order is not always the same
    orders = {tuple(s["setting"] for s in slots if s["block"] == blk) for blk in range(80)}
    assert len(orders) > 10
    # distinct trial seeds
    assert len({s["trial_seed"] for s in slots}) == 400


def test_uneven_training_runs_differ_by_at_most_one():
    p = load_protocol(
        protocol_text(
            **{
                "design.trials_per_cell": 5,
                "design.training_runs_per_setting": 3,
                "design.training_seeds": [1, 2, 3],
            }
        )
    )
    slots = [s.to_dict() for s in build_schedule(p)]
    for s in p.setting_names:
        c = Counter(x["training_run"] for x in slots if x["setting"] == s)
        assert max(c.values()) - min(c.values()) <= 1 and sum(c.values()) == 20
        for cond in p.condition_names:
            cc = Counter(
                x["training_run"] for x in slots if x["setting"] == s and x["condition"] == cond
            )
            assert max(cc.values()) - min(cc.values()) <= 1


def test_blinding_codes():
    p = _paper()
    codes = blinding_codes(p)
    assert len(set(codes.values())) == 5
    assert all(len(c) == 4 and c not in p.setting_names for c in codes.values())
    slots = build_schedule(p)
    assert all(s.blind_code == codes[s.setting] for s in slots)
    open_p = load_protocol(protocol_text(**{"blinding.enabled": False}))
    assert blinding_codes(open_p) == {s: s for s in open_p.setting_names}


def test_stored_schedule_matches_and_is_immutable(study):
    import pytest

    from mpreg.ledger.errors import MpregError
    from mpreg.ledger.schedule import same_schedule, store_schedule

    assert len(study.slots) == 80
    assert same_schedule(study.slots, study.protocol) == []
    assert len(study.ledger.pending_slots(study.pid)) == 80
    with pytest.raises(MpregError, match="already has a schedule"):
        store_schedule(study.ledger, study.pid, study.protocol)
