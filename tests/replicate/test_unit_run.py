"""A protocol that declares the training run as its unit: the report and the verdict lead with
the run-level reading, label it preregistered, and still show the trial-level one."""

from __future__ import annotations

from replicate_synth import protocol_text

from mpreg.analysis import counts as C
from mpreg.analysis import report as R
from mpreg.analysis.verdict import verdict

COUNTS = {"full": 14, "jerk_only": 15, "curvature_only": 12, "neither": 9, "generic": 11}


def _run_study(make_study, unit):
    changes = {"analysis.unit": unit} if unit else {}
    if unit == "run":
        changes["analysis.primary_test"] = "permutation"
    st = make_study(protocol_text(**changes))
    st.append(st.records(COUNTS))
    return st


def test_run_unit_leads_both_readings(make_study):
    st = _run_study(make_study, "run")
    v = verdict(st.ledger)
    assert v["unit"] == "run" and v["run_level"]["preregistered"] is True
    h1 = v["hypotheses"][0]
    assert set(h1["readings"]) == {"trial", "run"} and h1["readings"]["trial"] is not None
    text = h1["conclusion"]
    assert "run-level reading (declared unit)" in text and "trial-level reading" in text
    assert text.index("run-level reading") < text.index("trial-level reading")
    assert v["run_level"]["comparisons"][0]["permutation"]["p_floor"] is not None

    ds = C.from_ledger(st.url)
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    assert doc["run_level"]["unit"] == "run" and doc["run_level"]["primary_test"] == "permutation"
    md = R.markdown(doc)
    assert "the protocol's declared unit" in md and "Run-level analysis (the protocol's unit)" in md
    assert "trial (every trial independent)" in md and "| training run |" in md


def test_absent_unit_keeps_the_trial_reading_first(make_study):
    st = _run_study(make_study, None)
    v = verdict(st.ledger)
    assert v["unit"] == "trial" and v["run_level"]["preregistered"] is False
    text = v["hypotheses"][0]["conclusion"]
    assert "trial-level reading (declared unit)" in text
    assert text.index("trial-level reading") < text.index("run-level reading")
