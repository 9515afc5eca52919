"""Rehearsing the real-robot path against the AUBO simulator stand-in (``runner.sim_aubo``).

What is rehearsed is the real path itself (:class:`mpreg.runner.real.RealTrialRunner`: the
connection check, calibration, plug tracker, action decoding into ``servoCartesian`` targets,
the servo loop, gripper I/O, phase and seat detection, abort rules, the operator's prompts and
blinding); only the controller is simulated. Trials are logged with ``runner = "rehearsal"``.

- :func:`measure_calibration`: the calibration JSON measured from the sim cell, with a
  configurable measurement error (the operator's touch-off is never exact).
- :class:`RehearsalOperator`: a scripted operator answering the real prompts from what it sees
  in the cell (:meth:`SimAuboCell.truth`); ``interactive`` runs ask a person instead.
- :class:`ScriptedStatePolicy`: the sim's scripted demonstrator acting from the observation
  alone (so it runs on both paths), a deterministic policy for equivalence checks.
- :func:`make_rehearsal_fn`, :func:`sim_twin`, :func:`compare`: the real path against the
  simulator, the sim runner on the same spec, and the comparison of the two.
- :func:`rehearse`: the protocol's first block in a scratch ledger, with a pass/fail summary
  (``mpreg rehearse``; docs/real-robot.md).

Nothing here is evidence of how the real controller behaves.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.runner.operator import InputFn, OperatorConsole
from mpreg.runner.plan import TrialSpec
from mpreg.runner.sim_aubo import (
    PROTECTIVE_STOP,
    SIM_HOST,
    SimAuboCell,
    SimAuboRpcClient,
    SimCamera,
)
from mpreg.sim.observation import state_names
from mpreg.sim.outcome import ABORT_REASONS

REHEARSAL = "rehearsal"


# ---------------------------------------------------------------------- calibration
def measure_calibration(
    cell: SimAuboCell,
    error_m: float = 0.0,
    error_rad: float = 0.0,
    seed: int = 0,
    condition: str = "seen",
) -> dict[str, Any]:
    """The calibration JSON (docs/real-robot.md) measured from the cell at the nominal mark.

    Socket positions and yaws are read from the model; each measured coordinate gets an
    independent normal error of ``error_m`` (m; x, y, z) and each yaw one of ``error_rad``
    (seeded by ``seed``). The gripper's open and closed-on-the-plug openings are measured on
    the sim fingers."""
    import mujoco

    from mpreg.sim.conditions import NOMINAL_STRIP_X, NOMINAL_STRIP_Y
    from mpreg.sim.model import FINGER_MAX_OPEN

    cell.place({"condition": condition}, 0)
    env = cell.env
    m = env.model
    strip = np.array([NOMINAL_STRIP_X, NOMINAL_STRIP_Y, 0.0])
    rng = np.random.default_rng([int(seed), 41])

    def noisy(p: np.ndarray) -> list[float]:
        return [float(v) for v in p + rng.normal(0.0, float(error_m), 3)]

    socks = {}
    for name, site in (("source", env._src_site), ("target", env._tgt_site)):
        if int(m.site_bodyid[site]) != int(env._strip):
            raise MpregError(f"the {name} socket site is not on the strip body")
        socks[name] = {"pos": noisy(strip + m.site_pos[site]),
                       "yaw": float(rng.normal(0.0, float(error_rad)))}  # fmt: skip
    g = env.geometry
    closed = _closed_opening(cell, condition)
    cell.place({"condition": condition}, 0)
    return {
        "source_socket": socks["source"],
        "target_socket": socks["target"],
        "strip": {"pos": noisy(strip)},
        "seat_lateral_m": float(g.bore_half + 0.001),
        "grasp_radius_m": 0.05,
        "gripper": {
            "output": cell.gripper_output,
            "close_value": cell.close_value,
            "open_m": float(2 * FINGER_MAX_OPEN),
            "closed_m": closed,
        },  # fmt: skip
        "camera": {"device": "sim wrist_cam"},
        "tare_wrench": True,
        "measured_from": "simulator (mpreg.runner.sim_aubo), not a robot cell",
        "measurement_error": {
            "position_m": float(error_m),
            "yaw_rad": float(error_rad),
            "seed": int(seed),
        },  # fmt: skip
        "mujoco": mujoco.__version__,
    }


def _closed_opening(cell: SimAuboCell, condition: str) -> float:
    """Finger opening with the plug held (the scripted demonstrator's first grasp, seed 0)."""
    from mpreg.sim.scripted import ScriptedDemonstrator

    env = cell.env
    obs, info = env.reset(0)
    demo = ScriptedDemonstrator(0, policy_hz=env.config.policy_hz)
    demo.reset(obs, info)
    for _ in range(400):
        obs, _r, term, trunc, info = env.step(demo.act(obs, info))
        if info["grasped"] or term or trunc:
            break
    if not info["grasped"]:
        raise MpregError(f"could not measure the gripper on the plug ({condition} cell)")
    for _ in range(5):  # let the fingers settle on the plug
        obs, _r, term, trunc, info = env.step(demo.act(obs, info))
    return round(float(obs["state"][15]), 5)


def write_calibration(calib: dict[str, Any], path: str | Path) -> str:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(calib, indent=2) + "\n")
    return str(p)


