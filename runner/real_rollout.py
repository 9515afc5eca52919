"""The servo loop of a real-robot trial: one policy episode streamed to the AUBO-i5.

Each 10 Hz action moves the commanded TCP target (same clamps as ``mpreg.sim.env``), the
target is interpolated and streamed with ``servoCartesian`` at the controller rate, and every
control tick reads the TCP pose and wrench, logs the pose and checks the slot's abort criteria
(force limit on the force norm, workspace box); the plug is tracked from the gripper
(:class:`PlugTracker`) to judge the phase reached and the seat. Whatever ends it, the arm
leaves servo mode; an abort, an SDK error or an interruption also stops it. Used by
``runner.real.RealTrialRunner`` (which re-exports these names).
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import PHASES
from mpreg.runner.aubo import AuboBackend
from mpreg.runner.plan import TrialSpec
from mpreg.sim import spaces
from mpreg.sim.observation import build_state

if TYPE_CHECKING:
    from mpreg.runner.real import Calibration

# Defaults of the criteria when a spec does not carry them: those of mpreg.sim.env.EnvConfig,
# copied so a real-robot trial never imports MuJoCo (tests/runner/test_real_robot.py pins them).
DEFAULT_CRITERIA: dict[str, Any] = {
    "task_budget_s": 25.0, "seat_tolerance_m": 0.003, "dwell_s": 0.5, "force_limit_n": 60.0,
    "workspace_low": (0.15, -0.45, -0.01), "workspace_high": (0.85, 0.45, 0.60),
    "policy_hz": 10,
}  # fmt: skip
MAX_TARGET_LEAD_M = 0.03  # as EnvConfig.max_target_lead_m / _rad
MAX_TARGET_LEAD_RAD = 0.3


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class PlugTracker:
    """Estimated plug pose (no plug sensor): in the source socket until the gripper closes
    within ``grasp_radius_m`` of it, then carried rigidly with the TCP until it opens."""

    def __init__(self, source: tuple[np.ndarray, float], radius: float) -> None:
        self.pos = np.asarray(source[0], dtype=float).copy()
        self.rot = _rz(source[1])
        self.source_z = float(self.pos[2])
        self.radius = radius
        self.held = False
        self._rel: tuple[np.ndarray, np.ndarray] | None = None

    def update(self, tcp_pos: np.ndarray, tcp_rot: np.ndarray, closed: bool) -> None:
        if self.held and self._rel is not None:
            self.pos = tcp_pos + tcp_rot @ self._rel[0]
            self.rot = tcp_rot @ self._rel[1]
        if closed and not self.held and np.linalg.norm(tcp_pos - self.pos) < self.radius:
            self.held = True
            self._rel = (tcp_rot.T @ (self.pos - tcp_pos), tcp_rot.T @ self.rot)
        elif not closed and self.held:
            self.held = False
            self._rel = None


# ---------------------------------------------------------------------- rollout
@dataclass
class RolloutLog:
    """What a rollout measured."""

    positions: list[np.ndarray] = field(default_factory=list)
    insertion_forces: list[float] = field(default_factory=list)
    ticks: int = 0
    wall_s: float = 0.0
    max_force_n: float = 0.0
    abort_reason: str | None = None
    error: str | None = None
    seated: bool = False
    phase_guess: str = "start"
    stop_errors: list[str] = field(default_factory=list)


@dataclass
class _Stream:
    """One rollout's servo stream: its limits and the arm's state as last read."""

    backend: AuboBackend
    log: RolloutLog
    crit: dict[str, Any]
    calibration: Calibration
    tracker: Any  # PlugTracker, or None (no sockets: no phases)
    target: Any  # the target socket (position, yaw), or None
    bias: np.ndarray  # the tared wrench
    sleep: Callable[[float], None]
    clock: Callable[[], float]
    n_ctrl: int  # servo targets per policy step
    dt: float
    catch_up: float  # how far behind the schedule may fall before it restarts
    max_ticks: int
    lo: np.ndarray  # the workspace box
    hi: np.ndarray
    force_limit: float
    p_now: np.ndarray = field(default_factory=lambda: np.zeros(3))
    r_now: np.ndarray = field(default_factory=lambda: np.eye(3))
    wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    next_t: float = 0.0
    phase: int = 0
    seated_for: float = 0.0

    def read(self) -> None:
        """The TCP pose and the tared wrench, now."""
        self.p_now, self.r_now = self.backend.tcp_pose()
        self.wrench = self.backend.wrench() - self.bias

    def segment(self, p_t: np.ndarray, r_t: np.ndarray, p1: np.ndarray, rot_total: np.ndarray,
                closed: bool, soft: bool) -> None:  # fmt: skip
        """Stream one policy step's servo targets from (p_t, r_t) toward p1, checking the
        abort rules, the phase and the seat after each; stops early when the trial ends."""
        log, lo, hi = self.log, self.lo, self.hi
        for k in range(1, self.n_ctrl + 1):
            f = k / self.n_ctrl
            self.backend.servo(
                p_t + f * (p1 - p_t), spaces.matrix_from_rotvec(rot_total * f) @ r_t, soft=soft
            )
            self.next_t += self.dt
            pause = self.next_t - self.clock()
            if pause > 0:
                self.sleep(pause)
            elif pause < -self.catch_up:  # too far behind to catch up: restart the schedule
                self.next_t = self.clock()
            self.read()
            log.ticks += 1
            log.positions.append(self.p_now.copy())
            force = float(np.linalg.norm(self.wrench[:3]))
            log.max_force_n = max(log.max_force_n, force)
            if force > self.force_limit:
                log.abort_reason = "force_limit"
            elif np.any(self.p_now < lo) or np.any(self.p_now > hi):
                log.abort_reason = "workspace"
            if self.tracker is not None:
                self._track(closed, force)
            if log.abort_reason or log.seated or log.ticks >= self.max_ticks:
                break

    def _track(self, closed: bool, force: float) -> None:
        """Follow the plug, the phase reached and how long it has been seated."""
        log = self.log
        self.tracker.update(self.p_now, self.r_now, closed)
        self.phase, seated = _phase_update(self.phase, self.tracker, self.target, self.p_now,
                                           self.calibration,
                                           float(self.crit["seat_tolerance_m"]))  # fmt: skip
        if self.phase >= PHASES.index("transfer"):
            log.insertion_forces.append(force)
        self.seated_for = self.seated_for + self.dt if seated else 0.0
        log.seated = self.seated_for >= float(self.crit["dwell_s"])


def _observation(
    s: _Stream, obs_mode: str, opening: float, sockets: Any, camera: Any
) -> dict[str, Any]:
    """What the policy sees: the state (with the calibrated sockets and the tracked plug in
    state mode) or the proprioception and the wrist camera's frame."""
    if obs_mode == "state":
        state = build_state(s.p_now, s.r_now, s.wrench, opening, sockets[0], sockets[1],
                            (s.tracker.pos, s.tracker.rot))  # fmt: skip
        return {"state": state}
    return {"state": build_state(s.p_now, s.r_now, s.wrench, opening),
            "image": camera.read()}  # fmt: skip


