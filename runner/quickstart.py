"""The quickstart: the paper's Fig. 2 from its counts, a small preregistered study, then one
competent policy.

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
    # step 10: one `neither` policy trained long enough to solve part of the task, measured
    # outside the ledger (the smoke study's policies train for seconds and do not)
    competence: bool = True
    competence_preset: str = "cpu"  # measured: 10/20 and 10/20 on `seen` (docs/policy.md)
    competence_iterations: int | None = None  # None: the preset's (cpu: 12 000)
    competence_trials: int = 20  # rollouts on `seen`
    competence_seed0: int = 950_000  # env seeds, used for nothing else


def _say(msg: str) -> None:
    sys.stderr.write(f"[quickstart] {msg}\n")
    sys.stderr.flush()


def _report(ds: Any, out: Path) -> dict[str, Any]:
    from mpreg.analysis import report as R

    doc = R.build(ds)
    R.write(doc, out)
    return doc


def _competence(cfg: QuickstartConfig, demos_dir: Path, out: Path) -> dict[str, Any]:
    """Train one `neither` policy with a CPU preset on the same demonstrations, then roll it
    out on `seen` under the shipped study protocol's criteria (no ledger: a demonstration of
    what a trained policy does, not a trial of any study)."""
    import os

    from mpreg.policy.config import DEFAULT_BC, LossWeights, preset
    from mpreg.policy.train import train
    from mpreg.runner.evaluate import evaluate_checkpoint

    overrides: dict[str, Any] = {}  # the preset's one torch thread: no oversubscription
    if cfg.competence_iterations is not None:
        overrides["iterations"] = cfg.competence_iterations
    tcfg = preset(cfg.competence_preset, **overrides)
    # the setting as the studies run it without the consistency term (it doubles the cost)
    weights = LossWeights(bc=DEFAULT_BC)
    if out.exists():  # recreated, like the study
        shutil.rmtree(out)
    res = train(tcfg, demos_dir, out / "checkpoint", "neither", 0, weights=weights,
                progress=cfg.progress)  # fmt: skip
    protocol = data_path("protocols", "sim-replication-v3.toml")
    workers = min(cfg.workers or os.cpu_count() or 1, cfg.competence_trials)
    (seen,) = evaluate_checkpoint(
        res.checkpoint, protocol, ["seen"], cfg.competence_trials, cfg.competence_seed0, workers
    )
    return {
        "preset": cfg.competence_preset,
        "setting": "neither",
        "weights": weights.to_dict(),
        "training_seed": 0,
        "iterations": tcfg.iterations,
        "train_seconds": round(res.seconds, 1),
        "checkpoint": str(res.checkpoint),
        "sha256": res.sha256,
        "criteria": str(protocol),
        "condition": "seen",
        "env_seed0": cfg.competence_seed0,
        "successes": seen.successes,
        "trials": seen.n,
        "rate": seen.successes / seen.n,
        "wilson_low": seen.wilson[0],
        "wilson_high": seen.wilson[1],
        "failure_phases": seen.phases,
    }


def _paper_and_sample(result: dict[str, Any], out: Path, N: int) -> None:  # noqa: N803
    """Steps 1 and 2: the paper's figure and table, and a verified ledger of sample trials."""
    from mpreg.analysis.counts import from_paper
    from mpreg.ledger.csvio import import_csv
    from mpreg.ledger.store import Ledger

    _say(f"1/{N} the paper's Fig. 2 and table from its published counts (data/paper/)")
    paper_dir = out / "paper"
    paper = _report(from_paper(), paper_dir)
    result["paper"] = {"dir": str(paper_dir), "settings": paper["settings"],
                       "factorial": paper["factorial"]}  # fmt: skip

    _say(f"2/{N} a ledger of the synthetic sample trials: import, verify, summarise")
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


def _run_schedule(url: str, cfg: QuickstartConfig) -> Any:
    """Step 7: every scheduled slot through the sim runner on a process pool."""
    import os

    from mpreg.ledger.store import Ledger
    from mpreg.runner.executors import make_executor
    from mpreg.runner.plan import plan_schedule
    from mpreg.runner.progress import RichProgress
    from mpreg.runner.session import run_plan
    from mpreg.runner.sim_trial import run_sim_trial

    with Ledger.open(url) as lg:
        plan = plan_schedule(lg)
        workers = cfg.workers or os.cpu_count() or 1
        ex = make_executor("process", min(workers, len(plan.specs)))
        return run_plan(lg, plan, ex, run_sim_trial, RichProgress(cfg.progress))


def run_quickstart(cfg: QuickstartConfig) -> dict[str, Any]:
    """Run every step; returns what was made (paths, numbers, head hash)."""
    from mpreg.analysis.conformance import check, summary
    from mpreg.analysis.counts import from_ledger
    from mpreg.analysis.verdict import verdict
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger
    from mpreg.runner.study import train_protocol
    from mpreg.sim.demos import record_demos

    t0 = time.monotonic()
    N = 10 if cfg.competence else 9
    out = Path(cfg.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"out": str(out), "steps": {}}

    _paper_and_sample(result, out, N)

    study = out / "study"
    if study.exists():
        shutil.rmtree(study)
    study.mkdir()
    url = f"sqlite:///{study / 'ledger.db'}"
    protocol = load_protocol(Path(cfg.protocol))

    _say(f"3/{N} record {cfg.demos} scripted demonstrations in the sim cell")
    demos = record_demos(
        study / "demos",
        n=cfg.demos,
        seed=0,
        obs_mode=protocol.design.observation,
        progress=cfg.progress,
    )

    _say(f"4/{N} lock the protocol (before any data)")
    with Ledger.init(url) as lg:
        locked = lock(lg, protocol)
    result["protocol"] = {"path": str(cfg.protocol), "sha256": locked.sha256}

    _say(f"5/{N} train every setting x training seed with the protocol's weights")
    train_protocol(
        url,
        study / "demos",
        study / "checkpoints",
        iterations=cfg.iterations,
        progress=cfg.progress,
        deviation=None if cfg.iterations is None else "quickstart: a shortened training",
    )

    _say(f"6/{N} build the randomised, blinded schedule")
    with Ledger.open(url) as lg:
        slots = store_schedule(lg, locked.id, locked.protocol)

    _say(f"7/{N} run {len(slots)} scheduled trials in the sim cell")
    summary_run = _run_schedule(url, cfg)
    if summary_run.terminated:  # SIGTERM: the workers are ended; stop here, not report
        raise SystemExit(143)

    _say(f"8/{N} check the ledger against the protocol; report")
    with Ledger.open(url) as lg:
        devs = check(lg)
    study_report = study / "report"
    with from_ledger(url) as ds:
        doc = _report(ds, study_report)

    _say(f"9/{N} the preregistered verdict")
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
    })  # fmt: skip
    if cfg.competence:
        it = cfg.competence_iterations or "the preset's"
        _say(f"10/{N} one `neither` policy, {cfg.competence_preset} preset ({it} iterations), "
             f"{cfg.competence_trials} rollouts on `seen` (outside the ledger)")  # fmt: skip
        result["competence"] = _competence(cfg, study / "demos", out / "competence")
    result["seconds"] = round(time.monotonic() - t0, 1)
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
    c = result.get("competence")
    if c:
        lines.append(
            "  a trained policy      : {setting}, {preset} preset, {iterations} iterations: "
            "{successes}/{trials} on {condition} (Wilson 95 % {lo:.0f}-{hi:.0f} %)".format(
                lo=100 * c["wilson_low"], hi=100 * c["wilson_high"], **c
            )
        )
    sys.stderr.write("\n".join(lines) + "\n")