# ---------------------------------------------------------------------- the scripted operator
class RehearsalOperator(OperatorConsole):
    """A scripted operator: answers the real prompts with what it sees in the sim cell.

    The outcome is the sim's judgement of the trial (seated for the dwell time, the first
    abort event, the phase reached), as a careful operator would enter it. Every prompt and
    answer is kept in ``transcript``.
    """

    def __init__(self, cell: SimAuboCell, out: TextIO | None = None, blinded: bool = True):
        super().__init__(input_fn=self._answer, out=out, blinded=blinded)
        self.cell = cell
        self.transcript: list[tuple[str, str]] = []
        self._prompt = ""

    def ask(self, prompt: str) -> str:
        self._prompt = prompt
        answer = super().ask(prompt)
        self.transcript.append((prompt, answer))
        return answer

    def _answer(self, _shown: str = "") -> str:
        answer = self._decide(self._prompt, self.cell.truth())
        self.say(f"{answer}   [scripted operator]")  # shown where a person's typing would be
        return answer

    @staticmethod
    def _decide(prompt: str, truth: dict[str, Any]) -> str:
        if prompt.startswith("Outcome"):
            if truth["success"]:
                return "s"
            return "a" if truth["abort_reason"] else "f"
        if prompt.startswith("Abort reason"):
            reason = truth["abort_reason"] or "unknown"
            if reason in ABORT_REASONS:
                return str(ABORT_REASONS.index(reason) + 1)
            return reason
        if prompt.startswith("Phase reached"):
            return truth["phase"] if truth["phase"] != "done" else "insert"
        return ""  # reset confirmed, trial ended, no note


def cell_placer(cell: SimAuboCell) -> Callable[[TrialSpec, dict[str, Any]], None]:
    """The operator's reset on the simulator: place the cell for the trial and check that it
    matches the setup shown to the operator (strip offsets from the nominal mark)."""
    from mpreg.sim.conditions import NOMINAL_STRIP_X, NOMINAL_STRIP_Y

    def place(spec: TrialSpec, drawn: dict[str, Any]) -> None:
        strip = cell.place(spec.env, spec.seed)
        shown = (NOMINAL_STRIP_X + drawn["strip_dx_m"], NOMINAL_STRIP_Y + drawn["strip_dy_m"],
                 drawn["strip_yaw"])  # fmt: skip
        placed = (strip["x"], strip["y"], strip["yaw"])
        if max(abs(a - b) for a, b in zip(shown, placed, strict=True)) > 1e-9:
            raise MpregError(
                f"the setup shown to the operator ({shown}) differs from the cell the trial "
                f"seed draws ({placed})"
            )

    return place