def _leave_servo(backend: AuboBackend, log: RolloutLog, interrupted: bool) -> None:
    """Leave servo mode; stop the arm after an abort, an SDK error or an interruption."""
    with _signals_deferred():  # a further signal must not cut the stop short
        if interrupted or log.abort_reason is not None:
            log.stop_errors = backend.stop()
        else:
            try:
                backend.stop_servo()
            except Exception as exc:  # noqa: BLE001
                log.stop_errors = [str(exc)] + backend.stop()
        if interrupted and log.stop_errors:  # no operator prompt follows: say it now
            with contextlib.suppress(OSError):
                sys.stderr.write(f"mpreg: {stop_warning(log.stop_errors)}\n")
                sys.stderr.flush()


def rollout(
    backend: AuboBackend,
    policy: Any,
    spec: TrialSpec,
    gripper: Any,
    sockets: tuple[tuple[np.ndarray, float], tuple[np.ndarray, float]] | None,
    calibration: Calibration,
    camera: Any = None,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> RolloutLog:
    """Run one policy episode on the arm; always leaves servo mode (and stops the arm on an
    abort, an SDK error or an interruption, which is then re-raised)."""
    crit = {**DEFAULT_CRITERIA, **{k: v for k, v in spec.env.items() if k in DEFAULT_CRITERIA}}
    obs_mode = spec.env.get("obs_mode", "state")
    control_hz, policy_hz = int(backend.config.control_hz), int(crit["policy_hz"])
    if control_hz % policy_hz:
        raise MpregError(f"control rate {control_hz} Hz is not a multiple of {policy_hz} Hz")
    dt = 1.0 / control_hz
    log = RolloutLog()
    s = _Stream(
        backend, log, crit, calibration,
        tracker=PlugTracker(sockets[0], calibration.grasp_radius_m) if sockets else None,
        target=sockets[1] if sockets else None,
        bias=np.zeros(6), sleep=sleep, clock=clock, n_ctrl=control_hz // policy_hz, dt=dt,
        # One fixed-rate schedule for the whole rollout (the time the policy and the state
        # reads take is absorbed by the sleeps, so the stream keeps the controller's rate); a
        # stream more than the controller's lookahead behind restarts it rather than bursting.
        catch_up=max(float(backend.config.lookahead_time), dt),
        max_ticks=int(round(float(crit["task_budget_s"]) * control_hz)),
        lo=np.asarray(crit["workspace_low"], float), hi=np.asarray(crit["workspace_high"], float),
        force_limit=float(crit["force_limit_n"]),
    )  # fmt: skip
    s.p_now, s.r_now = backend.tcp_pose()
    s.bias = backend.wrench() if calibration.tare_wrench else np.zeros(6)
    s.wrench = backend.wrench() - s.bias
    p_t, r_t = s.p_now.copy(), s.r_now.copy()
    log.positions.append(s.p_now.copy())
    gripper.command(False)
    policy.reset(seed=spec.seed)
    t0 = clock()
    # Whatever ends the rollout, the arm is left out of servo mode; an abort, an SDK error or
    # an interruption (SIGTERM, a second Ctrl-C) also stops it (stopLine) before this returns
    # or the interruption unwinds. An interrupted trial is not a result: nothing is returned,
    # the session logs nothing and leaves the slot to the protocol's interruption rule.
    interrupted = False
    try:
        backend.start_servo()
        s.next_t = clock()
        while log.ticks < s.max_ticks and log.abort_reason is None and not log.seated:
            obs = _observation(s, obs_mode, float(gripper.opening()), sockets, camera)
            a = np.asarray(policy.act(obs), dtype=float).reshape(-1)
            if a.shape[0] != spaces.ACTION_DIM or not np.all(np.isfinite(a)):
                log.abort_reason = "invalid_action"
                break
            act = spaces.decode_action(a)
            p1, r1, rot_total = spaces.next_target(
                p_t, r_t, s.p_now, s.r_now, act, MAX_TARGET_LEAD_M, MAX_TARGET_LEAD_RAD
            )
            gripper.command(act.closing)
            s.segment(p_t, r_t, p1, rot_total, act.closing, act.soft)
            p_t, r_t = p1, r1
    except MpregError as exc:
        log.abort_reason, log.error = "runner_error", str(exc)
    except Exception as exc:  # noqa: BLE001 - an SDK error mid-trial: stop, let the operator judge
        log.abort_reason = "runner_error"
        log.error = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
    except BaseException:  # SIGTERM (the session's _Terminate) or a second Ctrl-C: stop, unwind
        interrupted = True
        raise
    finally:
        _leave_servo(backend, log, interrupted)
        log.wall_s = clock() - t0
    log.phase_guess = PHASES[min(s.phase, PHASES.index("insert"))]
    return log


def stop_warning(errors: Sequence[str]) -> str:
    """The one line telling the operator that stopping the arm failed."""
    text = " ".join("; ".join(errors).split())[:500]
    return f"WARNING: stopping the arm reported errors: {text} -- use the emergency stop"


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM while the arm is being stopped; any that arrived are raised
    again afterwards, to the handlers that were in place (the session's)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread can set handlers (and only it runs them)
        return
    caught: list[int] = []
    sigs = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda n, _f: caught.append(n)) for s in sigs}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        for n in caught:
            signal.raise_signal(n)


