"""Real-robot trials (``mpreg run --runner real``): operator in the loop, AUBO-i5 backend.

For each slot: show it to the operator (blinding code, condition, setup), wait for the reset,
roll the slot's policy out on the arm (unless ``manual``), ask the outcome, and return the
ledger record (``runner="real"``). The rollout mirrors the sim's control: each 10 Hz action
moves the commanded TCP target (same clamps as ``mpreg.sim.env``), the target is interpolated
and streamed with ``servoCartesian`` at the controller rate, and every control tick reads the
TCP pose and wrench, logs the pose and checks the slot's abort criteria (force limit on the
force norm, workspace box): an abort stops the arm at once. Metrics come from the logged TCP
trajectory through ``mpreg.sim.metrics.trial_metrics``; in manual mode only the duration is
measured. Environment: ``MPREG_OPERATOR``, ``MPREG_AUBO_CALIBRATION`` (calibration JSON),
``MPREG_AUBO_USER`` / ``MPREG_AUBO_PASSWORD``. See docs/real-robot.md.
"""

from __future__ import annotations

import atexit
import getpass
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from mpreg.ledger.clock import utcnow as _now
from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import METRICS
from mpreg.runner.aubo import AuboBackend, AuboConfig, Camera, ToolIoGripper
from mpreg.runner.operator import InputFn, OperatorConsole, setup_instructions
from mpreg.runner.plan import TrialSpec
from mpreg.runner.real_rollout import (
    DEFAULT_CRITERIA,
    MAX_TARGET_LEAD_M,
    MAX_TARGET_LEAD_RAD,
    PlugTracker,
    RolloutLog,
    _rz,
    rollout,
    stop_warning,
)
from mpreg.runner.sim_trial import load_verified_policy, outcome_record
from mpreg.sim.metrics import trial_metrics
from mpreg.sim.outcome import TrialOutcome

__all__ = [
    "DEFAULT_CRITERIA", "MAX_TARGET_LEAD_M", "MAX_TARGET_LEAD_RAD", "Calibration",
    "PlugTracker", "RealTrialRunner", "RolloutLog", "make_real_trial_fn", "rollout",
    "stop_warning",
]  # fmt: skip


# ---------------------------------------------------------------------- calibration
@dataclass
class Calibration:
    """The operator's measurements of the cell (JSON; see docs/real-robot.md).

    Socket poses are for the strip at its nominal mark; a trial's offsets (drawn from its seed,
    placed by the operator) move them rigidly about the strip centre.
    """

    source_pos: np.ndarray | None = None
    source_yaw: float = 0.0
    target_pos: np.ndarray | None = None
    target_yaw: float = 0.0
    strip_pos: np.ndarray | None = None  # strip centre at the mark (default: socket midpoint)
    seated_tcp_offset: np.ndarray | None = None  # TCP minus target socket when fully seated
    seat_lateral_m: float = 0.0085  # tracked plug off the target axis still "in the bore"
    grasp_radius_m: float = 0.05
    gripper: dict[str, Any] = field(default_factory=dict)
    camera: dict[str, Any] = field(default_factory=dict)
    tare_wrench: bool = True
    path: str | None = None

    @property
    def has_sockets(self) -> bool:
        return self.source_pos is not None and self.target_pos is not None

    @classmethod
    def load(cls, path: str | Path | None) -> Calibration:
        if path is None:
            return cls()
        p = Path(path)
        try:
            raw = json.loads(p.read_text())
        except FileNotFoundError:
            raise MpregError(f"calibration file not found: {p}") from None
        except (OSError, ValueError) as exc:
            raise MpregError(f"cannot read calibration {p}: {exc}") from None

        def vec(d: Any, key: str) -> np.ndarray:
            v = np.asarray(d, dtype=float).reshape(-1)
            if v.shape[0] != 3 or not np.all(np.isfinite(v)):
                raise MpregError(f"calibration {p}: {key} must be 3 finite numbers (m)")
            return v

        try:
            out = cls(path=str(p))
            for name in ("source", "target"):
                sock = raw.get(f"{name}_socket")
                if sock is not None:
                    setattr(out, f"{name}_pos", vec(sock["pos"], f"{name}_socket.pos"))
                    setattr(out, f"{name}_yaw", float(sock.get("yaw", 0.0)))
            if raw.get("strip") is not None:
                out.strip_pos = vec(raw["strip"]["pos"], "strip.pos")
            if raw.get("seated_tcp_offset") is not None:
                out.seated_tcp_offset = vec(raw["seated_tcp_offset"], "seated_tcp_offset")
            out.grasp_radius_m = float(raw.get("grasp_radius_m", out.grasp_radius_m))
            out.seat_lateral_m = float(raw.get("seat_lateral_m", out.seat_lateral_m))
            out.gripper = dict(raw.get("gripper") or {})
            out.camera = dict(raw.get("camera") or {})
            out.tare_wrench = bool(raw.get("tare_wrench", True))
        except (KeyError, TypeError, ValueError) as exc:
            raise MpregError(f"calibration {p}: bad entry ({exc})") from None
        return out

    def socket_poses(
        self, dx: float, dy: float, dyaw: float
    ) -> tuple[tuple[np.ndarray, float], tuple[np.ndarray, float]]:
        """(source, target) as (position, yaw) with the strip moved by (dx, dy, dyaw)."""
        if not self.has_sockets:
            raise MpregError(
                "state policies on the real robot need the socket poses: give a "
                "calibration JSON (MPREG_AUBO_CALIBRATION; docs/real-robot.md)"
            )
        centre = (
            self.strip_pos
            if self.strip_pos is not None
            else (0.5 * (self.source_pos + self.target_pos))
        )
        rot = _rz(dyaw)
        shift = np.array([dx, dy, 0.0])

        def move(p: np.ndarray) -> np.ndarray:
            return centre + shift + rot @ (p - centre)

        return (
            (move(self.source_pos), self.source_yaw + dyaw),
            (move(self.target_pos), self.target_yaw + dyaw),
        )