def make_rehearsal_fn(
    cell: SimAuboCell | None = None,
    calibration: str | Path | None = None,
    calibration_path: str | Path | None = None,
    calibration_error_m: float = 0.0,
    calibration_error_rad: float = 0.0,
    calibration_seed: int = 0,
    interactive: bool = False,
    input_fn: InputFn = input,
    out: TextIO | None = None,
    blinded: bool = True,
    **kwargs: Any,
) -> Any:
    """The real-robot trial function against the simulator (``runner="rehearsal"``).

    Without ``calibration`` one is measured from the cell (with the given error) and written
    to ``calibration_path`` (default: in a temporary folder). ``interactive`` asks a person at
    the terminal; otherwise :class:`RehearsalOperator` answers. Unpaced cells run the loop on
    simulated time (no sleeping); paced ones on the wall clock. Further keyword arguments go
    to :class:`mpreg.runner.real.RealTrialRunner` (policy_loader, operator, config, ...).
    """
    import tempfile

    from mpreg.runner.real import RealTrialRunner

    cell = cell or SimAuboCell()
    if calibration is None:
        path = calibration_path or (
            Path(tempfile.mkdtemp(prefix="mpreg-rehearsal-")) / "sim-cell-calibration.json"
        )
        calib = measure_calibration(cell, calibration_error_m, calibration_error_rad,
                                    calibration_seed)  # fmt: skip
        calibration = write_calibration(calib, path)
    console = (
        OperatorConsole(input_fn, out, blinded)
        if interactive
        else RehearsalOperator(cell, out=out, blinded=blinded)
    )
    if not cell.paced:
        kwargs.setdefault("sleep", lambda _s: None)
        kwargs.setdefault("clock", cell.sim_time)
    fn = RealTrialRunner(
        SIM_HOST,
        manual=False,
        blinded=blinded,
        client_factory=lambda: SimAuboRpcClient(cell),
        calibration=calibration,
        camera_factory=lambda _c, size: SimCamera(cell, size),
        console=console,
        on_reset=cell_placer(cell),
        runner=REHEARSAL,
        operator=kwargs.pop("operator", None) or ("person" if interactive else "scripted"),
        **kwargs,
    )
    fn.cell = cell  # type: ignore[attr-defined]
    return fn


# ---------------------------------------------------------------------- a deterministic policy
_STATE_INDEX = {n: i for i, n in enumerate(state_names(privileged=True))}


class ScriptedStatePolicy:
    """The sim's scripted demonstrator, acting from the privileged state vector only.

    ``reset(seed)`` / ``act(obs)`` as a :class:`PolicyRunner`. The poses it needs (sockets,
    plug) are read from the state, so on the real path they are the calibration's and the plug
    tracker's estimates; "grasped" is judged from the gripper opening (closed on something
    about the plug's width, plug within 1.5 cm of the TCP). ``geometry`` is the cell's
    (``CellGeometry`` fields; the demonstrator uses the plug height and pin length).
    """

    def __init__(self, geometry: dict[str, float], policy_hz: int = 10) -> None:
        self.geometry = dict(geometry)
        self.policy_hz = int(policy_hz)
        self.demo: Any = None
        self.seed = 0

    @classmethod
    def for_spec(cls, spec: TrialSpec) -> ScriptedStatePolicy:
        from dataclasses import asdict

        from mpreg.sim.conditions import make_condition

        cond = make_condition(spec.condition, spec.env.get("condition_overrides") or {})
        return cls(asdict(cond.geometry()), int(spec.env.get("policy_hz", 10)))

    def reset(self, seed: int | None = None) -> None:
        from mpreg.sim.scripted import ScriptedDemonstrator

        self.seed = int(seed or 0)
        self.demo = ScriptedDemonstrator(self.seed, policy_hz=self.policy_hz)
        self._started = False

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        from mpreg.sim import spaces

        s = np.asarray(state, dtype=float)
        at = _STATE_INDEX
        g = self.geometry
        plug = s[at["plug_x"] : at["plug_x"] + 3]
        plug_rot = spaces.matrix_from_rot6d(s[at["plug_r11"] : at["plug_r11"] + 6])
        tip = plug + plug_rot @ np.array([0.0, 0.0, -g["pin_length"]])
        grip = plug + plug_rot @ np.array([0.0, 0.0, g["plug_height"] / 2])
        opening = float(s[at["gripper_opening"]])
        grasped = (
            2 * g["plug_half_y"] - 0.006 < opening < 2 * g["plug_half_y"] + 0.002
            and float(np.linalg.norm(s[:3] - grip)) < 0.015
        )
        src, tgt = at["source_x"], at["target_x"]
        privileged = {
            "source_pos": s[src : src + 3].copy(),
            "source_yaw": math.atan2(s[at["source_sin_yaw"]], s[at["source_cos_yaw"]]),
            "target_pos": s[tgt : tgt + 3].copy(),
            "target_yaw": math.atan2(s[at["target_sin_yaw"]], s[at["target_cos_yaw"]]),
            "plug_pos": plug.copy(),
            "plug_tip": tip,
            "geometry": g,
        }
        return {"privileged": privileged, "grasped": bool(grasped)}

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        state = obs["state"]
        if len(state) < len(_STATE_INDEX):
            raise MpregError("the scripted policy needs the privileged state (obs_mode state)")
        info = self._info(state)
        if not self._started:
            self.demo.reset(obs, info)
            self._started = True
        return self.demo.act(obs, info)


