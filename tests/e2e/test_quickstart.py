"""The README's main job at a smaller size: every step's output agrees with the ledger."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger
from mpreg.policy.checkpoint import checkpoint_sha256, read_checkpoint
from mpreg.runner.evaluate import evaluate_checkpoint

runner = CliRunner()


@pytest.mark.slow
def test_quickstart_end_to_end(tmp_path):
    out = tmp_path / "qs"
    res = runner.invoke(
        app,
        [
            "quickstart",
            "--out",
            str(out),
            "--demos",
            "2",
            "--iterations",
            "5",
            "--workers",
            "2",
            "--competence-iterations",
            "5",
            "--competence-trials",
            "2",
            "-q",
            "-f",
            "json",
        ],
    )
    assert res.exit_code == 0, res.output
    result = json.loads(res.stdout)

    # 1. the paper's Fig. 2 and table from its counts
    paper = Path(result["paper"]["dir"])
    for name in (
        "fig2_success.png",
        "fig2_success.pdf",
        "fig2_success.svg",
        "report.json",
        "report.md",
        "report.html",
        "settings.csv",
    ):
        assert (paper / name).stat().st_size > 0, name
    rates = [round(100 * s["rate"], 2) for s in result["paper"]["settings"]]
    assert rates == [87.5, 87.5, 86.25, 82.5, 83.75]

    # 2. the study: demos, protocol, ledger, check, report, verdict agree with the ledger
    assert result["sample"]["verified"]
    demos = Path(result["demos"]["dir"])
    assert result["demos"]["n"] == 2 and (demos / "meta.json").exists()
    url = result["ledger"]["url"]
    with Ledger.open(url) as lg:
        count, head = lg.head()
        assert result["ledger"]["head"] == f"{count}:{head}"
        assert lg.verify(expect=result["ledger"]["head"]).ok
        proto = lg.latest_protocol()
        assert proto["sha256"] == result["protocol"]["sha256"]
        slots = lg.slots(proto["id"])
        assert count == len(slots) == 20 and not lg.pending_slots(proto["id"])
        summary = {r["setting"]: r for r in lg.summary()}
        demos_hashes = {c["demos_sha256"] for c in lg.checkpoints()}
    assert demos_hashes == {result["demos"]["sha256"]}
    assert result["check"]["violations"] == 0
    report_dir = Path(result["report"]["dir"])
    doc = json.loads((report_dir / "report.json").read_text())
    for row in doc["settings"]:
        assert (row["successes"], row["trials"]) == (
            summary[row["setting"]]["successes"],
            summary[row["setting"]]["trials"],
        )
    assert (report_dir / "report.html").stat().st_size > 0
    primary = result["verdict"]["hypotheses"][0]
    s = {r["setting"]: r for r in doc["settings"]}
    expected = s["jerk_only"]["rate"] - s["neither"]["rate"]
    assert abs(primary["estimate"] - expected) < 1e-12

    # 3. step 10: one `neither` policy of the cpu preset, rolled out on `seen` outside the ledger
    c = result["competence"]
    assert (c["preset"], c["setting"], c["iterations"], c["trials"]) == ("cpu", "neither", 5, 2)
    assert checkpoint_sha256(c["checkpoint"]) == c["sha256"]
    meta = read_checkpoint(c["checkpoint"])["meta"]
    assert meta["demos_sha256"] == result["demos"]["sha256"]
    assert meta["weights"]["eqv"] == 0 and meta["setting"] == "neither"
    (again,) = evaluate_checkpoint(
        c["checkpoint"], c["criteria"], ["seen"], 2, c["env_seed0"], workers=1
    )
    assert again.successes == c["successes"] and again.phases == c["failure_phases"]
    assert count == len(slots)  # step 10 logged nothing in the study's ledger
    with Ledger.open(url) as lg:
        assert lg.head() == (count, head)
