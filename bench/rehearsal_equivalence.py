"""Equivalence of the sim runner and the real-robot path against the AUBO simulator.

For the same policy and env seeds, each trial runs (a) in the sim runner's loop
(``InsertionEnv.step``) and (b) through ``RealTrialRunner`` against ``runner.sim_aubo`` (the
connection check, measured calibration, plug tracker, servo stream, gripper I/O, seat and abort
detection, the scripted operator's prompts). Prints, as JSON:

- outcome agreement trial by trial, success counts and the Newcombe 95 % interval of the
  success difference (``mpreg.analysis.intervals.newcombe_difference``);
- executed-motion metrics of both paths: quartiles, whether the interquartile ranges overlap,
  a two-sample Kolmogorov-Smirnov p-value;
- every trial whose outcome differs, with the runner's own view of it (seat detected, runner
  abort, controller error);
- the same with a calibration measurement error (``--error-mm``; a documented cause);
- servo-loop timing with the stream paced to wall-clock (``--paced-trials``): period
  percentiles, missed deadlines, queue-full replies.

The policy is the sim's scripted demonstrator acting from the observation (deterministic), or a
checkpoint (``--checkpoint``). Run: ``OMP_NUM_THREADS=1 nice -n 10 python
bench/rehearsal_equivalence.py --trials 120``; figures are quoted in docs/real-robot.md.
Nothing here is evidence of how a real AUBO controller behaves.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from typing import Any


def _specs(n: int, conditions: list[str], seed0: int, obs_mode: str) -> list[Any]:
    from mpreg.runner.plan import TrialSpec

    return [
        TrialSpec(index=i, setting="scripted", condition=conditions[i % len(conditions)],
                  seed=seed0 + i, checkpoint_path="-", checkpoint_sha256="0" * 64,
                  checkpoint_id=1,
                  env={"obs_mode": obs_mode, "condition": conditions[i % len(conditions)]})
        for i in range(n)
    ]  # fmt: skip


def _policy_factory(checkpoint: str | None):
    from mpreg.runner.rehearsal import ScriptedStatePolicy

    if checkpoint is None:
        return ScriptedStatePolicy.for_spec
    from mpreg.policy.checkpoint import load_policy

    policy = load_policy(checkpoint)
    return lambda _spec: policy


def _why(record: dict[str, Any]) -> dict[str, Any]:
    real = (record.get("run_params") or {}).get("realised", {}).get("real", {})
    return {k: real.get(k) for k in ("seated_detected", "runner_abort", "error", "ticks")}


def _pass(specs, policy_for, error_mm: float, paced: bool = False) -> tuple[Any, Any]:
    from mpreg.runner.rehearsal import make_rehearsal_fn, run_pair
    from mpreg.runner.sim_aubo import SimAuboCell

    cell = SimAuboCell(paced=paced)
    fn = make_rehearsal_fn(cell, calibration_error_m=error_mm / 1000.0,
                           calibration_error_rad=math.radians(error_mm / 2.0),
                           out=io.StringIO(), policy_loader=lambda s: None)  # fmt: skip
    try:
        cmp = run_pair(specs, fn, policy_for)
    finally:
        fn.close()
    return cmp, cell


def _report(cmp) -> dict[str, Any]:
    s = cmp.summary()
    for i, d in zip(cmp.differing(), s["differences"], strict=True):
        d["rehearsal_runner"] = _why(cmp.pairs[i][1])
    dur = [abs(a["duration_s"] - b["duration_s"]) for a, b in cmp.pairs]
    s["duration_gap_s"] = {"median": sorted(dur)[len(dur) // 2], "max": max(dur)} if dur else {}
    return s


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=120)
    ap.add_argument("--conditions", default="seen,pose,geometry")
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--checkpoint", default=None, help="a policy checkpoint (default: scripted)")
    ap.add_argument("--obs-mode", default="state", choices=("state", "image"))
    ap.add_argument("--error-mm", type=float, default=1.0, help="calibration error pass (mm)")
    ap.add_argument("--error-trials", type=int, default=60)
    ap.add_argument("--paced-trials", type=int, default=5)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    policy_for = _policy_factory(args.checkpoint)
    specs = _specs(args.trials, conds, args.seed0, args.obs_mode)
    result: dict[str, Any] = {
        "policy": args.checkpoint or "scripted demonstrator from the state (deterministic)",
        "conditions": conds,
        "seeds": [args.seed0, args.seed0 + args.trials - 1],
        "simulator": "mpreg.runner.sim_aubo; not evidence of the real controller",
    }
    t0 = time.monotonic()
    cmp, _cell = _pass(specs, policy_for, 0.0)
    result["exact_calibration"] = _report(cmp)
    result["exact_calibration"]["wall_s"] = round(time.monotonic() - t0, 1)
    if args.error_trials and args.error_mm > 0:
        t0 = time.monotonic()
        cmp, _cell = _pass(specs[: args.error_trials], policy_for, args.error_mm)
        result[f"calibration_error_{args.error_mm:g}mm"] = _report(cmp)
        result[f"calibration_error_{args.error_mm:g}mm"]["wall_s"] = round(time.monotonic() - t0, 1)
    if args.paced_trials:
        t0 = time.monotonic()
        cmp, cell = _pass(specs[: args.paced_trials], policy_for, 0.0, paced=True)
        sessions = cell.sessions
        result["paced"] = {
            "trials": len(sessions),
            "outcome_agreement": _report(cmp)["outcome_agreement"],
            "targets": sum(s["targets"] for s in sessions),
            "missed_deadlines": sum(s["missed_deadlines"] for s in sessions),
            "queue_full_replies": sum(s["queue_full_replies"] for s in sessions),
            "period_ms_p50": [s["period_ms"]["p50"] for s in sessions],
            "period_ms_p95": [s["period_ms"]["p95"] for s in sessions],
            "period_ms_p99": [s["period_ms"]["p99"] for s in sessions],
            "period_ms_max": [s["period_ms"]["max"] for s in sessions],
            "max_lateness_ms": [s["max_lateness_ms"] for s in sessions],
            "wall_s": round(time.monotonic() - t0, 1),
        }
    text = json.dumps(result, indent=2, default=str)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