# ---------------------------------------------------------------------- the sim twin


def sim_twin(spec: TrialSpec, policy: Any) -> dict[str, Any]:
    """The sim runner's trial for ``spec`` with this policy (``run_sim_trial`` without the
    checkpoint), as a ledger record (``runner="sim"``)."""
    from mpreg.runner.sim_trial import _env_for, outcome_record, rollout

    outcome = rollout(policy, _env_for(spec.env), spec.seed)
    return outcome_record(spec, outcome, "", "", runner="sim")


def outcome_of(record: dict[str, Any]) -> tuple[bool, bool, str | None, str]:
    """(success, abort, abort reason, phase reached) of a trial record."""
    return (bool(record["success"]), bool(record["abort"]), record.get("abort_reason"),
            str(record.get("phase_reached")))  # fmt: skip


# ---------------------------------------------------------------------- comparison
@dataclass
class Comparison:
    """The sim runner against the real path on the simulator, trial by trial."""

    pairs: list[tuple[dict[str, Any], dict[str, Any]]] = field(default_factory=list)

    def add(self, sim: dict[str, Any], rehearsal: dict[str, Any]) -> None:
        self.pairs.append((sim, rehearsal))

    def differing(self) -> list[int]:
        """Indices of the pairs whose outcomes differ."""
        return [i for i, (a, b) in enumerate(self.pairs) if outcome_of(a) != outcome_of(b)]

    def summary(self) -> dict[str, Any]:
        from mpreg.analysis.intervals import newcombe_difference
        from mpreg.ledger.vocabulary import METRICS

        n = len(self.pairs)
        ks = sum(bool(a["success"]) for a, _ in self.pairs)
        kr = sum(bool(b["success"]) for _, b in self.pairs)
        out: dict[str, Any] = {"trials": n, "sim_successes": ks, "rehearsal_successes": kr,
                               "outcome_agreement": n - len(self.differing())}  # fmt: skip
        if n:
            diff, lo, hi = newcombe_difference(kr, n, ks, n)
            out["success_difference"] = {"rehearsal_minus_sim": diff, "newcombe_95": [lo, hi],
                                         "covers_0": bool(lo <= 0.0 <= hi)}  # fmt: skip
        metrics: dict[str, Any] = {}
        for m in METRICS:
            a = np.array([p[0][m] for p in self.pairs if p[0][m] is not None], dtype=float)
            b = np.array([p[1][m] for p in self.pairs if p[1][m] is not None], dtype=float)
            if len(a) < 2 or len(b) < 2:
                metrics[m] = {"n_sim": len(a), "n_rehearsal": len(b)}
                continue
            qa, qb = np.percentile(a, [25, 50, 75]), np.percentile(b, [25, 50, 75])
            metrics[m] = {
                "n_sim": len(a), "n_rehearsal": len(b),
                "sim_quartiles": [float(v) for v in qa],
                "rehearsal_quartiles": [float(v) for v in qb],
                "iqr_overlap": bool(qa[0] <= qb[2] and qb[0] <= qa[2]),
                "ks_p": _ks_p(a, b),
            }  # fmt: skip
        out["metrics"] = metrics
        out["differences"] = [
            {"seed": self.pairs[i][0]["seed"], "condition": self.pairs[i][0]["condition"],
             "sim": list(outcome_of(self.pairs[i][0])),
             "rehearsal": list(outcome_of(self.pairs[i][1]))}
            for i in self.differing()
        ]  # fmt: skip
        return out