# ---------------------------------------------------------------------- the trial function
class RealTrialRunner:
    """The callable ``mpreg run --runner real`` hands to the session (one trial per call)."""

    def __init__(
        self,
        host: str,
        manual: bool = False,
        blinded: bool = True,
        input_fn: InputFn = input,
        client_factory: Callable[[], Any] | None = None,
        operator: str | None = None,
        calibration: str | Path | None = None,
        policy_loader: Callable[[TrialSpec], Any] | None = None,
        config: AuboConfig | None = None,
        out: TextIO | None = None,
        camera_factory: Callable[[dict[str, Any], tuple[int, int]], Any] | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
        console: OperatorConsole | None = None,
        on_reset: Callable[[TrialSpec, dict[str, Any]], None] | None = None,
        runner: str = "real",
    ) -> None:
        self.host, self.manual = host, manual
        self.console = console or OperatorConsole(input_fn, out, blinded)
        # on_reset(spec, drawn): called once the operator confirmed the reset (the simulator
        # stand-in places its cell there); runner: the trials' runner value ("rehearsal"
        # against the simulator, so a rehearsal can never pass for robot data).
        self.on_reset, self.runner = on_reset, runner
        self.operator = operator or os.environ.get("MPREG_OPERATOR") or _user()
        cal_path = (
            calibration if calibration is not None else os.environ.get("MPREG_AUBO_CALIBRATION")
        )
        self.calibration = Calibration.load(cal_path) if cal_path else Calibration()
        self.policy_loader = policy_loader or (
            lambda s: load_verified_policy(s.checkpoint_path, s.checkpoint_sha256, s.setting)
        )
        self.camera_factory = camera_factory or (lambda c, size: Camera(c.get("device", 0), size))
        self.sleep, self.clock = sleep, clock
        self.camera: Any = None
        self.backend: AuboBackend | None = None
        self.gripper: Any = None
        if not manual:
            cfg = config or AuboConfig(
                user=os.environ.get("MPREG_AUBO_USER", AuboConfig.user),
                password=os.environ.get("MPREG_AUBO_PASSWORD", AuboConfig.password),
            )
            # Connect now, before the session marks any slot started: an unreachable robot
            # is a one-line error with nothing logged.
            self.backend = AuboBackend(host, cfg, client_factory).connect()
            atexit.register(self.close)
            g = self.calibration.gripper
            self.gripper = ToolIoGripper(self.backend, int(g.get("output", 0)),
                                         bool(g.get("close_value", True)),
                                         float(g.get("open_m", 0.04)),
                                         float(g.get("closed_m", 0.02)))  # fmt: skip
            self.console.say(
                f"connected to AUBO {self.backend.robot_name} at "
                f"{self.backend.where}; TCP pose convention check passed"
            )

    def preflight(self, specs: Sequence[TrialSpec]) -> None:
        """Check what the specs need (calibration, policies) before any slot starts."""
        if self.manual:
            return
        for spec in specs:
            if spec.env.get("obs_mode", "state") == "state" and not self.calibration.has_sockets:
                self.calibration.socket_poses(0.0, 0.0, 0.0)  # raises the explanatory error
            self.policy_loader(spec)

    def __call__(self, spec: TrialSpec) -> dict[str, Any]:
        lines, drawn = setup_instructions(spec)
        self.console.show_slot(spec, lines)
        realised: dict[str, Any] = {**drawn, "operator_setup": lines, "manual": self.manual}
        if self.manual:
            self.console.confirm_reset(manual=True)
            started, t0 = _now(), self.clock()
            self.console.wait_end()
            ended, duration = _now(), self.clock() - t0
            answer = self.console.ask_outcome()
            metrics: dict[str, float | None] = dict.fromkeys(METRICS)
            metrics["duration_s"] = float(duration)
        else:
            policy = self.policy_loader(spec)
            sockets = None
            if spec.env.get("obs_mode", "state") == "state":
                sockets = self.calibration.socket_poses(drawn["strip_dx_m"], drawn["strip_dy_m"],
                                                        drawn["strip_yaw"])  # fmt: skip
            elif self.camera is None:
                cfg = getattr(policy, "cfg", None)
                size = tuple(getattr(cfg, "image_size", None) or (96, 96))
                self.camera = self.camera_factory(self.calibration.camera, size)
            self.console.confirm_reset(manual=False)
            if self.on_reset is not None:
                self.on_reset(spec, drawn)
            started = _now()
            log = rollout(self.backend, policy, spec, self.gripper, sockets, self.calibration,
                          self.camera, self.sleep, self.clock)  # fmt: skip
            ended = _now()
            remark = None
            if log.error:
                remark = f"controller error: {log.error}"
            elif log.seated:
                remark = "the plug looked seated for the dwell time (confirm by eye)"
            elif log.abort_reason is None:
                remark = "task budget reached"
            if log.stop_errors:
                self.console.say(f"  {stop_warning(log.stop_errors)}")
            answer = self.console.ask_outcome(
                runner_abort=log.abort_reason if log.error is None else None,
                phase_guess=log.phase_guess, remark=remark)  # fmt: skip
            dt = 1.0 / self.backend.config.control_hz
            metrics = trial_metrics(np.asarray(log.positions), dt,
                                    log.insertion_forces or None, log.ticks * dt)  # fmt: skip
            realised.update(real={
                "host": self.backend.where, "robot": self.backend.robot_name,
                "control_hz": self.backend.config.control_hz, "ticks": log.ticks,
                "wall_s": round(log.wall_s, 4), "max_force_n": round(log.max_force_n, 3),
                "runner_abort": log.abort_reason, "error": log.error,
                "seated_detected": log.seated,
                "calibration": self.calibration.path,
            })  # fmt: skip
        outcome = TrialOutcome(success=answer.success, aborted=answer.aborted,
                               abort_reason=answer.abort_reason,
                               phase_reached=answer.phase_reached, metrics=metrics,
                               condition_params=realised)  # fmt: skip
        kind = "success" if answer.success else "abort" if answer.aborted else "failure"
        self.console.say(f"  recorded: {kind}")
        return outcome_record(
            spec,
            outcome,
            started,
            ended,
            runner=self.runner,
            operator=self.operator,
            note=answer.note,
        )

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        if self.backend is not None:
            self.backend.disconnect()


def make_real_trial_fn(
    host: str,
    manual: bool = False,
    blinded: bool = True,
    input_fn: InputFn = input,
    client_factory: Callable[[], Any] | None = None,
    **kwargs: Any,
) -> RealTrialRunner:
    """The real-robot trial function: ``fn(spec) -> ledger record`` (see `RealTrialRunner`).

    Unless ``manual``, connects to the controller now (MpregError if it is unreachable).
    Further keyword arguments go to `RealTrialRunner` (operator, calibration, policy_loader,
    config, out, camera_factory, sleep, clock, console, on_reset, runner).
    """
    return RealTrialRunner(
        host,
        manual=manual,
        blinded=blinded,
        input_fn=input_fn,
        client_factory=client_factory,
        **kwargs,
    )


def _user() -> str | None:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001
        return None