def _phase_update(
    phase: int,
    tracker: PlugTracker,
    target: tuple[np.ndarray, float],
    tcp: np.ndarray,
    calib: Calibration,
    seat_tol: float,
) -> tuple[int, bool]:
    idx = PHASES.index
    if tracker.held:
        phase = max(phase, idx("grasp"))
        if tracker.pos[2] > tracker.source_z + 0.002:
            phase = max(phase, idx("unplug"))
    lateral = float(np.hypot(*(tracker.pos[:2] - target[0][:2])))
    if phase >= idx("unplug") and lateral < 0.01:
        phase = max(phase, idx("transfer"))
    seated = False
    if phase >= idx("transfer") and tracker.held:
        if calib.seated_tcp_offset is not None:  # the TCP where a seated plug puts it
            goal = target[0] + calib.seated_tcp_offset
            lat = float(np.hypot(*(tcp[:2] - goal[:2])))
            depth_gap = float(tcp[2] - goal[2])
            lat_ok = lat < 0.002
        else:  # the tracked plug: its origin sits on the socket site when fully seated
            lat = float(np.hypot(*(tracker.pos[:2] - target[0][:2])))
            depth_gap = float(tracker.pos[2] - target[0][2])
            lat_ok = lat < calib.seat_lateral_m and tracker.rot[2, 2] > math.cos(math.radians(10))
        if lat_ok and depth_gap < 0.01:
            phase = max(phase, idx("insert"))
        seated = lat_ok and abs(depth_gap) <= seat_tol
    return phase, seated
