"""`mpreg report`: paper numbers, counts files, ledgers with corrections, outputs, bad input."""

from __future__ import annotations

import json

import pytest
from statsmodels.stats.proportion import proportion_confint
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger

runner = CliRunner()

PAPER = {
    "full": (70, 87.5),
    "jerk_only": (70, 87.5),
    "curvature_only": (69, 86.25),
    "neither": (66, 82.5),
    "generic": (67, 83.75),
}


def run(*args: str):
    return runner.invoke(app, ["report", *args])


def run_json(*args: str) -> dict:
    res = run(*args, "--format", "json")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_paper_reproduces_every_number():
    doc = run_json("--paper")
    assert [r["setting"] for r in doc["settings"]] == list(PAPER)
    for r in doc["settings"]:
        k, pct = PAPER[r["setting"]]
        assert (r["successes"], r["trials"]) == (k, 80)
        assert r["rate"] * 100 == pct
        assert (r["wilson_low"], r["wilson_high"]) == proportion_confint(k, 80, method="wilson")
    f = doc["factorial"]
    assert f["main_effect_jerk"]["estimate"] == 3.125
    assert f["main_effect_curvature"]["estimate"] == 1.875
    assert f["interaction"]["estimate"] == -3.75
    simple = {e["name"]: e["estimate"] for e in f["simple_effects"]}
    assert simple == {
        "jerk_without_curvature": 5.0,
        "jerk_with_curvature": 1.25,
        "curvature_without_jerk": 3.75,
        "curvature_with_jerk": 0.0,
    }
    for e in (f["main_effect_jerk"], f["main_effect_curvature"], f["interaction"]):
        assert e["low"] < e["estimate"] < e["high"] and "MOVER" in e["method"]
    pairs = {(p["a"], p["b"]): p for p in doc["pairwise"]}
    assert len(pairs) == 10
    assert pairs[("full", "neither")]["difference"] == 0.05
    assert pairs[("full", "generic")]["difference"] == 0.0375
    assert pairs[("neither", "generic")]["difference"] == -0.0125
    assert all(p["p_holm"] >= p["p_value"] for p in pairs.values())
    assert "score test" in pairs[("full", "neither")]["test"]
    assert doc["conditions"] == []
    assert doc["model"]["fitted"] is False and doc["model"]["reason"]
    sc = doc["system_comparison"]
    assert sc["excluded_from_component_attribution"] is True
    assert [(r["setting"], r["successes"]) for r in sc["settings"]] == [
        ("full", 70), ("foar", 67), ("diffusion_policy", 58), ("vision_only_bc", 49)
    ]  # fmt: skip
    caveats = " ".join(doc["caveats"]).lower()
    for words in ("overlapping intervals are not a test", "a tie is not equivalence",
                  "pooled results say nothing per condition"):  # fmt: skip
        assert words in caveats
    assert doc["confidence"] == 0.95 and "Fig. 2" in doc["source"]["description"]


def test_confidence_option_and_formats():
    doc = run_json("--paper", "--confidence", "0.9")
    assert doc["settings"][0]["wilson_low"] == proportion_confint(70, 80, 0.1, "wilson")[0]
    res = run("--paper", "--format", "csv")
    assert res.exit_code == 0 and res.stdout.splitlines()[1].startswith("full,Full,70,80,0.875")
    res = run("--paper", "--format", "markdown")
    assert res.exit_code == 0 and "| Full | 70/80 | 87.50 |" in res.stdout
    res = run("--paper")
    assert res.exit_code == 0 and "Jerk only" in res.stdout and "+3.125" in res.stdout