def _ks_p(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import ks_2samp

    return float(ks_2samp(a, b).pvalue)


def run_pair(
    specs: Sequence[TrialSpec],
    fn: Any,
    policy_for: Callable[[TrialSpec], Any],
) -> Comparison:
    """Each spec through the sim runner and through ``fn`` (the real path on the simulator),
    with a fresh policy from ``policy_for`` each time; the comparison (nothing is logged)."""
    cmp = Comparison()
    for spec in specs:
        sim = sim_twin(spec, policy_for(spec))
        fn.policy_loader = lambda _s, spec=spec: policy_for(spec)
        cmp.add(sim, fn(spec))
    return cmp


# ---------------------------------------------------------------------- the rehearsal command
@dataclass
class RehearsalResult:
    """What :func:`rehearse` did and found."""

    ledger_url: str
    block: int
    trials: list[dict[str, Any]]
    timing: list[dict[str, Any]]
    summary: dict[str, Any]
    passed: bool
    run: Any = None  # the session's RunSummary (``terminated``/``stopped_early`` by a signal)


def scratch_ledger(source_url: str, scratch_url: str) -> tuple[int, Any]:
    """A new ledger with the source's protocol in force locked again, its checkpoints and
    its schedule (rehearsal trials never go into a study ledger). Returns (protocol id, the
    parsed protocol)."""
    from mpreg.ledger.protocol import lock, locked_protocol
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    with Ledger.open(source_url) as src:
        locked = locked_protocol(src)
        cks = [c for c in src.checkpoints() if not c["external"]]
    with Ledger.init(scratch_url, rehearsal=True) as lg:
        if lg.protocols() or lg.count():
            raise MpregError(f"the rehearsal ledger {scratch_url} is not empty")
        new = lock(lg, locked.protocol)
        for c in cks:
            lg.register_checkpoint(
                c["sha256"], c["setting"], training_seed=c["training_seed"],
                demos_sha256=c["demos_sha256"], weights=c["weights"], config=c["config"],
                iterations=c["iterations"], path=c["path"],
                software_version=c["software_version"],
            )  # fmt: skip
        store_schedule(lg, new.id, new.protocol)
    return new.id, new.protocol


def rehearse(
    source_url: str,
    scratch_url: str,
    block: int | None = None,
    paced: bool = False,
    calibration: str | None = None,
    calibration_error_m: float = 0.001,
    calibration_error_rad: float = 0.01,
    interactive: bool = False,
    limit: int | None = None,
    out: TextIO | None = None,
    calibration_path: str | Path | None = None,
    max_missed_fraction: float = 0.01,
    compare_sim: bool = True,
) -> RehearsalResult:
    """Run the protocol's ``block`` (default: its first) through the real path against the
    simulator, in a scratch
    ledger, and judge it: every slot logged, no controller or runner error, the connection
    check passed, (paced) at most ``max_missed_fraction`` of the servo targets late; the sim
    runner's outcomes on the same slots are reported next to the rehearsal's.

    A SIGTERM or Ctrl-C during the run stops it as it stops the study runner (``run_plan``:
    no further slot; SIGTERM abandons the trial in flight, Ctrl-C logs it first): the sim
    runner's comparison is then skipped, the summary has ``terminated``/``stopped_early``,
    and ``RehearsalResult.run`` says how it stopped (`session.stop_notice`)."""
    from mpreg.ledger.store import Ledger
    from mpreg.runner.executors import SerialExecutor
    from mpreg.runner.plan import Plan, plan_schedule
    from mpreg.runner.session import run_plan

    pid, _protocol = scratch_ledger(source_url, scratch_url)
    cell = SimAuboCell(paced=paced)
    with Ledger.open(scratch_url) as lg:
        every = lg.slots(pid)
        if block is None:
            block = min(int(s["block"]) for s in every)
        slots = [s for s in every if int(s["block"]) == int(block)]
        if not slots:
            raise MpregError(f"the protocol's schedule has no block {block}")
        n = len(slots) if limit is None else min(limit, len(slots))
        first = min(int(s["position"]) for s in slots)
        before = sum(1 for s in every if int(s["position"]) < first)
        plan = plan_schedule(lg, limit=before + n)
        specs = [s for s in plan.specs if s.slot_id in {int(x["id"]) for x in slots}][:n]
        plan = Plan(specs, protocol_id=plan.protocol_id, blinded=plan.blinded,
                    total_slots=plan.total_slots)  # fmt: skip
        fn = make_rehearsal_fn(
            cell, calibration=calibration, calibration_path=calibration_path,
            calibration_error_m=calibration_error_m, calibration_error_rad=calibration_error_rad,
            interactive=interactive, out=out, blinded=plan.blinded,
        )  # fmt: skip
        try:
            fn.preflight(plan.specs)  # (earlier blocks' slots stay pending in the scratch ledger)
            t0 = time.monotonic()
            run = run_plan(lg, plan, SerialExecutor(), fn, runner=REHEARSAL)
            wall = time.monotonic() - t0
        finally:
            fn.close()
        trials = lg.trials()
    sim_records = []
    if compare_sim and not run.stopped_early:  # a stop runs nothing further
        from mpreg.runner.sim_trial import run_sim_trial

        sim_records = [run_sim_trial(s) for s in plan.specs]
    codes = {int(s["id"]): str(s["blind_code"]) for s in slots}
    summary = summarise(trials, cell, plan.blinded, wall, len(plan.specs), max_missed_fraction,
                        sim_records, codes)  # fmt: skip
    summary.update(stopped_early=run.stopped_early, terminated=run.terminated)
    return RehearsalResult(scratch_url, block, trials, cell.sessions, summary, summary["passed"],
                           run)  # fmt: skip


def summarise(
    trials: list[dict[str, Any]],
    cell: SimAuboCell,
    blinded: bool,
    wall_s: float,
    planned: int,
    max_missed_fraction: float,
    sim_records: list[dict[str, Any]] | None = None,
    codes: dict[int, str] | None = None,
) -> dict[str, Any]:
    """The rehearsal's pass/fail summary: rates (per blinding code when blinded), timing,
    aborts by reason, controller errors, and the sim runner's outcomes on the same slots."""
    rates: dict[str, list[int]] = {}
    aborts: Counter = Counter()
    errors: list[str] = []
    runner_aborts: Counter = Counter()
    for t in trials:
        params = json.loads(t["run_params"]) if isinstance(t["run_params"], str) else {}
        realised = (params or {}).get("realised") or {}
        real = realised.get("real") or {}
        key = (codes or {}).get(t["slot_id"], "blinded") if blinded else str(t["setting"])
        r = rates.setdefault(key, [0, 0])
        r[0] += int(bool(t["success"]))
        r[1] += 1
        if t["aborted"]:
            aborts[t["abort_reason"]] += 1
        if real.get("error"):
            errors.append(str(real["error"]))
        if real.get("runner_abort"):
            runner_aborts[real["runner_abort"]] += 1
    stop_code = f"code {PROTECTIVE_STOP}"  # the simulator's protective stop, not an error
    targets = sum(s["targets"] for s in cell.sessions)
    missed = sum(s["missed_deadlines"] for s in cell.sessions)
    periods = [s["period_ms"] for s in cell.sessions if s["period_ms"]["p50"] is not None]
    timing: dict[str, Any] = {"paced": cell.paced, "wall_s": round(wall_s, 3)}
    if cell.paced and periods:
        timing.update(
            targets=targets,
            missed_deadlines=missed,
            period_ms_p50=float(np.median([p["p50"] for p in periods])),
            period_ms_p99=float(max(p["p99"] for p in periods)),
            period_ms_max=float(max(p["max"] for p in periods)),
        )
    checks = {
        "all_slots_logged": len(trials) == planned,
        "no_controller_errors": not [e for e in errors if stop_code not in e],
        "rehearsal_runner_only": all(t["runner"] == REHEARSAL for t in trials),
    }
    if cell.paced:
        checks["servo_deadlines"] = targets > 0 and missed <= max_missed_fraction * targets
    out: dict[str, Any] = {
        "simulator": "mpreg.runner.sim_aubo (MuJoCo cell); not evidence of the real controller",
        "trials": len(trials),
        "successes": sum(v[0] for v in rates.values()),
        "rates": {k: {"successes": v[0], "trials": v[1]} for k, v in sorted(rates.items())},
        "aborts": dict(sorted(aborts.items(), key=lambda kv: str(kv[0]))),
        "runner_aborts": dict(runner_aborts),
        "protective_stops": sum(1 for e in errors if stop_code in e),
        "controller_errors": errors,
        "timing": timing,
        "checks": checks,
        "passed": all(checks.values()),
    }
    if sim_records:
        by_slot = {r["slot_id"]: r for r in sim_records}
        same = sum(
            outcome_of(t | {"abort": t["aborted"]}) == outcome_of(by_slot[t["slot_id"]])
            for t in trials
            if t["slot_id"] in by_slot
        )
        out["sim_runner"] = {
            "successes": sum(bool(r["success"]) for r in sim_records),
            "trials": len(sim_records),
            "same_outcome": same,
        }
    return out


def format_summary(s: dict[str, Any]) -> list[str]:
    """The summary as lines for the terminal."""
    lines = [f"rehearsal against the AUBO simulator: {'PASS' if s['passed'] else 'FAIL'}"]
    lines.append(f"  trials {s['trials']}, successes {s['successes']}")
    for k, v in s["rates"].items():
        lines.append(f"    {k}: {v['successes']}/{v['trials']}")
    if s["aborts"]:
        lines.append("  aborts: " + ", ".join(f"{k} {v}" for k, v in s["aborts"].items()))
    t = s["timing"]
    if t.get("paced") and "targets" in t:
        lines.append(
            f"  servo loop: {t['targets']} targets, period p50 {t['period_ms_p50']:.2f} ms, "
            f"p99 {t['period_ms_p99']:.2f} ms, max {t['period_ms_max']:.2f} ms, "
            f"missed deadlines {t['missed_deadlines']}"
        )
    lines.append(f"  wall time {t['wall_s']:.1f} s")
    if "sim_runner" in s:
        sr = s["sim_runner"]
        lines.append(
            f"  sim runner on the same slots: {sr['successes']}/{sr['trials']} successes, "
            f"{sr['same_outcome']} of {s['trials']} with the same outcome"
        )
    for name, ok in s["checks"].items():
        lines.append(f"  [{'ok' if ok else 'FAIL'}] {name}")
    return lines


def cli_trial_fn(
    ledger: Any,
    plan: Any,
    manual: bool,
    calibration: str | None,
    operator: str | None,
    paced: bool = False,
    calibration_error_mm: float = 0.0,
    interactive: bool = False,
) -> Any:
    """``mpreg run --runner real --robot sim``: the real path against the simulator.

    Refused for ``--manual`` (there is nothing to rehearse) and for scheduled slots of a ledger
    that already holds real-robot trials (a rehearsal must not take a robot study's slots;
    ``mpreg rehearse`` uses a scratch ledger)."""
    if manual:
        raise MpregError("--manual logs a robot driven by other means: not with --robot sim")
    if any(s.slot_id is not None for s in plan.specs) and ledger.trials(runner="real", limit=1):
        raise MpregError(
            "this ledger holds real-robot trials: rehearsal trials would take its slots; "
            "use `mpreg rehearse` (a scratch ledger) or an ad-hoc sweep"
        )
    return make_rehearsal_fn(
        SimAuboCell(paced=paced),
        calibration=calibration,
        calibration_error_m=calibration_error_mm / 1000.0,
        interactive=interactive,
        blinded=plan.blinded,
        operator=operator,
    )
