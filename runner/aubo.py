"""AUBO-i5 backend over AUBO's Python SDK (``pyaubo_sdk``, optional extra ``mpreg[aubo]``).

Only a small, documented part of the SDK is used (method names as in AUBO's SDK examples):

- ``RpcClient()``: ``setRequestTimeout(ms)``, ``connect(host, 30004)``, ``hasConnected()``,
  ``login(user, password)``, ``hasLogined()``, ``getRobotNames()``,
  ``getRobotInterface(name)``, ``getMath().rpyToQuaternion(rpy)``, ``logout()``,
  ``disconnect()``;
- ``robot.getRobotState()``: ``getTcpPose()``, ``getJointPositions()``,
  ``getTcpForceSensors()`` (``getTcpForce()`` as a fallback);
- ``robot.getRobotAlgorithm().forwardKinematics(q)`` -> ``(pose, code)``;
- ``robot.getMotionControl()``: ``setSpeedFraction(f)``, ``setServoMode(on)``,
  ``isServoModeEnabled()``, ``servoCartesian(pose, a, v, t, lookahead_time, gain)`` (returns 0,
  or 2 while the servo queue is full), ``stopLine(acc, acc_rot)``;
- ``robot.getIoControl().setToolDigitalOutput(index, value)`` for a gripper on the tool I/O.

Poses are ``[x, y, z, rx, ry, rz]`` in the base frame: metres, and RPY in radians with
``R = Rz(rz) @ Ry(ry) @ Rx(rx)`` (see :meth:`AuboBackend.check_pose_convention`, which
confirms this at every connection). Nothing here was run against a real controller: the tests
use :mod:`mpreg.runner.fake_aubo`. See ``docs/real-robot.md``.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError, one_line

AUBO_RPC_PORT = 30004
INSTALL_HINT = "pip install 'mpreg[aubo]'"

# AUBO's own SDK example pairs these two (Euler angles -> quaternion [w, x, y, z]); it fixes the
# convention R = Rz(rz) Ry(ry) Rx(rx). Used as a known answer by the connection check.
REFERENCE_RPY = (0.611, 0.785, 0.960)
REFERENCE_QUAT_WXYZ = (0.834721517970497, 0.07804256900772265, 0.4518931575790371,
                       0.3048637712043723)  # fmt: skip


# ---------------------------------------------------------------------- rotation helpers
def _rotation():
    """scipy's ``Rotation`` (imported on first use)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def rpy_to_matrix(rpy: Sequence[float]) -> np.ndarray:
    """Rotation matrix of AUBO's ``[rx, ry, rz]`` (radians): ``Rz(rz) @ Ry(ry) @ Rx(rx)``.

    That is scipy's extrinsic ``"xyz"`` Euler sequence.
    """
    v = np.asarray([float(x) for x in rpy], dtype=float)
    if v.shape != (3,):
        raise MpregError(f"an AUBO orientation has 3 angles [rx, ry, rz], got {v.shape[0]}")
    return _rotation().from_euler("xyz", v).as_matrix()


