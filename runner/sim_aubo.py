"""A SIMULATOR standing in for the AUBO controller: the SDK surface over the MuJoCo cell.

``SimAuboRpcClient`` has the methods :mod:`mpreg.runner.aubo` calls on ``pyaubo_sdk.RpcClient``
and the objects it hands out (robot interface, state, motion control, algorithm, I/O, math),
and answers them from the physics of the sim cell (:class:`mpreg.sim.env.InsertionEnv`):

- ``servoCartesian(pose, a, v, t, lookahead, gain)`` runs one controller period of the cell's
  impedance controller (:meth:`InsertionEnv.control_tick`, the sim's own control law) toward
  the pose, with the feed-forward velocity of the streamed targets; the ``gain`` picks the
  stiff or the soft gains (``AuboConfig.stiff_gain`` / ``soft_gain``). Simulated time advances
  by ``t`` with each call. ``paced=True`` holds the stream to wall-clock, so the runner's
  real-time loop is exercised: the controller consumes one target per period from the first
  one on; a call more than ``queue_ticks`` periods early gets code 2 ("queue full"), and a
  target later than its period plus ``lookahead_time`` is a missed deadline (the controller
  ran dry; its schedule restarts from that target). Each target still runs in the period it
  arrives: the controller's lookahead delay and filtering are not modelled.
- ``getTcpPose`` / ``getJointPositions`` / ``forwardKinematics`` / ``getTcpForceSensors`` come
  from the physics in AUBO's conventions: base frame, metres, RPY radians with
  ``R = Rz Ry Rx``, the wrench in the sensor (flange) frame, payload compensated as in the sim.
  Joint angles are those of the sim's DH chain (``mpreg.sim.model``); their zero may differ
  from the controller's by fixed offsets (mpreg only passes them back to
  ``forwardKinematics``).
- ``getMath().rpyToQuaternion`` composes MuJoCo's axis-angle quaternions (independent of
  mpreg's conversion); ``setToolDigitalOutput`` on the gripper output closes or opens the
  sim fingers.
- Arm contact with the table or the strip, or a joint at its limit, puts the controller into
  a protective stop (every later ``servoCartesian`` returns ``PROTECTIVE_STOP``), as a real
  controller's collision detection would; force and workspace limits are left to the runner,
  whose checks they are on the robot.

The cell is reset between trials by :meth:`SimAuboCell.place` (the operator's reset: strip and
light drawn from the trial seed as the sim draws them). :meth:`SimAuboCell.truth` is what an
operator sees: whether and when the plug was seated for the dwell time, the first abort event
and the phase reached, judged by the sim's own rules.

It is a simulator, for rehearsing the real-robot path: nothing it produces is evidence of how
the real controller behaves (its latency, servo filtering, force sensor or safety system).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpreg.ledger.vocabulary import PHASES
from mpreg.runner.aubo import AuboConfig, pos_rot_to_pose, pose_to_pos_rot
from mpreg.sim import spaces

SIM_HOST = "sim://aubo-i5"
PROTECTIVE_STOP = -7  # servoCartesian's code once the simulated controller has stopped
NOT_IN_SERVO = -1
BAD_PERIOD = -3
# Aborts the controller itself would act on (collision detection, joint limits); force and
# workspace limits are the runner's software checks.
CONTROLLER_STOPS = ("joint_limit", "collision_table", "collision_strip")


def is_sim_host(host: str | None) -> bool:
    """True for the simulator's address (``sim`` or ``sim://...``)."""
    h = (host or "").strip().lower()
    return h == "sim" or h.startswith("sim://")


@dataclass
class ServoTiming:
    """Wall-clock arrival of the servo stream (paced runs): one entry per accepted target."""

    arrivals: list[float] = field(default_factory=list)
    lateness: list[float] = field(default_factory=list)  # s after the target's period began
    queue_full: int = 0
    missed: int = 0

    def summary(self, dt: float) -> dict[str, Any]:
        """Period percentiles (ms) and missed deadlines (targets later than their period plus
        the lookahead time: the controller would have run out of targets)."""
        a = np.asarray(self.arrivals, dtype=float)
        late = np.asarray(self.lateness, dtype=float)
        periods = np.diff(a) * 1000.0 if a.size > 1 else np.zeros(0)
        pct = (
            {f"p{q}": float(np.percentile(periods, q)) for q in (50, 95, 99)}
            if periods.size
            else {"p50": None, "p95": None, "p99": None}
        )
        return {
            "targets": int(a.size),
            "period_ms": {**pct, "max": float(periods.max()) if periods.size else None},
            "nominal_period_ms": dt * 1000.0,
            "missed_deadlines": int(self.missed),
            "max_lateness_ms": float(late.max() * 1000.0) if late.size else None,
            "queue_full_replies": int(self.queue_full),
        }