def test_counts_csv_any_names_and_conditions(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("setting,successes,trials\nzeta,3,10\nalpha,5,10\n")
    doc = run_json("--counts", str(p))
    assert [r["setting"] for r in doc["settings"]] == ["zeta", "alpha"]
    assert doc["factorial"] is None
    assert doc["pairwise"][0]["a"] == "zeta" and doc["pairwise"][0]["difference"] == -0.2
    q = tmp_path / "cond.csv"
    q.write_text(
        "setting,condition,successes,trials\n"
        + "".join(f"{s},{c},{k},20\n" for s, k in (("neither", 15), ("full", 18),
                  ("jerk_only", 17), ("curvature_only", 16)) for c in ("seen", "pose"))
    )  # fmt: skip
    doc = run_json("--counts", str(q))
    assert [r["setting"] for r in doc["settings"]][:2] == ["full", "jerk_only"]
    assert doc["settings"][0]["trials"] == 40 and len(doc["conditions"]) == 8
    assert doc["factorial"]["interaction"]["estimate"] == pytest.approx(0.0)


BAD = {
    "successes > trials": ("setting,successes,trials\nfull,81,80\n", "exceed"),
    "negative": ("setting,successes,trials\nfull,-1,80\n", "non-negative"),
    "non-integer": ("setting,successes,trials\nfull,7.5,80\n", "integer"),
    "zero trials": ("setting,successes,trials\nfull,0,0\n", "zero trials"),
    "missing column": ("setting,successes\nfull,70\n", "missing column"),
    "duplicate setting": ("setting,successes,trials\nfull,7,8\nfull,6,8\n", "duplicate"),
    "duplicate cell": (
        "setting,condition,successes,trials\nfull,seen,7,8\nfull,seen,6,8\n",
        "duplicate",
    ),
    "no rows": ("setting,successes,trials\n", "no rows"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_counts(tmp_path, case):
    text, words = BAD[case]
    p = tmp_path / "bad.csv"
    p.write_text(text)
    res = run("--counts", str(p), "--format", "json")
    assert res.exit_code != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mpreg: error:") and words in lines[0], lines
    assert res.stdout == ""


def test_empty_ledger_and_conflicting_inputs(tmp_path):
    Ledger.init(f"sqlite:///{tmp_path}/e.db").close()
    res = run("--ledger", f"sqlite:///{tmp_path}/e.db")
    assert res.exit_code != 0 and "no trials" in res.stderr
    res = run("--ledger", f"sqlite:///{tmp_path}/e.db", "--paper")
    assert res.exit_code != 0 and "one input" in res.stderr
    res = run("--ledger", f"sqlite:///{tmp_path}/missing.db")
    assert res.exit_code != 0 and len(res.stderr.strip().splitlines()) == 1
    res = run("--paper", "--confidence", "1.2")
    assert res.exit_code != 0 and "confidence" in res.stderr


def test_ledger_report_applies_and_lists_corrections(ledger_path, tmp_path):
    url = f"sqlite:///{ledger_path}"
    ledger = Ledger.open(url)
    trials = ledger.trials(setting="full")
    first, second = trials[0], next(t for t in trials[1:] if t["success"])
    before = {r["setting"]: r for r in ledger.summary()}["full"]
    ledger.correct(first["id"], "exclude", "camera dropped frames", "tester")
    ledger.correct(second["id"], "relabel", "plug not seated on review", "tester",
                   new_success=False)  # fmt: skip
    ledger.close()
    out = tmp_path / "out"
    doc = run_json("--ledger", url, "--out", str(out), "--figure-formats", "png,pdf,svg")
    full = doc["settings"][0]
    assert full["setting"] == "full" and full["trials"] == before["trials"] - 1
    expected_k = before["successes"] - int(first["success"]) - 1
    assert full["successes"] == expected_k and full["excluded"] == 1
    corr = doc["corrections"]
    assert corr["applied"] and corr["excluded"] == 1 and corr["relabelled_changed"] == 1
    assert [c["action"] for c in corr["listed"]] == ["exclude", "relabel"]
    assert corr["listed"][1]["reason"] == "plug not seated on review"
    # Same counts as the ledger's own summary (the trials_effective view).
    summary = {r["setting"]: r for r in Ledger.open(url).summary()}
    for r in doc["settings"]:
        assert (r["successes"], r["trials"]) == (
            summary[r["setting"]]["successes"],
            summary[r["setting"]]["trials"],
        )
    assert len(doc["conditions"]) == 20
    assert sum(r["trials"] for r in doc["conditions"]) == sum(r["trials"] for r in doc["settings"])
    m = doc["model"]
    assert m["fitted"] is True and "cluster" in m["se_type"] and m["n_clusters"] == 8
    assert [c["term"] for c in m["coefficients"]][:4] == [
        "intercept",
        "jerk",
        "curvature",
        "jerk:curvature",
    ]
    assert doc["motion"]["metrics"] == ["executed_jerk_rms", "duration_s"]
    assert len(doc["motion"]["per_setting"]) == 10
    names = {p.name for p in out.iterdir()}
    for stem in ("fig2_success", "fig_conditions", "fig_metrics"):
        for ext in ("png", "pdf", "svg"):
            assert (out / f"{stem}.{ext}").stat().st_size > 1000, stem
    assert {
        "report.md",
        "report.html",
        "report.json",
        "settings.csv",
        "pairwise.csv",
        "factorial.csv",
        "conditions.csv",
        "model.csv",
        "corrections.csv",
        "training_runs.csv",
    } <= names
    assert (out / "fig2_success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "fig2_success.pdf").read_bytes()[:5] == b"%PDF-"
    page = (out / "report.html").read_text()
    assert page.count("<svg") == 3 and "<img" not in page and "camera dropped frames" in page
    assert json.loads((out / "report.json").read_text()) == doc
    assert "Corrections" in (out / "report.md").read_text()


@pytest.mark.slow
def test_report_files_are_byte_identical_across_runs(ledger_path, tmp_path):
    """Two `mpreg report` processes over the same ledger write the same bytes (a reviewer's
    rerun can be compared with `cmp`): no dates, no per-process SVG id salt."""
    import subprocess
    import sys

    outs = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        subprocess.run(
            [sys.executable, "-m", "mpreg.cli", "report", "--ledger",
             f"sqlite:///{ledger_path}", "--out", str(out), "--format", "json"],
            check=True, capture_output=True,
        )  # fmt: skip
        outs.append(out)
    names = sorted(p.name for p in outs[0].iterdir())
    assert names == sorted(p.name for p in outs[1].iterdir()) and "fig2_success.svg" in names
    for name in names:
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


def test_a_p_value_that_rounds_to_zero_is_shown_as_a_bound(tmp_path):
    """A p-value is never zero: the tables say "<0.001", not "0.000" (the JSON keeps it)."""
    from mpreg.analysis.report import pval

    assert pval(None) == "" and pval(0.0123) == "0.012" and pval(0.0005) == "0.001"
    assert pval(0.00049) == "<0.001" and pval(0.0) == "<0.001"
    assert pval(0.00004, 4) == "<0.0001" and pval(0.00006, 4) == "0.0001"
    p = tmp_path / "c.csv"
    p.write_text("setting,successes,trials\nhigh,190,200\nlow,10,200\n")
    doc = run_json("--counts", str(p))
    assert 0 < doc["pairwise"][0]["p_value"] < 1e-6
    out = tmp_path / "out"
    res = runner.invoke(app, ["report", "--counts", str(p), "--out", str(out)])
    assert res.exit_code == 0, res.output
    lines = (out / "report.md").read_text().splitlines()
    row = next(x for x in lines if x.startswith("| high | low |"))
    assert row.endswith("| <0.001 | <0.001 |") and "0.000 |" not in row