def matrix_to_rpy(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` (``ry`` in [-pi/2, pi/2]; at gimbal lock ``rx = 0``).

    ``ry`` from the last row, ``rx`` from it too, then ``rz`` from what is left once ``Rx`` and
    ``Ry`` are taken off, so ``rz`` absorbs any error of ``rx`` near gimbal lock: the round
    trip holds to ~1e-12 everywhere, including 1e-8 rad from the lock, where scipy's
    ``as_euler`` warns and forcing ``ry = ±pi/2`` lost 9e-8.
    """
    m = np.asarray(r, dtype=float).reshape(3, 3)
    c = math.hypot(m[2, 1], m[2, 2])  # |cos ry|
    ry = math.atan2(-m[2, 0], c)
    rx = math.atan2(m[2, 1], m[2, 2]) if c > 1e-12 else 0.0
    cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    rx_m = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry_m = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    z = m @ rx_m.T @ ry_m.T  # Rz(rz), up to rounding
    rz = math.atan2(z[1, 0] - z[0, 1], z[0, 0] + z[1, 1])
    return np.array([rx, ry, rz])


def matrix_to_quat_wxyz(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` (w >= 0) of a rotation matrix."""
    m = np.asarray(r, dtype=float).reshape(3, 3)
    return _rotation().from_matrix(m).as_quat(canonical=True, scalar_first=True)


def rotation_angle(ra: np.ndarray, rb: np.ndarray) -> float:
    """Angle (rad) of the rotation taking ``rb`` to ``ra`` (exact near 0 and near pi)."""
    rot = _rotation()
    rel = (
        rot.from_matrix(np.asarray(ra, dtype=float)) * rot.from_matrix(np.asarray(rb, float)).inv()
    )
    return float(rel.magnitude())


def pose_to_pos_rot(pose: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    p = [float(v) for v in pose]
    if len(p) != 6:
        raise MpregError(f"AUBO pose must have 6 entries [x, y, z, rx, ry, rz], got {len(p)}")
    return np.array(p[:3]), rpy_to_matrix(p[3:])


def pos_rot_to_pose(pos: np.ndarray, rot: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(pos).reshape(3)] + [float(v) for v in matrix_to_rpy(rot)]


# ---------------------------------------------------------------------- SDK loading
def import_sdk() -> Any:
    """The ``pyaubo_sdk`` module, or a one-line MpregError telling how to install it."""
    try:
        import pyaubo_sdk  # type: ignore[import-not-found]
    except ImportError as exc:
        raise MpregError(f"the AUBO SDK (pyaubo_sdk) is not installed ({exc}): "
                         f"{INSTALL_HINT}") from None  # fmt: skip
    return pyaubo_sdk


@dataclass
class AuboConfig:
    """Connection and streaming parameters (defaults are conservative; see docs/real-robot.md)."""

    user: str = "aubo"
    password: str = "123456"  # the controller's factory login in AUBO's examples
    request_timeout_ms: int = 1000
    control_hz: int = 100  # servoCartesian streaming rate
    speed_fraction: float = 0.3  # global speed scaling set at connection
    servo_acc: float = 0.0  # a, v = 0: "pure time" mode (reach each target in t seconds)
    servo_vel: float = 0.0
    lookahead_time: float = 0.05
    stiff_gain: float = 200.0  # servoCartesian gain for compliance code < 0.5
    soft_gain: float = 100.0  # ... and >= 0.5 (a softer tracking, not a force controller)
    stop_acc: float = 2.0  # m/s^2, stopLine deceleration on abort
    stop_acc_rot: float = 3.0  # rad/s^2
    fk_tol_m: float = 1e-3  # connection check: |getTcpPose - FK(getJointPositions)|
    fk_tol_rad: float = 0.01
    quat_tol: float = 1e-3  # connection check: our RPY->quaternion vs the controller's
    queue_full_retries: int = 20


class AuboBackend:
    """One AUBO-i5 controller over the SDK's RPC client.

    ``client_factory`` makes the RPC client (default ``pyaubo_sdk.RpcClient``; tests pass
    ``FakeAuboRpcClient``). :meth:`connect` connects, logs in, picks the first robot, runs
    :meth:`check_pose_convention`, and sets the speed fraction.
    """

    def __init__(
        self,
        host: str,
        config: AuboConfig | None = None,
        client_factory: Callable[[], Any] | None = None,
        port: int = AUBO_RPC_PORT,
    ) -> None:
        self.host = host
        self.port = port
        self.config = config or AuboConfig()
        self._factory = client_factory
        self.client: Any = None
        self.robot: Any = None
        self.robot_name: str | None = None
        self.convention_check: dict[str, Any] | None = None
        self._servo_on = False

    # ------------------------------------------------------------------ connection
    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    def connect(self) -> AuboBackend:
        """Connect and log in; raises a one-line MpregError when the controller is unreachable."""
        factory = self._factory or import_sdk().RpcClient
        cfg = self.config
        try:
            client = factory()
            if hasattr(client, "setRequestTimeout"):
                client.setRequestTimeout(int(cfg.request_timeout_ms))
            client.connect(self.host, self.port)
            if hasattr(client, "hasConnected") and not client.hasConnected():
                raise ConnectionError("no connection (hasConnected() is false)")
        except MpregError:
            raise
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own types
            raise MpregError(f"cannot reach the AUBO controller at {self.where}: "
                             f"{one_line(exc, 300)}") from None  # fmt: skip
        try:
            client.login(cfg.user, cfg.password)
            if hasattr(client, "hasLogined") and not client.hasLogined():
                raise PermissionError(f"login as {cfg.user!r} refused")
            names = list(client.getRobotNames())
            if not names:
                raise RuntimeError("the controller reports no robot")
            self.robot_name = str(names[0])
            self.robot = client.getRobotInterface(self.robot_name)
        except Exception as exc:  # noqa: BLE001
            _quiet(client.disconnect)
            raise MpregError(f"cannot log in to the AUBO controller at {self.where}: "
                             f"{one_line(exc, 300)}") from None  # fmt: skip
        self.client = client
        try:
            self.convention_check = self.check_pose_convention()
            self.robot.getMotionControl().setSpeedFraction(float(cfg.speed_fraction))
        except Exception:
            self.disconnect()
            raise
        return self

    def check_pose_convention(self) -> dict[str, Any]:
        """Confirm how the controller reports the TCP pose, commanding nothing.

        1. Known answer: ``getMath().rpyToQuaternion(REFERENCE_RPY)`` must equal our
           ``Rz @ Ry @ Rx`` conversion of the same angles (AUBO's own example pairs the two);
           a controller that used another Euler order, degrees, or ``[x, y, z, w]`` fails.
        2. Live pose: ``getRobotState().getTcpPose()`` is converted with the same rule and
           compared with ``getRobotAlgorithm().forwardKinematics(getJointPositions())``:
           position within ``fk_tol_m``, rotation within ``fk_tol_rad``. This catches a pose
           reported for the flange instead of the TCP, or a stale state.

        Raises MpregError on a mismatch; returns what was compared (logged with the run).
        Step 1 is skipped (recorded as such) where the client has no ``getMath``; the
        operator then does the manual check in docs/real-robot.md.
        """
        cfg = self.config
        out: dict[str, Any] = {"convention": "xyz_rpy_rad Rz@Ry@Rx"}
        ours = matrix_to_quat_wxyz(rpy_to_matrix(REFERENCE_RPY))
        if hasattr(self.client, "getMath"):
            theirs = np.asarray(self.client.getMath().rpyToQuaternion(list(REFERENCE_RPY)),
                                dtype=float).reshape(-1)  # fmt: skip
            if theirs.shape[0] != 4:
                raise MpregError(
                    f"AUBO rpyToQuaternion returned {theirs.shape[0]} numbers, "
                    "expected a quaternion [w, x, y, z]"
                )
            err = float(min(np.abs(theirs - ours).max(), np.abs(theirs + ours).max()))
            out["quat_error"] = err
            if err > cfg.quat_tol:
                raise MpregError(
                    f"the AUBO controller's RPY convention differs from Rz@Ry@Rx "
                    f"(rpyToQuaternion{list(REFERENCE_RPY)} = {np.round(theirs, 4).tolist()}, "
                    f"expected {np.round(ours, 4).tolist()}); see docs/real-robot.md"
                )
        else:
            out["quat_error"] = None
        state = self.robot.getRobotState()
        pose = [float(v) for v in state.getTcpPose()]
        q = [float(v) for v in state.getJointPositions()]
        fk = self.robot.getRobotAlgorithm().forwardKinematics(q)
        fk_pose, code = (
            (fk[0], fk[1]) if isinstance(fk, (tuple, list)) and len(fk) == 2 else (fk, 0)
        )
        if code not in (0, None):
            raise MpregError(f"AUBO forwardKinematics failed (code {code}) for joints {q}")
        p_tcp, r_tcp = pose_to_pos_rot(pose)
        p_fk, r_fk = pose_to_pos_rot(fk_pose)
        dp = float(np.linalg.norm(p_tcp - p_fk))
        dr = rotation_angle(r_tcp, r_fk)
        out.update(tcp_pose=pose, joints=q, fk_pose=[float(v) for v in fk_pose],
                   position_error_m=dp, rotation_error_rad=dr)  # fmt: skip
        if dp > cfg.fk_tol_m or dr > cfg.fk_tol_rad:
            raise MpregError(
                f"getTcpPose() disagrees with forwardKinematics(getJointPositions()) by "
                f"{dp * 1000:.1f} mm / {math.degrees(dr):.2f} deg (is the TCP offset set on the "
                "controller?); see docs/real-robot.md"
            )
        return out

    def disconnect(self) -> None:
        """Leave servo mode, log out and disconnect (errors ignored: best effort)."""
        if self.client is None:
            return
        if self._servo_on:
            _quiet(lambda: self.robot.getMotionControl().setServoMode(False))
            self._servo_on = False
        _quiet(self.client.logout)
        _quiet(self.client.disconnect)
        self.client = None
        self.robot = None

    def _need(self) -> Any:
        if self.robot is None:
            raise MpregError(f"not connected to the AUBO controller at {self.where}")
        return self.robot

    # ------------------------------------------------------------------ state
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,) m, rotation (3, 3) base->tool) of the TCP."""
        return pose_to_pos_rot(self._need().getRobotState().getTcpPose())

    def joints(self) -> np.ndarray:
        return np.asarray(self._need().getRobotState().getJointPositions(), dtype=float)

    def wrench(self) -> np.ndarray:
        """TCP force/torque (N, N m) from the wrist sensor (6,)."""
        state = self._need().getRobotState()
        get = getattr(state, "getTcpForceSensors", None) or state.getTcpForce
        w = np.asarray(get(), dtype=float).reshape(-1)
        if w.shape[0] != 6:
            raise MpregError(f"AUBO force sensor returned {w.shape[0]} values, expected 6")
        return w

    # ------------------------------------------------------------------ motion
    def start_servo(self) -> None:
        """Enter servo mode (waits briefly until the controller reports it on)."""
        mc = self._need().getMotionControl()
        mc.setServoMode(True)
        for _ in range(50):
            if not hasattr(mc, "isServoModeEnabled") or mc.isServoModeEnabled():
                self._servo_on = True
                return
            time.sleep(0.005)
        raise MpregError("the AUBO controller did not enter servo mode")

    def servo(self, pos: np.ndarray, rot: np.ndarray, soft: bool = False) -> None:
        """Stream one Cartesian target (reached in one control period)."""
        cfg = self.config
        mc = self._need().getMotionControl()
        pose = pos_rot_to_pose(pos, rot)
        gain = cfg.soft_gain if soft else cfg.stiff_gain
        t = 1.0 / cfg.control_hz
        for _ in range(cfg.queue_full_retries):
            ret = mc.servoCartesian(pose, cfg.servo_acc, cfg.servo_vel, t, cfg.lookahead_time,
                                    gain)  # fmt: skip
            if ret != 2:  # 2: servo queue full
                break
            time.sleep(0.002)
        else:
            raise MpregError("the AUBO servo queue stayed full")
        if ret not in (0, None):
            raise MpregError(f"AUBO servoCartesian refused the target (code {ret})")

    def stop_servo(self) -> None:
        if self._servo_on and self.robot is not None:
            self.robot.getMotionControl().setServoMode(False)
        self._servo_on = False

    def stop(self) -> list[str]:
        """Stop the arm now (abort): leave servo mode and decelerate with ``stopLine``.

        Every step is attempted even if one fails; the failures are returned (and the caller
        tells the operator to use the emergency stop).
        """
        errors: list[str] = []
        if self.robot is None:
            return ["not connected"]
        mc = self.robot.getMotionControl()
        for step in (
            lambda: mc.setServoMode(False),
            lambda: mc.stopLine(self.config.stop_acc, self.config.stop_acc_rot),
        ):
            try:
                step()
            except Exception as exc:  # noqa: BLE001
                errors.append(one_line(exc, 300))
        self._servo_on = False
        return errors

    def set_tool_output(self, index: int, value: bool) -> None:
        self._need().getIoControl().setToolDigitalOutput(int(index), bool(value))


class ToolIoGripper:
    """A parallel gripper switched by one tool digital output (open loop).

    The opening it reports is an estimate: ``open_m`` while open, ``closed_m`` while closed
    (put the plug's width there: the fingers stop on the plug).
    """

    def __init__(
        self,
        backend: AuboBackend,
        output: int = 0,
        close_value: bool = True,
        open_m: float = 0.04,
        closed_m: float = 0.02,
    ) -> None:
        self.backend, self.output, self.close_value = backend, int(output), bool(close_value)
        self.open_m, self.closed_m = float(open_m), float(closed_m)
        self.closed: bool | None = None

    def command(self, close: bool) -> None:
        if close != self.closed:
            self.backend.set_tool_output(self.output, self.close_value if close
                                         else not self.close_value)  # fmt: skip
            self.closed = close

    def opening(self) -> float:
        return self.closed_m if self.closed else self.open_m


class Camera:
    """Eye-in-hand RGB camera through OpenCV (V4L2 on Linux); ``cv2`` is imported lazily."""

    def __init__(self, device: int | str = 0, size: tuple[int, int] = (96, 96)) -> None:
        try:
            import cv2  # type: ignore[import-not-found]
        except ImportError:
            raise MpregError(f"image policies need OpenCV (cv2): {INSTALL_HINT}") from None
        self._cv2 = cv2
        self.size = (int(size[0]), int(size[1]))
        backend = getattr(cv2, "CAP_V4L2", 0) if isinstance(device, int) else 0
        self.cap = cv2.VideoCapture(device, backend)
        if not self.cap.isOpened():
            raise MpregError(f"cannot open camera {device!r}")

    def read(self) -> np.ndarray:
        """RGB uint8 (H, W, 3): centre square crop, resized to the policy's input size."""
        ok, frame = self.cap.read()
        if not ok or frame is None:
            raise MpregError("camera read failed")
        h, w = frame.shape[:2]
        s = min(h, w)
        y0, x0 = (h - s) // 2, (w - s) // 2
        crop = frame[y0 : y0 + s, x0 : x0 + s]
        img = self._cv2.resize(crop, (self.size[1], self.size[0]),
                               interpolation=self._cv2.INTER_AREA)  # fmt: skip
        return np.ascontiguousarray(img[:, :, ::-1])

    def close(self) -> None:
        self.cap.release()


def _quiet(fn: Callable[[], Any]) -> None:
    """Best-effort cleanup call: a failure here must not mask the error being reported."""
    with contextlib.suppress(Exception):
        fn()