class SimAuboCell:
    """The MuJoCo cell behind the simulator client (one per rehearsal session).

    ``control_hz`` must be the backend's streaming rate; ``paced`` holds the servo stream to
    wall-clock. ``gripper_output`` / ``close_value`` are the tool output wired to the gripper.
    """

    def __init__(
        self,
        control_hz: int = AuboConfig.control_hz,
        paced: bool = False,
        gripper_output: int = 0,
        close_value: bool = True,
        stiff_gain: float = AuboConfig.stiff_gain,
        soft_gain: float = AuboConfig.soft_gain,
        queue_ticks: int = 2,
        wall_clock: Callable[[], float] = time.monotonic,
        wall_sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.control_hz = int(control_hz)
        self.dt = 1.0 / self.control_hz
        self.paced = bool(paced)
        self.gripper_output, self.close_value = int(gripper_output), bool(close_value)
        self.gain_split = 0.5 * (float(stiff_gain) + float(soft_gain))
        self.queue_ticks = int(queue_ticks)
        self.wall_clock, self.wall_sleep = wall_clock, wall_sleep
        self._envs: dict[str, Any] = {}
        self.env: Any = None
        self.seed: int | None = None
        self.timing = ServoTiming()
        self.sessions: list[dict[str, Any]] = []  # one timing summary per servo session
        self.place({}, 0)

    # ------------------------------------------------------------------ the operator's reset
    def place(self, env_kwargs: dict[str, Any], seed: int) -> dict[str, float]:
        """Reset the cell for a trial (strip, light, plug in the source socket, arm home).

        ``env_kwargs`` are the trial's EnvConfig arguments (condition, criteria); the control
        rate is the controller's. Returns the strip pose placed (x, y, yaw)."""
        from mpreg.sim.env import EnvConfig, InsertionEnv

        kw = {k: v for k, v in env_kwargs.items() if k in EnvConfig.__dataclass_fields__}
        kw["control_hz"] = self.control_hz
        key = json.dumps(kw, sort_keys=True, default=str)
        env = self._envs.get(key)
        if env is None:
            if len(self._envs) > 8:
                for old in self._envs.values():
                    old.close()
                self._envs.clear()
            env = self._envs[key] = InsertionEnv(EnvConfig(**kw))
        self.env, self.seed = env, int(seed)
        env.reset(seed=int(seed))
        self._closing = False
        self._servo = False
        self._stop_reason: str | None = None
        self._stopped = False
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._ticks = 0
        self._first_event: tuple[str, int] | None = None
        self._phase_max = 0
        sx, sy, syaw = env._strip_pose
        return {"x": float(sx), "y": float(sy), "yaw": float(syaw)}

    # ------------------------------------------------------------------ what the physics says
    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        return self.env._tcp_pose()

    def tcp_pose(self) -> list[float]:
        return pos_rot_to_pose(*self.tcp())

    def joints(self) -> list[float]:
        return [float(v) for v in self.env.data.qpos[:6]]

    def forward_kinematics(self, q: Sequence[float]) -> list[float]:
        """TCP pose for joint angles ``q`` on the cell's own kinematic model."""
        import mujoco

        env = self.env
        if not hasattr(self, "_fk_data") or self._fk_model is not env.model:
            self._fk_model, self._fk_data = env.model, mujoco.MjData(env.model)
        d = self._fk_data
        d.qpos[:6] = [float(v) for v in q]
        mujoco.mj_kinematics(env.model, d)
        pos = d.site_xpos[env._tcp].copy()
        rot = d.site_xmat[env._tcp].reshape(3, 3).copy()
        return pos_rot_to_pose(pos, rot)

    def wrench(self) -> list[float]:
        """Payload-compensated force/torque in the sensor frame (the sim's reading)."""
        return [float(v) for v in self.env._wrench()]

    def opening(self) -> float:
        d, env = self.env.data, self.env
        return float(d.qpos[env._finger_q[0]] + d.qpos[env._finger_q[1]])

    def sim_time(self) -> float:
        return float(self.env.data.time)

    # ------------------------------------------------------------------ controller
    def set_servo(self, on: bool) -> None:
        if on and not self._servo:
            self._prev = self.tcp()  # the commanded target starts at the TCP, at rest
            self.timing = ServoTiming()
            self._wall0: float | None = None
            self._tick0 = self._ticks
        elif not on and self._servo and self.timing.arrivals:
            self.sessions.append(self.timing.summary(self.dt))
        self._servo = bool(on)

    def servo_mode(self) -> bool:
        return self._servo

    def stop(self) -> None:
        """``stopLine``: the stream ends; the sim arm holds where it is (no more periods)."""
        self._stopped = True

    def servo_cartesian(
        self, pose: Sequence[float], t: float, gain: float, lookahead: float = 0.0
    ) -> int:
        """One controller period toward ``pose``; 0, or an error code (see the constants)."""
        if self._stop_reason is not None:
            return PROTECTIVE_STOP
        if not self._servo:
            return NOT_IN_SERVO
        if abs(float(t) - self.dt) > 1e-9:
            return BAD_PERIOD
        if self.paced:
            now = self.wall_clock()
            if self._wall0 is None:  # the controller's schedule starts with the first target
                self._wall0, self._tick0 = now, self._ticks
            k = self._ticks - self._tick0  # this target's period in the schedule
            due = self._wall0 + k * self.dt
            if now < due - self.queue_ticks * self.dt:
                self.timing.queue_full += 1
                return 2
            self.timing.arrivals.append(now)
            self.timing.lateness.append(now - due)
            if now - due > max(float(lookahead), self.dt):
                self.timing.missed += 1
                self._wall0, self._tick0 = now, self._ticks  # ran dry: restart from here
        p, r = pose_to_pos_rot(pose)
        p0, r0 = self._prev if self._prev is not None else self.tcp()
        vref = np.concatenate([(p - p0) / self.dt, spaces.rotvec_from_matrix(r @ r0.T) / self.dt])
        env = self.env
        kp, kd = env.gains(soft=float(gain) < self.gain_split)
        _force, abort = env.control_tick(p, r, vref, kp, kd, self._closing)
        self._prev = (p, r)
        self._ticks += 1
        self._phase_max = max(self._phase_max, int(env._phase))
        if self._first_event is None:
            if abort is not None:
                self._first_event = (abort, self._ticks)
            elif env._seated_time >= env.config.dwell_s:
                self._first_event = ("seated", self._ticks)
        if abort in CONTROLLER_STOPS and self._stop_reason is None:
            self._stop_reason = abort
        return 0

    def set_tool_output(self, index: int, value: bool) -> None:
        """The gripper's tool output: close or open the sim fingers (others are ignored)."""
        from mpreg.sim.model import FINGER_MAX_OPEN

        if int(index) != self.gripper_output:
            return
        closing = bool(value) == self.close_value
        env = self.env
        env.data.ctrl[6:8] = FINGER_MAX_OPEN * (0.0 if closing else 1.0)
        if not closing and env._grasped:
            env._set_grasp(False)
        self._closing = closing

    # ------------------------------------------------------------------ what an operator sees
    def truth(self) -> dict[str, Any]:
        """The trial as the sim's rules judge it (for the scripted operator): success, the
        first abort event, and the phase reached."""
        event, tick = self._first_event or (None, None)
        # Seated for the dwell time first, or (the runner ended the trial before the sim's
        # dwell ran out) seated, with no abort, when the trial ended: what an operator sees.
        success = event == "seated" or (event is None and self.env._seated_time > 0.0)
        return {
            "success": success,
            "abort_reason": None if success else event,
            "event_tick": tick,
            "phase": "done" if success else PHASES[min(self._phase_max, PHASES.index("insert"))],
            "protective_stop": self._stop_reason,
            "stopped": self._stopped,  # stopLine / stopJoint was called
            "ticks": self._ticks,
        }

    def render(self) -> np.ndarray:
        return self.env.render()


# ---------------------------------------------------------------------- the SDK surface
class SimAuboRpcClient:
    """``pyaubo_sdk.RpcClient`` answered by a :class:`SimAuboCell` (a simulator)."""

    def __init__(self, cell: SimAuboCell | None = None, robot_name: str = "sim_aubo_i5") -> None:
        self.cell = cell or SimAuboCell()
        self.robot_name = robot_name
        self.connected = False
        self.logged_in = False
        self._robot = _Robot(self.cell)

    def setRequestTimeout(self, ms: int) -> int:  # noqa: N802 - SDK naming
        return 0

    def connect(self, host: str, port: int) -> int:
        self.connected = True
        return 0

    def hasConnected(self) -> bool:  # noqa: N802
        return self.connected

    def login(self, user: str, password: str) -> int:
        self.logged_in = self.connected
        return 0 if self.logged_in else -1

    def hasLogined(self) -> bool:  # noqa: N802
        return self.logged_in

    def logout(self) -> int:
        self.logged_in = False
        return 0

    def disconnect(self) -> int:
        self.connected = False
        return 0

    def getRobotNames(self) -> list[str]:  # noqa: N802
        return [self.robot_name]

    def getRobotInterface(self, name: str) -> _Robot:  # noqa: N802
        if name != self.robot_name:
            raise KeyError(name)
        return self._robot

    def getMath(self) -> _Math:  # noqa: N802
        return _Math()


class _Math:
    def rpyToQuaternion(self, rpy: Sequence[float]) -> list[float]:  # noqa: N802
        """``Rz(rz) Ry(ry) Rx(rx)`` as ``[w, x, y, z]``, composed from MuJoCo's axis-angle
        quaternions (independent of mpreg's own conversion)."""
        import mujoco

        q = np.array([1.0, 0.0, 0.0, 0.0])
        for axis, angle in zip(np.eye(3), [float(v) for v in rpy], strict=True):
            qa, out = np.zeros(4), np.zeros(4)
            mujoco.mju_axisAngle2Quat(qa, axis, angle)
            mujoco.mju_mulQuat(out, qa, q)  # each later rotation about a fixed base axis
            q = out
        return [float(v) for v in (q if q[0] >= 0 else -q)]


class _Robot:
    def __init__(self, cell: SimAuboCell) -> None:
        self._state, self._motion = _State(cell), _Motion(cell)
        self._algo, self._io = _Algorithm(cell), _Io(cell)

    def getRobotState(self) -> _State:  # noqa: N802
        return self._state

    def getMotionControl(self) -> _Motion:  # noqa: N802
        return self._motion

    def getRobotAlgorithm(self) -> _Algorithm:  # noqa: N802
        return self._algo

    def getIoControl(self) -> _Io:  # noqa: N802
        return self._io


class _State:
    def __init__(self, cell: SimAuboCell) -> None:
        self.cell = cell

    def getTcpPose(self) -> list[float]:  # noqa: N802
        return self.cell.tcp_pose()

    def getJointPositions(self) -> list[float]:  # noqa: N802
        return self.cell.joints()

    def getTcpForceSensors(self) -> list[float]:  # noqa: N802
        return self.cell.wrench()

    def getTcpForce(self) -> list[float]:  # noqa: N802
        return self.cell.wrench()


class _Algorithm:
    def __init__(self, cell: SimAuboCell) -> None:
        self.cell = cell

    def forwardKinematics(self, q: Sequence[float]) -> tuple[list[float], int]:  # noqa: N802
        return self.cell.forward_kinematics(q), 0


class _Motion:
    def __init__(self, cell: SimAuboCell) -> None:
        self.cell = cell
        self.speed_fraction: float | None = None

    def setSpeedFraction(self, f: float) -> int:  # noqa: N802
        self.speed_fraction = float(f)
        return 0

    def setServoMode(self, on: bool) -> int:  # noqa: N802
        self.cell.set_servo(bool(on))
        return 0

    def isServoModeEnabled(self) -> bool:  # noqa: N802
        return self.cell.servo_mode()

    def servoCartesian(  # noqa: N802
        self,
        pose: Sequence[float],
        a: float,
        v: float,
        t: float,
        lookahead_time: float,
        gain: float,
    ) -> int:
        return self.cell.servo_cartesian(pose, t, gain, lookahead_time)

    def stopLine(self, acc: float, acc_rot: float) -> int:  # noqa: N802
        self.cell.stop()
        return 0

    def stopJoint(self, acc: float) -> int:  # noqa: N802
        self.cell.stop()
        return 0


class _Io:
    def __init__(self, cell: SimAuboCell) -> None:
        self.cell = cell

    def setToolDigitalOutput(self, index: int, value: bool) -> int:  # noqa: N802
        self.cell.set_tool_output(index, value)
        return 0


class SimCamera:
    """The wrist camera of the sim cell behind the real path's capture interface
    (``read() -> RGB uint8 (H, W, 3)``, ``close()``), at the policy's input size."""

    def __init__(self, cell: SimAuboCell, size: tuple[int, int]) -> None:
        self.cell, self.size = cell, (int(size[0]), int(size[1]))

    def read(self) -> np.ndarray:
        from mpreg.ledger.errors import MpregError

        img = self.cell.render()
        if img.shape[:2] != self.size:
            raise MpregError(
                f"the simulated wrist camera renders {img.shape[0]}x{img.shape[1]}, the policy "
                f"needs {self.size[0]}x{self.size[1]} (set the protocol's image_size)"
            )
        return img

    def close(self) -> None:
        """Nothing to release (the cell owns the renderer)."""
