"""The quickstart: the paper's Fig. 2 from its counts, then a small preregistered study.

Every step calls the same Python API the CLI commands wrap, in the one-way order
protocol -> schedule -> run (policy x env) -> ledger -> analysis -> report. The returned
summary names every file written and the ledger head, so a test can check them.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpreg.data import data_path


@dataclass
class QuickstartConfig:
    """Sizes of the quickstart (the defaults are the README's main job)."""

    out: Path = Path("out")
    demos: int = 15
    iterations: int | None = None  # None: the protocol's preset (smoke)
    workers: int = 0  # 0: one per core
    protocol: Path = field(default_factory=lambda: data_path("protocols", "smoke.toml"))
    progress: bool = True


def _say(msg: str) -> None:
    sys.stderr.write(f"[quickstart] {msg}\n")
    sys.stderr.flush()


def _report(ds: Any, out: Path) -> dict[str, Any]:
    from mpreg.analysis import report as R

    doc = R.build(ds)
    R.write(doc, out)
    return doc


def run_quickstart(cfg: QuickstartConfig) -> dict[str, Any]:
    """Run every step; returns what was made (paths, numbers, head hash)."""
    import os

    from mpreg.analysis.conformance import check, summary
    from mpreg.analysis.counts import from_ledger, from_paper
    from mpreg.analysis.verdict import verdict
    from mpreg.ledger.csvio import import_csv
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger
    from mpreg.runner.executors import make_executor
    from mpreg.runner.plan import plan_schedule
    from mpreg.runner.progress import RichProgress
    from mpreg.runner.session import run_plan
    from mpreg.runner.sim_trial import run_sim_trial
    from mpreg.runner.study import train_protocol
    from mpreg.sim.demos import record_demos

    t0 = time.monotonic()
    out = Path(cfg.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"out": str(out), "steps": {}}

    _say("1/9 the paper's Fig. 2 and table from its published counts (data/paper/)")
    paper_dir = out / "paper"
    paper = _report(from_paper(), paper_dir)
    result["paper"] = {"dir": str(paper_dir), "settings": paper["settings"],
                       "factorial": paper["factorial"]}  # fmt: skip

    _say("2/9 a ledger of the synthetic sample trials: import, verify, summarise")
    sample_db = out / "sample.db"
    sample_db.unlink(missing_ok=True)
    with Ledger.init(f"sqlite:///{sample_db}") as lg:
        import_csv(lg, data_path("sample", "sample_trials.csv"))
        res = lg.verify()
        result["sample"] = {
            "ledger": str(sample_db),
            "verified": res.ok,
            "head": f"{res.count}:{res.head}",
            "summary": lg.summary(),
        }

    study = out / "study"
    if study.exists():
        shutil.rmtree(study)
    study.mkdir()
    url = f"sqlite:///{study / 'ledger.db'}"
    protocol = load_protocol(Path(cfg.protocol))

    _say(f"3/9 record {cfg.demos} scripted demonstrations in the sim cell")
    demos = record_demos(
        study / "demos",
        n=cfg.demos,
        seed=0,
        obs_mode=protocol.design.observation,
        progress=cfg.progress,
    )

    _say("4/9 lock the protocol (before any data)")
    with Ledger.init(url) as lg:
        locked = lock(lg, protocol)
    result["protocol"] = {"path": str(cfg.protocol), "sha256": locked.sha256}

    _say("5/9 train every setting x training seed with the protocol's weights")
    train_protocol(
        url,
        study / "demos",
        study / "checkpoints",
        iterations=cfg.iterations,
        progress=cfg.progress,
    )

    _say("6/9 build the randomised, blinded schedule")
    with Ledger.open(url) as lg:
        slots = store_schedule(lg, locked.id, locked.protocol)

    _say(f"7/9 run {len(slots)} scheduled trials in the sim cell")
    with Ledger.open(url) as lg:
        plan = plan_schedule(lg)
        workers = cfg.workers or os.cpu_count() or 1
        ex = make_executor("process", min(workers, len(plan.specs)))
        summary_run = run_plan(lg, plan, ex, run_sim_trial, RichProgress(cfg.progress))
    if summary_run.terminated:  # SIGTERM: the workers are ended; stop here, not report
        raise SystemExit(143)

    _say("8/9 check the ledger against the protocol; report")
    with Ledger.open(url) as lg:
        devs = check(lg)
    study_report = study / "report"
    ds = from_ledger(url)
    try:
        doc = _report(ds, study_report)
    finally:
        if ds.ledger is not None:
            ds.ledger.close()

    _say("9/9 the preregistered verdict")
    with Ledger.open(url) as lg:
        v = verdict(lg, allow_deviations=True)
        count, head = lg.head()
        verified = lg.verify(expect=f"{count}:{head}").ok
    result.update({
        "demos": {"dir": str(study / "demos"), "sha256": demos.sha256, "n": len(demos)},
        "ledger": {"url": url, "trials": count, "head": f"{count}:{head}",
                   "verified": verified, "logged_this_run": summary_run.logged},
        "check": {"deviations": [d.to_dict() for d in devs], **summary(devs)},
        "report": {"dir": str(study_report), "settings": doc["settings"]},
        "verdict": v,
        "seconds": round(time.monotonic() - t0, 1),
    })  # fmt: skip
    return result


def print_summary(result: dict[str, Any]) -> None:
    """Human-readable closing lines: where everything is, and the head to quote."""
    lines = [
        "",
        "mpreg quickstart finished in {:.0f} s".format(result["seconds"]),
        "  paper Fig. 2 + tables : {}/fig2_success.png (report.md, report.html)".format(
            result["paper"]["dir"]),
        "  sample ledger         : {} (verified: {})".format(
            result["sample"]["ledger"], result["sample"]["verified"]),
        "  demonstrations        : {} (sha256 {})".format(
            result["demos"]["dir"], result["demos"]["sha256"][:16]),
        "  protocol              : {} (sha256 {})".format(
            result["protocol"]["path"], result["protocol"]["sha256"][:16]),
        "  study ledger          : {}".format(result["ledger"]["url"]),
        "  study report          : {}/report.html".format(result["report"]["dir"]),
        "  check                 : {} violation(s), {} warning(s)".format(
            result["check"]["violations"], result["check"]["warnings"]),
        "  ledger head           : {}".format(result["ledger"]["head"]),
    ]  # fmt: skip
    sys.stderr.write("\n".join(lines) + "\n")
